"""The mesh rasterizer: exact depth and colour of simple quads, and agreement with the analytic renderer."""

import numpy as np
import pytest

from taichi_remix.geometry import Intrinsics, make_pose, so3_exp

pytestmark = pytest.mark.usefixtures("taichi_backend")

CAMERA = Intrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)
SQUARE_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def square(z: float, half: float = 0.5) -> np.ndarray:
    """The corners of an axis-aligned square facing the camera at depth ``z``."""
    return np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])


def test_square_facing_the_camera_exact_depth_colour_and_empty_outside():
    from taichi_remix.eval.raster import MeshRenderer

    colour = np.array([0.2, 0.4, 0.8])
    depth, rgb = MeshRenderer(square(2.0), SQUARE_FACES, np.tile(colour, (4, 1))).render(CAMERA, np.eye(4))
    assert depth.dtype == np.float32 and depth.shape == (30, 40)
    assert rgb.dtype == np.float32 and rgb.shape == (30, 40, 3)
    # The square spans u, v in [9.5, 29.5] x [4.5, 24.5]: pixel centres 10..29 and 5..24.
    inside = np.zeros((30, 40), bool)
    inside[5:25, 10:30] = True
    np.testing.assert_array_equal(depth > 0, inside)
    np.testing.assert_allclose(depth[inside], 2.0, rtol=1e-6)
    np.testing.assert_allclose(rgb[inside], np.broadcast_to(colour, (inside.sum(), 3)), atol=1e-6)
    assert not rgb[~inside].any()


def test_nearest_surface_wins_and_pose_moves_the_camera():
    from taichi_remix.eval.raster import MeshRenderer

    # A small red square at 1 m in front of a large grey one at 3 m; drawn back to front.
    vertices = np.concatenate([square(3.0, 2.0), square(1.0, 0.1)])
    faces = np.concatenate([SQUARE_FACES, SQUARE_FACES + 4])
    colors = np.concatenate([np.full((4, 3), 0.5), np.tile([1.0, 0.0, 0.0], (4, 1))])
    renderer = MeshRenderer(vertices, faces, colors)
    pose = make_pose(np.eye(3), np.array([0.0, 0.0, -1.0]))  # one metre further back
    depth, rgb = renderer.render(CAMERA, pose)
    np.testing.assert_allclose(depth[14:16, 19:21], 2.0, rtol=1e-6)
    np.testing.assert_allclose(rgb[14:16, 19:21], [[[1.0, 0.0, 0.0]] * 2] * 2, atol=1e-6)
    np.testing.assert_allclose(depth[2, 2], 4.0, rtol=1e-6)
    np.testing.assert_allclose(rgb[2, 2], [0.5, 0.5, 0.5], atol=1e-6)


def test_tilted_quad_is_interpolated_perspective_correctly():
    from taichi_remix.eval.raster import MeshRenderer

    # A quad turned 50 degrees about the camera's y axis; its colour is an affine function of the
    # world position, which perspective-correct interpolation reproduces exactly (screen-linear does not).
    R = so3_exp(np.array([0.0, np.radians(50.0), 0.0]))
    vertices = square(0.0, 0.8) @ R.T + np.array([0.0, 0.0, 2.0])

    def colour(p):
        return np.clip(np.stack([0.5 + 0.4 * p[..., 0], 0.5 + 0.5 * p[..., 1], 0.3 * p[..., 2] - 0.2], -1), 0, 1)

    depth, rgb = MeshRenderer(vertices, SQUARE_FACES, colour(vertices)).render(CAMERA, np.eye(4))
    hit = depth > 0
    assert hit.sum() > 150
    v, u = np.nonzero(hit)
    rays = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones_like(u, float)], -1)
    normal = R[:, 2]
    z = (normal @ vertices[0]) / (rays @ normal)  # ray-plane intersection, rays with z = 1
    np.testing.assert_allclose(depth[hit], z, rtol=1e-5)
    np.testing.assert_allclose(rgb[hit], colour(rays * z[:, None]), atol=1e-5)


def test_grey_without_colours_near_plane_skips_and_empty_mesh():
    from taichi_remix.eval.raster import GREY, MeshRenderer

    depth, rgb = MeshRenderer(square(2.0), SQUARE_FACES).render(CAMERA, np.eye(4))
    np.testing.assert_allclose(rgb[depth > 0], GREY)
    # Both triangles share the corner at z = 0.05; with near = 0.1 neither is drawn.
    tilted = square(2.0)
    tilted[0, 2] = 0.05
    depth, _ = MeshRenderer(tilted, SQUARE_FACES).render(CAMERA, np.eye(4), near=0.1)
    assert not depth.any()
    depth, _ = MeshRenderer(tilted, SQUARE_FACES).render(CAMERA, np.eye(4), near=0.01)
    assert depth.any()
    depth, rgb = MeshRenderer(np.zeros((0, 3)), np.zeros((0, 3), int)).render(CAMERA, np.eye(4))
    assert not depth.any() and not rgb.any()


@pytest.mark.parametrize("vertices, faces, colors, words", [
    (np.zeros((4, 2)), SQUARE_FACES, None, "vertices must be"),
    (square(1.0), SQUARE_FACES.astype(float), None, "faces must be"),
    (square(1.0), SQUARE_FACES + 2, None, "face indices"),
    (square(1.0), SQUARE_FACES, np.zeros((3, 3)), "colors must be"),
])
def test_bad_mesh_arrays_raise(vertices, faces, colors, words):
    from taichi_remix.eval.raster import MeshRenderer

    with pytest.raises(ValueError, match=words):
        MeshRenderer(vertices, faces, colors)


def test_agrees_with_the_analytic_renderer_on_a_synthetic_room():
    from taichi_remix.eval.raster import MeshRenderer
    from taichi_remix.synth import SCENES
    from taichi_remix.synth.generate import intrinsics, sequence_rngs
    from taichi_remix.synth.groundtruth import scene_mesh
    from taichi_remix.synth.raycast import Renderer
    from taichi_remix.synth.trajectory import camera_path

    layout_rng, path_rng, _ = sequence_rngs(0)
    world = SCENES["room"](layout_rng)
    vertices, faces, colors, _normals = scene_mesh(world)
    intr = intrinsics(80, 60)
    reference = Renderer(world, intr)
    renderer = MeshRenderer(vertices, faces, colors)
    for pose in camera_path(world, 30, path_rng)[::10]:
        depth, rgb = renderer.render(intr, pose)
        view = reference.render(pose)
        assert np.mean((depth > 0) == (view.depth > 0)) >= 0.995
        both = (depth > 0) & (view.depth > 0)
        # Planar faces are exact; the tessellated spheres and cylinders differ by millimetres at most.
        assert np.mean(np.abs(depth - view.depth)[both] < 1e-3) >= 0.99
        # Vertex colours sample the procedural textures every 5 cm: equal on smooth patterns, blurred on
        # the finest ones.
        colour_error = np.abs(rgb - view.rgb)[both].max(axis=-1)
        assert np.median(colour_error) < 0.01 and colour_error.mean() < 0.05


def test_mesh_frames_match_the_replica_depth_of_office0(shared_data):
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.io.trajectory import read_matrix_per_line
    from taichi_remix.synth.mesh_sequence import mesh_renderer, render_frames

    folder = shared_data / "replica_office0_nvblox"
    real = open_sequence(folder)
    poses = read_matrix_per_line(folder / "office0" / "traj.txt")[:2]
    # A fifth of 1200x680: pixel centre (u, v) of the small image is centre (5u + 2, 5v + 2) of the real one.
    small = real.intrinsics.scaled(0.2)
    assert (small.width, small.height) == (240, 136)
    frames = list(render_frames(mesh_renderer(folder / "office0_mesh.ply"), poses, small))
    assert [f.timestamp for f in frames] == [0.0, 1.0]
    for frame, reference in zip(frames, real):
        np.testing.assert_array_equal(frame.gt_pose, reference.gt_pose)
        assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (136, 240, 3)
        truth = reference.depth[2::5, 2::5]
        assert np.mean((frame.depth > 0) == (truth > 0)) >= 0.995
        both = (frame.depth > 0) & (truth > 0)
        # Measured: median 1.4 mm, 99.7 % within 2 cm (the 50k-face mesh against the full one).
        error = np.abs(frame.depth - truth)[both]
        assert np.median(error) < 0.005 and np.mean(error < 0.02) >= 0.99
