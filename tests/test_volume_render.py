"""Ray casting and marching-cubes meshes of analytic planes and spheres."""

import numpy as np
import pytest

from scenes import colour_image, plane_depth, sphere_depth
from taichi_remix.geometry import Intrinsics, make_pose, se3_exp, so3_exp

pytestmark = pytest.mark.usefixtures("taichi_backend")

CENTER, RADIUS = np.array([0.1, -0.05, 1.2]), 0.3
# Pixels of about 5 mm at 1.2 m, finer than the 1 cm voxels: projective fusion looks up the nearest
# pixel, so coarser pixels would bias the surface by a fraction of their footprint.
CAMERA = Intrinsics(240.0, 240.0, 119.5, 89.5, 240, 180)


def orbit_poses(n=8):
    """Cameras on an arc around the sphere, all looking at its centre."""
    poses = []
    for a in np.linspace(-0.6, 0.6, n):
        R = so3_exp(np.array([0.0, a, 0.0]))
        poses.append(make_pose(R, CENTER - R[:, 2] * 1.2))
    return poses


@pytest.fixture(scope="module")
def sphere_volume():
    from taichi_remix.volume.sparse import SparseVolume

    vol = SparseVolume(0.01, 0.03, extent=(20.0, 20.0, 20.0), with_color=True)
    for k, pose in enumerate(orbit_poses()):
        vol.integrate(sphere_depth(CAMERA, pose, CENTER, RADIUS), colour_image(CAMERA, k), CAMERA, pose)
    return vol


def test_raycast_depth_of_a_plane():
    from taichi_remix.volume.raycast import raycast
    from taichi_remix.volume.sparse import SparseVolume

    vol = SparseVolume(0.02, 0.06, extent=(20.0, 20.0, 20.0), with_color=True)
    pose = se3_exp(np.array([0.05, -0.02, 0.1, 0.1, -0.15, 0.05]))
    normal, offset = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0]), 1.4
    depth = plane_depth(CAMERA, pose, normal, offset)
    vol.integrate(depth, colour_image(CAMERA), CAMERA, pose)
    view = raycast(vol, CAMERA, pose)
    hit = view.depth > 0
    assert hit.mean() > 0.9
    np.testing.assert_allclose(view.depth[hit], depth[hit], atol=1e-3)
    # Normals point back towards the camera, opposite the plane normal seen from its front.
    cos = view.normals[hit] @ -normal
    assert np.median(cos) > 0.9995 and cos.min() > 0.99


def test_raycast_depth_of_a_sphere_from_a_new_view(sphere_volume):
    from taichi_remix.volume.raycast import raycast

    pose = orbit_poses(3)[1] @ se3_exp(np.array([0.02, 0.01, 0.0, 0.0, 0.0, 0.02]))
    truth = sphere_depth(CAMERA, pose, CENTER, RADIUS)
    view = raycast(sphere_volume, CAMERA, pose)
    both = (view.depth > 0) & (truth > 0)
    assert both.sum() > 0.9 * (truth > 0).sum()
    err = np.abs(view.depth[both] - truth[both])
    assert np.median(err) < 1e-3 and np.percentile(err, 95) < 3e-3
    assert (view.depth[truth == 0] == 0).mean() > 0.97  # no surface where there is none
    assert view.rgb[both].max() > 0.1


def test_a_view_of_no_block_renders_nothing(sphere_volume):
    from taichi_remix.volume.raycast import raycast

    away = orbit_poses(3)[1] @ make_pose(so3_exp(np.array([0.0, np.pi, 0.0])), np.zeros(3))  # looking away
    view = raycast(sphere_volume, CAMERA, away)
    assert not view.depth.any() and not view.rgb.any() and not view.normals.any()
    # a surface nearer than the rays' start is not seen either
    pose = orbit_poses(3)[1]
    view = raycast(sphere_volume, CAMERA, pose, near=1.6)
    assert not view.depth.any()


@pytest.mark.parametrize("voxel", [0.01, 0.02])
def test_rays_start_near_the_surface_and_render_what_whole_rays_do(monkeypatch, voxel):
    """A ray starts within reach of its tile's surface voxels (:func:`~taichi_remix.volume.raycast._surface_ranges`),
    not at the near plane: a sphere in front of a wall renders as with every ray marched from ``near`` to
    ``far``, as close to the truth, from a new view and from beside the sphere (part of it behind the
    camera). The two differ only where a ray grazes a depth edge: along the sphere's rim, frames that fused
    free space and frames that fused the band behind the sphere leave crossings that two step sequences
    meet or pass."""
    from taichi_remix.volume import raycast as raycast_module
    from taichi_remix.volume.sparse import SparseVolume

    wall = CENTER[2] + 0.5
    vol = SparseVolume(voxel, 3 * voxel, extent=(20.0, 20.0, 20.0), with_color=True)
    for k, pose in enumerate(orbit_poses()):
        sphere = sphere_depth(CAMERA, pose, CENTER, RADIUS)
        depth = np.where(sphere > 0, sphere, plane_depth(CAMERA, pose, [0, 0, 1], wall))
        vol.integrate(depth, colour_image(CAMERA, k), CAMERA, pose)
    views = [orbit_poses(3)[1] @ se3_exp(np.array([0.02, 0.01, 0.0, 0.0, 0.0, 0.02])),
             make_pose(np.eye(3), CENTER + [0.45, 0.0, 0.15])]
    for pose in views:
        sphere = sphere_depth(CAMERA, pose, CENTER, RADIUS)
        truth = np.where(sphere > 0, sphere, plane_depth(CAMERA, pose, [0, 0, 1], wall))
        surface = raycast_module.raycast(vol, CAMERA, pose)
        with monkeypatch.context() as m:
            m.setattr(raycast_module, "_surface_ranges", lambda *args: (args[-2].fill(0.0), args[-1].fill(args[-3])))
            whole = raycast_module.raycast(vol, CAMERA, pose)
        hit = whole.depth > 0
        assert hit.mean() > 0.5 and np.mean((surface.depth > 0) == hit) > 0.998
        both = hit & (surface.depth > 0)
        assert np.mean(np.abs(surface.depth[both] - whole.depth[both]) > 3e-3) < 0.01
        errors = [np.abs(view.depth[both] - truth[both]) for view in (surface, whole)]
        assert np.median(errors[0]) < 1e-3 and np.percentile(errors[0], 95) <= np.percentile(errors[1], 95) + 1e-3


def test_mesh_of_a_sphere_lies_on_it(sphere_volume):
    from taichi_remix.volume.mesh import extract_mesh

    mesh = extract_mesh(sphere_volume)
    assert len(mesh.faces) > 1000
    r = np.linalg.norm(mesh.vertices - CENTER, axis=1)
    assert np.abs(r - RADIUS).max() < 0.01 and np.median(np.abs(r - RADIUS)) < 1e-3
    assert mesh.colors is not None and mesh.colors.shape == mesh.vertices.shape
    # Welded: no two vertices share a position, every face has three distinct vertices.
    assert len(np.unique(np.round(mesh.vertices, 6), axis=0)) == len(mesh.vertices)
    assert np.all(np.diff(np.sort(mesh.faces, axis=1), axis=1) > 0)


def test_mesh_normals_are_unit_and_point_towards_the_cameras(sphere_volume):
    from taichi_remix.volume.mesh import extract_mesh

    mesh = extract_mesh(sphere_volume)
    assert mesh.normals is not None and mesh.normals.shape == mesh.vertices.shape
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-5)
    outward = (mesh.vertices - CENTER) / np.linalg.norm(mesh.vertices - CENTER, axis=1, keepdims=True)
    cos = np.sum(mesh.normals * outward, axis=1)  # the cameras saw the sphere from outside
    assert cos.min() > 0.0 and np.percentile(cos, 5) > 0.9 and np.median(cos) > 0.99  # rims: one-sided gradients


def test_mesh_has_no_seam_or_black_vertex_at_an_occluding_edge():
    """A sphere in front of a wall, seen from an arc of cameras: around the sphere's silhouette some
    frames fuse free space (+1) where others fuse the band behind the sphere (-1); the averages there
    cross zero, but no frame measured a surface, so the mesh must hold only the sphere and the wall,
    every vertex coloured (the colour images have no black)."""
    from taichi_remix.volume.mesh import extract_mesh
    from taichi_remix.volume.sparse import SparseVolume

    wall = CENTER[2] + 0.35
    vol = SparseVolume(0.01, 0.03, extent=(20.0, 20.0, 20.0), with_color=True)
    for k, pose in enumerate(orbit_poses()):
        sphere = sphere_depth(CAMERA, pose, CENTER, RADIUS)
        depth = np.where(sphere > 0, sphere, plane_depth(CAMERA, pose, [0, 0, 1], wall))
        rgb = np.maximum(colour_image(CAMERA, k), 40)
        vol.integrate(depth, rgb, CAMERA, pose)
    mesh = extract_mesh(vol)
    off_sphere = np.abs(np.linalg.norm(mesh.vertices - CENTER, axis=1) - RADIUS)
    off_wall = np.abs(mesh.vertices[:, 2] - wall)
    assert len(mesh.faces) > 1000 and np.all(np.minimum(off_sphere, off_wall) < 0.01)
    assert mesh.colors.min(axis=1).min() > 0.1


def test_mesh_is_continuous_across_chunk_borders():
    from taichi_remix.volume.mesh import CHUNK_BLOCKS, extract_mesh
    from taichi_remix.volume.sparse import SparseVolume

    import trimesh

    vol = SparseVolume(0.02, 0.06, extent=(20.0, 20.0, 20.0), with_color=False)
    intr = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    border = CHUNK_BLOCKS * 8 * 0.02  # x = y = 2.56 m is a chunk border
    pose = make_pose(np.eye(3), [border, border, 0.0])
    vol.integrate(plane_depth(intr, pose, [0, 0, 1], 1.0), np.zeros((120, 160, 3), np.uint8), intr, pose)
    mesh = extract_mesh(vol)
    np.testing.assert_allclose(mesh.vertices[:, 2], 1.0, atol=1e-4)
    assert mesh.vertices[:, 0].min() < border < mesh.vertices[:, 0].max()
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert len(tm.split(only_watertight=False)) == 1  # one connected sheet across the four chunks


def test_empty_volume_gives_empty_mesh():
    from taichi_remix.volume.mesh import extract_mesh
    from taichi_remix.volume.sparse import SparseVolume

    mesh = extract_mesh(SparseVolume(0.05, 0.15, extent=(10.0, 10.0, 10.0)))
    assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)
