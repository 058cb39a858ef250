"""Absolute trajectory error: timestamp association, Horn/Umeyama alignment, error statistics.

Matches ``evo_ape tum GT EST -a`` (translation part, nearest-timestamp association with
``max_diff`` 0.01 s, rigid alignment of the estimate onto the ground truth) to 1e-6 m.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..io.trajectory import read_tum


def associate(stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Pair each stamp of ``stamps_a`` with the nearest of sorted ``stamps_b`` within ``max_diff``.

    Returns:
        Index arrays (into a, into b) of the pairs, in the order of ``stamps_a``; ties take the earlier b.
    """
    a = np.asarray(stamps_a, dtype=np.float64)
    b = np.asarray(stamps_b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(b, kind="stable")
    b_sorted = b[order]
    upper = np.minimum(np.searchsorted(b_sorted, a, side="right"), len(b) - 1)
    d_up = b_sorted[upper] - a  # negative only past the last stamp, where `upper` is the nearest
    d_lo = np.where(upper > 0, a - b_sorted[np.maximum(upper - 1, 0)], np.inf)
    in_range = (a >= b_sorted[0] - max_diff) & (a <= b_sorted[-1] + max_diff)
    take_up = in_range & (d_up <= max_diff) & (d_up < d_lo)
    take_lo = in_range & ~take_up & (d_lo <= max_diff) & (d_lo <= d_up)
    idx_b = np.where(take_up, upper, upper - 1)
    keep = take_up | take_lo
    return np.flatnonzero(keep), order[idx_b[keep]]


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (R, t, s) with ``dst ~ s * R @ src + t`` (Umeyama 1991; Horn without scale).

    Args:
        src, dst: [N, 3] corresponding points, N >= 3 and not collinear.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(float).eps) < 2:
        raise ValueError("degenerate point sets (fewer than 3 non-collinear positions): cannot align")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / (np.sum(xs**2) / len(src))) if with_scale else 1.0
    return R, mu_d - s * R @ mu_s, s


def match(est_stamps: np.ndarray, gt_stamps: np.ndarray, max_diff: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (into the estimate, into the ground truth) as evo associates them: the shorter
    trajectory's stamps are matched to the longer's.

    Raises:
        ValueError: no stamps match within ``max_diff`` seconds.
    """
    est_stamps, gt_stamps = np.asarray(est_stamps, float), np.asarray(gt_stamps, float)
    if len(est_stamps) <= len(gt_stamps):
        i_est, i_gt = associate(est_stamps, gt_stamps, max_diff)
    else:
        i_gt, i_est = associate(gt_stamps, est_stamps, max_diff)
    if len(i_est) == 0:
        raise ValueError(f"no matching timestamps within {max_diff} s between estimate and ground truth")
    return i_est, i_gt


@dataclass(frozen=True)
class ATEResult:
    """Translation errors after alignment, in metres."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    matched: int
    """Number of timestamp-matched pose pairs."""
    errors: np.ndarray
    """[matched] per-pose errors."""
    stamps: np.ndarray
    """[matched] timestamps of the estimate's matched poses."""
    alignment: np.ndarray
    """4x4 similarity applied to the estimate (scale in the rotation block when aligned with scale)."""


def ate(est_stamps: np.ndarray, est_poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray,
        align: bool = True, with_scale: bool = False, max_diff: float = 0.01) -> ATEResult:
    """ATE of an estimated trajectory against ground truth (camera-to-world poses [N, 4, 4]).

    Poses are paired by :func:`match`; the estimate's positions are aligned onto the ground truth
    (rigidly, or with scale) unless ``align`` is False.

    Raises:
        ValueError: no matching timestamps, or too few to align.
    """
    est_stamps = np.asarray(est_stamps, float)
    i_est, i_gt = match(est_stamps, gt_stamps, max_diff)
    p_est = np.asarray(est_poses)[i_est, :3, 3]
    p_gt = np.asarray(gt_poses)[i_gt, :3, 3]
    T = np.eye(4)
    if align:
        if len(i_est) < 3:
            raise ValueError(f"only {len(i_est)} matched poses: at least 3 are needed to align")
        R, t, s = umeyama(p_est, p_gt, with_scale)
        T[:3, :3], T[:3, 3] = s * R, t
    err = np.linalg.norm(p_est @ T[:3, :3].T + T[:3, 3] - p_gt, axis=1)
    return ATEResult(float(np.sqrt(np.mean(err**2))), float(err.mean()), float(np.median(err)),
                     float(err.std()), float(err.min()), float(err.max()), len(err), err,
                     est_stamps[i_est], T)


def ate_from_files(est_path: str | Path, gt_path: str | Path, align: bool = True, with_scale: bool = False,
                   max_diff: float = 0.01) -> ATEResult:
    """:func:`ate` of two TUM trajectory files (estimate, ground truth)."""
    est_t, est_T = read_tum(est_path)
    gt_t, gt_T = read_tum(gt_path)
    try:
        return ate(est_t, est_T, gt_t, gt_T, align, with_scale, max_diff)
    except ValueError as e:
        raise UserError(f"{e} (ground truth {gt_path})", path=est_path) from None
