"""ATE: association, Horn/Umeyama alignment, and agreement with evo on the same files."""

from pathlib import Path

import numpy as np
import pytest

from taichi_remix.eval.ate import ate, ate_from_files, associate, umeyama
from taichi_remix.geometry import make_pose, se3_exp, so3_exp

DATA = Path(__file__).parent / "data"

# Computed once with evo 1.38.1 on tests/data (evo is not a dependency):
#   evo_ape tum ate_gt.txt ate_est.txt -a    -> rmse 0.07238194284395051, max 0.47534578195281185, 114 pairs
#   evo_ape tum ate_gt.txt ate_est.txt -as   -> rmse 0.0691964660061045
EVO_RMSE = 0.07238194284395051
EVO_MAX = 0.47534578195281185
EVO_PAIRS = 114
EVO_RMSE_SCALE = 0.0691964660061045


def circle_trajectory(n=60):
    s = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = np.stack([np.cos(s), np.sin(s), 0.3 * np.sin(2 * s)], 1)
    return np.arange(n) / 30.0, make_pose(so3_exp(np.stack([0 * s, 0 * s, s], 1)), pos)


def test_matches_evo_reference_on_the_same_files():
    result = ate_from_files(DATA / "ate_est.txt", DATA / "ate_gt.txt")
    assert result.matched == EVO_PAIRS
    assert abs(result.rmse - EVO_RMSE) < 1e-6
    assert abs(result.max - EVO_MAX) < 1e-6
    assert abs(ate_from_files(DATA / "ate_est.txt", DATA / "ate_gt.txt", with_scale=True).rmse
               - EVO_RMSE_SCALE) < 1e-6


def test_rigidly_transformed_trajectory_has_zero_error():
    t, gt = circle_trajectory()
    W = se3_exp(np.array([3.0, -2.0, 1.0, 0.4, -0.2, 2.0]))
    result = ate(t, W @ gt, t, gt)
    assert result.rmse < 1e-9 and result.matched == len(t)
    # Without alignment the same estimate is far off.
    assert ate(t, W @ gt, t, gt, align=False).rmse > 1.0


def test_scaled_trajectory_needs_scale_alignment():
    t, gt = circle_trajectory()
    est = gt.copy()
    est[:, :3, 3] *= 2.5
    assert ate(t, est, t, gt).rmse > 0.1
    assert ate(t, est, t, gt, with_scale=True).rmse < 1e-9


def test_known_offset_on_one_pose():
    t, gt = circle_trajectory(100)
    est = gt.copy()
    est[10, :3, 3] += [0.1, 0.0, 0.0]
    result = ate(t, est, t, gt, align=False)
    assert result.max == pytest.approx(0.1) and result.rmse == pytest.approx(0.1 / np.sqrt(100))
    assert result.median == 0.0


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    R = so3_exp(np.array([0.3, -1.0, 0.5]))
    dst = 1.7 * src @ R.T + [1.0, 2.0, 3.0]
    R_est, t_est, s_est = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t_est, [1, 2, 3], atol=1e-12)
    assert s_est == pytest.approx(1.7)
    with pytest.raises(ValueError):
        umeyama(np.zeros((5, 3)), np.zeros((5, 3)))


def test_association_nearest_within_max_diff():
    a = np.array([0.0, 1.0, 2.006, 3.02, 5.0, 9.0])
    b = np.array([4.995, 0.0, 1.004, 2.0, 3.0])  # unsorted on purpose
    ia, ib = associate(a, b, max_diff=0.01)
    assert ia.tolist() == [0, 1, 2, 4]
    assert b[ib].tolist() == [0.0, 1.004, 2.0, 4.995]


def test_no_matching_timestamps_is_an_error():
    t, gt = circle_trajectory()
    with pytest.raises(ValueError, match="no matching"):
        ate(t + 100.0, gt, t, gt)
