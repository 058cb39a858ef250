"""The tracker's refinement: the photometric residuals and Jacobians against finite differences, the
kernel's cost and system against the NumPy reference and its own finite differences, and a wall-only
stretch, where the TSDF cannot see a sideways shift and the wall's texture can."""

import numpy as np
import pytest
from refine_reference import Terms, residuals

from taichi_remix.geometry import Intrinsics, make_pose, pixel_rays, so3_exp
from taichi_remix.tracking.photometric import PhotometricReference, grey

INTR = Intrinsics(fx=120.0, fy=120.0, cx=79.5, cy=59.5, width=160, height=120)
WALL = 2.0  # metres ahead of the camera at the identity


def texture(x: np.ndarray, y: np.ndarray, scale: float) -> np.ndarray:
    """Smooth colour pattern on the wall (world x, y in metres; periods of ``scale`` x 25-60 cm) as RGB."""
    g = 0.5 + 0.2 * np.sin(x * 25.0 / scale) + 0.2 * np.cos((y * 19.0 + 0.7 * np.sin(x * 11.0)) / scale)
    return np.clip(255 * g[..., None] * np.array([1.0, 0.9, 0.8]), 0, 255)


def wall_frame(pose: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(depth, rgb) of the fronto-parallel wall z = WALL (world) seen from camera-to-world ``pose``; the
    colours are float, so no rounding hides sub-pixel motion."""
    rays = pixel_rays(INTR) @ pose[:3, :3].T  # world directions
    s = (WALL - pose[2, 3]) / rays[..., 2]
    hit = pose[:3, 3] + s[..., None] * rays
    depth = (s * 1.0).astype(np.float32)  # z-depth: rays have z = 1 in the camera frame
    return depth, texture(hit[..., 0], hit[..., 1], scale)


def test_residuals_vanish_at_the_true_pose_and_jacobians_match_finite_differences():
    ref_pose = np.eye(4)
    pose = make_pose(so3_exp(np.array([0.0, 0.01, 0.0])), np.array([0.03, -0.01, 0.0]))
    depth_r, rgb_r = wall_frame(ref_pose, scale=4.0)  # slow: bilinear derivatives follow the Sobel gradient
    depth, rgb = wall_frame(pose, scale=4.0)
    reference = PhotometricReference(rgb_r, depth_r, INTR, ref_pose)
    points = (pixel_rays(INTR) * depth[..., None])[20:100:7, 20:140:7].reshape(-1, 3)
    values = grey(rgb)[20:100:7, 20:140:7].reshape(-1).astype(np.float64)

    def at(p):
        rotated = points @ p[:3, :3].T
        return residuals(reference, rotated, rotated + p[:3, 3], values)

    r, J, valid = at(pose)
    assert valid.mean() > 0.9
    assert np.abs(r[valid]).mean() < 0.01  # against grey levels spanning 0.2-0.8
    eps = 1e-3
    for k in range(6):  # the tracker's update: translation added, rotation left-multiplied
        diffs = []
        for sign in (1, -1):
            step = np.zeros(6)
            step[k] = sign * eps
            moved = pose.copy()
            moved[:3, :3] = so3_exp(step[3:]) @ pose[:3, :3]
            moved[:3, 3] += step[:3]
            diffs.append(at(moved)[0])
        numeric = ((diffs[0] - diffs[1]) / (2 * eps))[valid]
        analytic = J[valid, k]
        # per point, the Sobel gradient and the bilinear interpolant's slope differ a little; overall they agree
        slope = float(numeric @ analytic / (analytic @ analytic))
        assert 0.95 < slope < 1.05, (k, slope)
        assert np.corrcoef(numeric, analytic)[0, 1] > 0.99, k


def test_occluded_points_and_points_outside_the_reference_image_are_left_out():
    depth_r, rgb_r = wall_frame(np.eye(4))
    depth_r[:, :80] = 1.0  # something nearer covers the left half of the reference view
    reference = PhotometricReference(rgb_r, depth_r, INTR, np.eye(4))
    points = np.array([[-0.5, 0.0, WALL], [0.5, 0.0, WALL], [5.0, 0.0, WALL]])  # occluded, seen, outside
    _, _, valid = residuals(reference, points, points, np.zeros(3))
    assert valid.tolist() == [False, True, False]


def step_pose(pose: np.ndarray, step: np.ndarray) -> np.ndarray:
    """``pose`` moved by ``step`` (delta, omega) in the tracker's convention."""
    moved = pose.copy()
    moved[:3, :3] = so3_exp(step[3:]) @ pose[:3, :3]
    moved[:3, 3] += step[:3]
    return moved


@pytest.mark.usefixtures("taichi_backend")
def test_the_refinement_kernel_sums_what_the_numpy_reference_does_and_its_system_is_the_cost_gradient():
    from taichi_remix.config_files import load_config
    from taichi_remix.tracking.refine import Photometric, _Terms
    from taichi_remix.volume.moving import MovingVolume

    cfg = load_config(config="synthetic")
    tilt = make_pose(so3_exp(np.array([0.25, -0.2, 0.0])), np.zeros(3))  # a slanted wall: every direction seen
    depth0, rgb0 = wall_frame(tilt, scale=4.0)
    volume = MovingVolume(cfg.moving_volume, np.zeros(3))
    volume.integrate(depth0, rgb0, INTR, tilt)
    pose = step_pose(tilt, np.array([0.006, -0.004, 0.005, 0.003, -0.004, 0.002]))
    depth1, rgb1 = wall_frame(pose, scale=4.0)
    depth1 += 0.004 * np.sin(np.arange(depth1.size).reshape(depth1.shape))  # residuals of both signs
    inner = np.s_[12:-12:4, 12:-12:4]  # well inside both views: no point is lost or found by a small step
    points = (pixel_rays(INTR) * depth1[..., None])[inner].reshape(-1, 3)
    values = grey(rgb1)[inner].reshape(-1).astype(np.float64)
    w2 = np.linspace(0.5, 2.0, len(points))
    photometric = Photometric(PhotometricReference(rgb0, depth0, INTR, tilt), values, weight=0.5)
    start = step_pose(pose, np.array([0.004, 0.003, -0.006, -0.002, 0.001, 0.003]))
    for pm in (None, photometric):
        kernel = _Terms(volume, points, start, 0.3, 1.0, w2, pm)
        numpy = Terms(volume, points, start, 0.3, 1.0, w2, pm)
        assert kernel.usable == numpy.usable > 100
        assert kernel.reference[0] == pytest.approx(numpy.reference[0], rel=1e-12)
        assert kernel.reference[1] == numpy.reference[1]
        # equal to the float32 lookups' rounding: the world points are rounded to float32 after their f64 sums,
        # and a point an ulp across a voxel face reads another cell's gradient
        assert kernel.cost == pytest.approx(numpy.cost, rel=1e-6)
        np.testing.assert_allclose(kernel.H, numpy.H, rtol=1e-4, atol=1e-4 * np.abs(numpy.H).max())
        np.testing.assert_allclose(kernel.b, numpy.b, rtol=1e-4, atol=1e-4 * np.abs(numpy.b).max())
        # b is the gradient of the cost (half the squared, Huber-weighted residuals) in (delta, omega)
        eps = 1e-5
        numeric = [(_Terms(volume, points, step_pose(start, e), 0.3, 1.0, w2, pm, kernel.reference).cost
                    - _Terms(volume, points, step_pose(start, -e), 0.3, 1.0, w2, pm, kernel.reference).cost)
                   / (2 * eps) for e in eps * np.eye(6)]
        np.testing.assert_allclose(numeric, kernel.b, rtol=0.05, atol=0.02 * np.abs(kernel.b).max())


@pytest.mark.usefixtures("taichi_backend")
def test_a_sideways_shift_in_front_of_a_wall_is_found_by_colour_only():
    from taichi_remix.config_files import load_config
    from taichi_remix.tracking.refine import Photometric, refine_pose
    from taichi_remix.volume.moving import MovingVolume

    cfg = load_config(config="synthetic")
    truth = make_pose(np.eye(3), np.array([0.02, -0.01, 0.0]))  # 2 cm right, 1 cm up: parallel to the wall
    depth0, rgb0 = wall_frame(np.eye(4))
    depth1, rgb1 = wall_frame(truth)
    volume = MovingVolume(cfg.moving_volume, np.zeros(3))
    volume.integrate(depth0, rgb0, INTR, np.eye(4))
    points = (pixel_rays(INTR) * depth1[..., None])[::3, ::3].reshape(-1, 3)
    values = grey(rgb1)[::3, ::3].reshape(-1).astype(np.float64)

    depth_only = refine_pose(volume, points, np.eye(4), 10)
    photometric = Photometric(PhotometricReference(rgb0, depth0, INTR, np.eye(4)), values, weight=1.0)
    with_colour = refine_pose(volume, points, np.eye(4), 10, photometric=photometric)
    miss = lambda p: float(np.linalg.norm(p[:3, 3] - truth[:3, 3]))  # noqa: E731
    print(f"sideways error: TSDF alone {100 * miss(depth_only):.2f} cm, with colour {100 * miss(with_colour):.2f} cm")
    assert miss(depth_only) > 0.015  # the wall alone cannot tell
    assert miss(with_colour) < 0.002
    assert abs(with_colour[2, 3]) < 0.002  # and the TSDF still holds the distance to the wall
