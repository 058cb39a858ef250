"""Evaluation building blocks: RPE against evo, mesh metrics against brute force, culling, rendering scores."""

from pathlib import Path

import numpy as np
import pytest
import trimesh

from taichi_remix.eval.ate import ate
from taichi_remix.eval.culling import seen_mask
from taichi_remix.eval.mesh_metrics import compare_surfaces, culled_samples, mesh_metrics
from taichi_remix.eval.rendering import frame_scores
from taichi_remix.eval.rpe import rpe
from taichi_remix.geometry import Intrinsics, make_pose, so3_exp
from taichi_remix.io.trajectory import read_tum
from taichi_remix.run_folder import frame_ranges

DATA = Path(__file__).parent / "data"
RNG = np.random.default_rng(7)

# Computed once with evo 1.38.1 on tests/data (sync.associate_trajectories, est.align(ref), RPE delta 1 frame):
#   translation_part  rmse 0.07010588485614717, mean 0.01569406017901168, 113 pairs
#   rotation_angle_deg rmse 2.7391569010292316, mean 1.5884187539943941
EVO_RPE_T_RMSE, EVO_RPE_T_MEAN = 0.07010588485614717, 0.01569406017901168
EVO_RPE_R_RMSE, EVO_RPE_R_MEAN = 2.7391569010292316, 1.5884187539943941
CAMERA = Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)


def test_rpe_matches_evo_on_the_same_files():
    est_t, est_T = read_tum(DATA / "ate_est.txt")
    gt_t, gt_T = read_tum(DATA / "ate_gt.txt")
    result = rpe(est_t, est_T, gt_t, gt_T, alignment=ate(est_t, est_T, gt_t, gt_T).alignment)
    assert result.pairs == 113
    assert abs(result.translation_rmse - EVO_RPE_T_RMSE) < 1e-6
    assert abs(result.translation_mean - EVO_RPE_T_MEAN) < 1e-6
    assert abs(result.rotation_rmse - EVO_RPE_R_RMSE) < 1e-6
    assert abs(result.rotation_mean - EVO_RPE_R_MEAN) < 1e-6


def test_rpe_of_a_constant_velocity_error():
    n = 20
    gt = make_pose(np.repeat(np.eye(3)[None], n, 0), np.stack([np.arange(n) * 0.1, np.zeros(n), np.zeros(n)], 1))
    est = gt.copy()
    est[:, 0, 3] *= 1.1  # each step 1 cm too long
    result = rpe(np.arange(n), est, np.arange(n), gt)
    assert result.translation_rmse == pytest.approx(0.01) and result.rotation_rmse == pytest.approx(0.0, abs=1e-6)


def brute_force(rec, gt, threshold):
    d = np.linalg.norm(rec[:, None] - gt[None], axis=2)
    acc, comp = d.min(1), d.min(0)
    p, r = np.mean(acc < threshold), np.mean(comp < threshold)
    return acc.mean(), comp.mean(), np.mean(comp < 0.05), np.mean(comp < 0.10), p, r, 2 * p * r / (p + r)


def test_mesh_metrics_equal_brute_force_on_small_clouds():
    gt = RNG.uniform(0, 1, (400, 3))
    rec = np.concatenate([gt[:300] + RNG.normal(0, 0.03, (300, 3)), RNG.uniform(0, 1, (60, 3))])
    m = mesh_metrics(rec, gt, threshold=0.04)
    expected = brute_force(rec, gt, 0.04)
    got = (m.accuracy, m.completion, m.completion_ratio_5cm, m.completion_ratio_10cm, m.precision, m.recall, m.f1)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def plane_view(depth_value=2.0, hole=None):
    """A camera at the origin looking down +z at a wall at ``depth_value`` (depth missing in ``hole``)."""
    depth = np.full((CAMERA.height, CAMERA.width), depth_value)
    if hole is not None:
        depth[hole] = 0.0
    return depth, np.eye(4)


def test_culling_keeps_what_a_view_saw():
    depth, pose = plane_view()
    depth[:, :40] = 1.0  # a box in front of the left half of the wall
    points = np.array([[0.5, 0.0, 2.0],    # on the wall, right half: seen
                       [-0.5, 0.0, 2.0],   # on the wall behind the box: occluded
                       [-0.5, 0.0, 1.0],   # on the box: seen
                       [0.5, 0.0, 1.5],    # in free space in front of the wall: seen (not behind it)
                       [0.5, 0.0, 2.02],   # 2 cm behind the wall: within the tolerance
                       [0.5, 0.0, 2.5],    # well behind the wall: occluded
                       [5.0, 0.0, 2.0],    # outside the frustum
                       [0.0, 0.0, -1.0]])  # behind the camera
    np.testing.assert_array_equal(seen_mask(points, [(depth, pose)], CAMERA),
                                  [True, False, True, True, True, False, False, False])


def test_culling_needs_a_depth_measurement_and_any_view_suffices():
    hole = (slice(None), slice(40, None))
    point = np.array([[0.5, 0.0, 2.0]])
    assert not seen_mask(point, [plane_view(hole=hole)], CAMERA)[0]
    turned = make_pose(so3_exp(np.array([0.0, np.pi, 0.0])), np.zeros(3))  # looks down -z: sees nothing
    assert seen_mask(point, [(plane_view()[0], turned), plane_view()], CAMERA)[0]


def wall_mesh(z):
    """A 1.6 m x 1.2 m wall (a thin box) at depth z."""
    mesh = trimesh.creation.box(extents=(1.6, 1.2, 1e-3))
    mesh.apply_translation((0.0, 0.0, z))
    return mesh


def test_compare_surfaces_measures_an_offset_and_icp_removes_it():
    views = lambda: [plane_view()]
    truth = culled_samples(wall_mesh(2.0), views, CAMERA, spacing=0.01)
    assert len(truth) == pytest.approx(2 * 1.6 * 1.2 * 1e4, rel=0.05)  # the back face is 1 mm behind: kept
    offset = compare_surfaces(wall_mesh(1.98), truth, views, CAMERA, spacing=0.01)
    assert offset.metrics.accuracy == pytest.approx(0.02, abs=2e-3)
    assert offset.metrics.completion_ratio_5cm == pytest.approx(1.0)
    assert np.nanmax(offset.vertex_error) == pytest.approx(0.02, abs=3e-3)  # box corners to the samples
    aligned = compare_surfaces(wall_mesh(1.98), truth, views, CAMERA, spacing=0.01, icp=True)
    assert aligned.alignment[2, 3] == pytest.approx(0.02, abs=2e-3)
    assert aligned.metrics.accuracy < 0.3 * offset.metrics.accuracy
    with pytest.raises(ValueError, match="reconstruction is empty after culling"):
        compare_surfaces(wall_mesh(2.5), truth, views, CAMERA, spacing=0.01)  # behind the wall


def test_rendering_scores_of_a_known_error():
    rgb = RNG.integers(0, 256, (CAMERA.height, CAMERA.width, 3)).astype(np.uint8)
    depth = np.full((CAMERA.height, CAMERA.width), 2.0)
    depth[:10] = 0.0  # missing: ignored
    same = frame_scores(rgb, depth, rgb / 255.0, depth + (depth == 0))
    assert same.ssim == pytest.approx(1.0) and same.depth_l1 == 0.0 and same.psnr > 100
    rendered_depth = np.where(np.arange(CAMERA.width) < 60, 2.05, 0.0)[None].repeat(CAMERA.height, 0)
    off = frame_scores(rgb, depth, rgb / 255.0 + 0.1, rendered_depth)
    assert off.psnr == pytest.approx(20.0, abs=1e-6)  # 0.1 everywhere: MSE 0.01
    assert off.depth_l1 == pytest.approx(0.05) and off.coverage == pytest.approx(60 / 80)


def test_frame_ranges():
    assert frame_ranges([9, 3, 4, 5, 11, 10]) == [[3, 5], [9, 11]]
    assert frame_ranges([]) == []
