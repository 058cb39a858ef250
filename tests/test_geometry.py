"""SE(3) helpers, quaternions and intrinsics: round trips and known rotations."""

import numpy as np
import pytest

from taichi_remix.geometry import (Intrinsics, backproject, compose, invert, is_rigid, make_pose,
                                   matrix_to_quat, pose_to_tum, project, quat_to_matrix, se3_exp, se3_log,
                                   so3_exp, so3_log, transform_points, tum_to_pose)

RNG = np.random.default_rng(0)


def random_axis_angles(n, max_angle=3.1):
    w = RNG.normal(size=(n, 3))
    return w / np.linalg.norm(w, axis=1, keepdims=True) * RNG.uniform(0, max_angle, (n, 1))


def test_known_rotation_about_z_maps_x_to_y():
    R = so3_exp(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [-1, 0, 0], atol=1e-12)


def test_known_quaternion_about_x():
    q = matrix_to_quat(so3_exp(np.array([np.pi / 2, 0.0, 0.0])))
    np.testing.assert_allclose(q, [np.sin(np.pi / 4), 0, 0, np.cos(np.pi / 4)], atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(np.array([0, 0, 0, 1.0])), np.eye(3))


def test_so3_round_trip_including_near_pi_and_tiny_angles():
    w = np.concatenate([random_axis_angles(500), [[1e-10, 0, 0], [0, 0, np.pi - 1e-7], [0, 0, 0]]])
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-6)
    np.testing.assert_allclose(so3_log(so3_exp(w[:500])), w[:500], atol=1e-12)


def test_rotation_by_pi_has_angle_pi():
    w = so3_log(np.diag([1.0, -1.0, -1.0]))
    np.testing.assert_allclose(np.abs(w), [np.pi, 0, 0], atol=1e-12)


def test_quaternion_round_trip_and_sign_convention():
    R = so3_exp(random_axis_angles(500))
    q = matrix_to_quat(R)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(-q), R, atol=1e-12)  # q and -q are the same rotation


def test_quaternion_rejects_zero():
    with pytest.raises(ValueError):
        quat_to_matrix(np.zeros(4))


def test_se3_round_trip_and_small_twist():
    xi = np.concatenate([RNG.normal(size=(300, 3)), random_axis_angles(300)], axis=1)
    T = se3_exp(xi)
    assert all(is_rigid(t) for t in T)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-10)
    # A pure translation twist is a pure translation.
    np.testing.assert_allclose(se3_exp(np.array([1.0, 2.0, 3.0, 0, 0, 0])), make_pose(np.eye(3), [1, 2, 3]))


def test_invert_and_compose():
    T = se3_exp(np.concatenate([RNG.normal(size=(50, 3)), random_axis_angles(50)], axis=1))
    np.testing.assert_allclose(compose(T, invert(T)), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    A, B, C = T[:3]
    np.testing.assert_allclose(compose(A, B, C), A @ B @ C)
    p = RNG.normal(size=(10, 3))
    np.testing.assert_allclose(transform_points(invert(A), transform_points(A, p)), p, atol=1e-12)


def test_tum_vector_round_trip():
    T = se3_exp(np.concatenate([RNG.normal(size=(20, 3)), random_axis_angles(20)], axis=1))
    np.testing.assert_allclose(tum_to_pose(pose_to_tum(T)), T, atol=1e-12)


def test_backproject_project_round_trip_and_world_frame():
    intr = Intrinsics(50.0, 55.0, 15.5, 11.5, 32, 24)
    depth = RNG.uniform(0.5, 3.0, (24, 32)).astype(np.float32)
    depth[3, 4] = 0.0
    depth[5, 6] = np.nan
    pts = backproject(depth, intr)
    assert pts.shape == (32 * 24 - 2, 3)
    uv, z = project(pts, intr)
    vv, uu = np.nonzero(np.isfinite(depth) & (depth > 0))
    np.testing.assert_allclose(uv, np.stack([uu, vv], 1), atol=1e-9)
    np.testing.assert_allclose(z, depth[vv, uu], rtol=1e-6)
    pose = se3_exp(np.array([1.0, 0.5, -0.2, 0.1, 0.2, 0.3]))
    np.testing.assert_allclose(backproject(depth, intr, pose), transform_points(pose, pts))


def test_principal_point_pixel_backprojects_onto_optical_axis():
    intr = Intrinsics(100.0, 100.0, 2.0, 1.0, 5, 3)
    depth = np.zeros((3, 5), np.float32)
    depth[1, 2] = 2.0
    np.testing.assert_allclose(backproject(depth, intr), [[0, 0, 2.0]])


@pytest.mark.parametrize("intr, words", [
    (Intrinsics(-1, 500, 320, 240, 640, 480), "focal"),
    (Intrinsics(500, 0, 320, 240, 640, 480), "focal"),
    (Intrinsics(500, 500, 700, 240, 640, 480), "outside"),
    (Intrinsics(500, 500, 320, -3, 640, 480), "outside"),
    (Intrinsics(500, 500, 320, 240, 0, 480), "size"),
    (Intrinsics(float("nan"), 500, 320, 240, 640, 480), "finite"),
])
def test_intrinsics_problems_are_named(intr, words):
    assert words in intr.problem()


def test_intrinsics_matrix_and_scaling():
    intr = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    assert intr.problem() is None
    np.testing.assert_allclose(Intrinsics.from_matrix(intr.K, 640, 480).K, intr.K)
    half = intr.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    np.testing.assert_allclose([half.fx, half.cx, half.cy], [262.5, 159.5, 119.5])
