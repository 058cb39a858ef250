"""Relative pose error between consecutive matched poses (``evo_rpe tum GT EST -a``, delta 1 frame)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import invert
from .ate import match


@dataclass(frozen=True)
class RPEResult:
    """Errors of the relative motion between consecutive matched poses."""

    translation_rmse: float
    """Metres."""
    translation_mean: float
    translation_max: float
    rotation_rmse: float
    """Degrees."""
    rotation_mean: float
    rotation_max: float
    pairs: int


def rpe(est_stamps: np.ndarray, est_poses: np.ndarray, gt_stamps: np.ndarray, gt_poses: np.ndarray,
        alignment: np.ndarray | None = None, max_diff: float = 0.01) -> RPEResult:
    """RPE over consecutive pairs of matched poses: ``E_i = (Q_i^-1 Q_i+1)^-1 (P_i^-1 P_i+1)`` with Q the
    ground truth and P the estimate.

    Args:
        alignment: a 4x4 similarity applied to the estimate first (the ATE's ``alignment``); a rigid one
            changes nothing, a scaled one scales the translations.

    Raises:
        ValueError: fewer than two matched poses.
    """
    i_est, i_gt = match(est_stamps, gt_stamps, max_diff)
    if len(i_est) < 2:
        raise ValueError(f"only {len(i_est)} matched poses: RPE needs at least 2")
    P = np.array(est_poses, dtype=np.float64)[i_est]
    if alignment is not None:
        scale = np.cbrt(np.linalg.det(alignment[:3, :3]))
        P = alignment @ P
        P[:, :3, :3] /= scale
    Q = np.asarray(gt_poses, dtype=np.float64)[i_gt]
    rel_est = invert(P[:-1]) @ P[1:]
    rel_gt = invert(Q[:-1]) @ Q[1:]
    E = invert(rel_gt) @ rel_est
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    cos = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    rot = np.degrees(np.arccos(cos))
    return RPEResult(float(np.sqrt(np.mean(trans**2))), float(trans.mean()), float(trans.max()),
                     float(np.sqrt(np.mean(rot**2))), float(rot.mean()), float(rot.max()), len(E))
