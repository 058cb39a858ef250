"""Smooth, handheld-like camera paths along a scene's closed control polygon.

The path is a closed uniform cubic B-spline (C2, so the turning rate is continuous) through the free
space of the scene, walked at 1-2 cm per frame and slowed where the view turns fast, so that a frame
never turns more than about 1.5 degrees. The eye height, pitch, roll and a slow side-to-side look vary
with the distance walked; a small shake varies with time. Long sequences walk the loop again.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..geometry import make_pose, so3_exp

if TYPE_CHECKING:
    from .scene import Scene

EYE_HEIGHTS = (1.2, 1.4, 1.6)   # range of the camera height, used to check clearances
STEP = 0.015                     # nominal walk per frame (m)
MIN_STEP = 0.008                 # slowest walk per frame (m)
MAX_TURN = math.radians(1.2)     # turn per frame the walking speed allows (before the shake)
MIN_CLEARANCE = 0.3              # camera centre to any surface


def bspline_loop(ctrl: np.ndarray, per_segment: int) -> tuple[np.ndarray, np.ndarray]:
    """Samples of the closed uniform cubic B-spline of control points [K, D].

    Returns:
        points [K * per_segment, D] and their derivatives with respect to the segment parameter.
    """
    ctrl = np.asarray(ctrl, dtype=np.float64)
    u = np.arange(per_segment)[:, None] / per_segment
    basis = np.hstack([(1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3]) / 6
    dbasis = np.hstack([-(1 - u) ** 2, 3 * u**2 - 4 * u, -3 * u**2 + 2 * u + 1, u**2]) / 2
    # Segment k runs from near control point k to near k + 1.
    windows = ctrl[(np.arange(len(ctrl))[:, None] + np.arange(-1, 3)) % len(ctrl)]  # [K, 4, D]
    points = np.einsum("mj,kjd->kmd", basis, windows).reshape(-1, ctrl.shape[1])
    derivs = np.einsum("mj,kjd->kmd", dbasis, windows).reshape(-1, ctrl.shape[1])
    return points, derivs


def _look(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-world rotations [N, 3, 3] (OpenCV axes) looking along yaw/pitch, z up, rolled."""
    f = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)  # f x up, normalised
    down = np.cross(f, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    return np.stack([c * right + s * down, c * down - s * right, f], -1)


class _Wave:
    """A sum of sinusoids a * sin(2 pi x / period + phase) with seeded phases, and its slope bound."""

    def __init__(self, terms: list[tuple[float, float]], rng: np.random.Generator, dim: int = 1):
        self.amp = np.array([a for a, _ in terms])
        self.period = np.array([p for _, p in terms])
        self.phase = rng.uniform(0, 2 * np.pi, (dim, len(terms)))
        self.max_slope = float(np.sum(self.amp * 2 * np.pi / self.period))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        arg = 2 * np.pi * np.asarray(x, dtype=np.float64)[..., None, None] / self.period + self.phase
        out = (self.amp * np.sin(arg)).sum(-1)
        return out[..., 0] if out.shape[-1] == 1 else out


def camera_path(scene: Scene, frames: int, rng: np.random.Generator, start: float = 0.0) -> np.ndarray:
    """Camera-to-world poses [frames, 4, 4] walking ``scene``'s loop (deterministic given ``rng``).

    Args:
        start: where the walk begins, as a fraction of the loop (0: at the first control point).
    """
    ctrl = np.column_stack([scene.path, scene.gaze])
    dense, deriv = bspline_loop(ctrl, 400)
    seg = np.linalg.norm(np.roll(dense[:, :2], -1, axis=0) - dense[:, :2], axis=1)
    s_table = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    length = float(seg.sum())
    heading = np.unwrap(np.arctan2(deriv[:, 1], deriv[:, 0]))
    # Turning rate of the view per metre walked, from the path's curvature and the gaze changes.
    turn_rate = np.abs(np.gradient(heading + dense[:, 2], s_table))

    height = _Wave([(0.1, 4.3), (0.04, 1.9)], rng)
    pitch = _Wave([(0.12, 3.7), (0.03, 1.3)], rng)
    roll = _Wave([(0.035, 2.9)], rng)
    sway = _Wave([(0.3, 6.1)], rng)
    speed = _Wave([(0.25, 97.0)], rng)
    shake_t = _Wave([(0.006, 61.0), (0.003, 23.0)], rng, dim=3)
    shake_r = _Wave([(0.005, 47.0), (0.002, 19.0)], rng, dim=3)
    other_rate = pitch.max_slope + roll.max_slope + sway.max_slope

    i = np.arange(frames)
    pace = STEP * (1.0 + speed(i))
    s = length * (start % 1.0)
    walked = np.empty(frames)
    for k in range(frames):  # each step depends on where the last one ended
        walked[k] = s
        rate = np.interp(s % length, s_table, turn_rate, period=length) + other_rate
        s += max(MIN_STEP, min(pace[k], MAX_TURN / rate))

    at = walked % length
    xy = np.stack([np.interp(at, s_table, dense[:, k], period=length) for k in range(2)], -1)
    tx = np.interp(at, s_table, deriv[:, 0], period=length)
    ty = np.interp(at, s_table, deriv[:, 1], period=length)
    gaze = np.interp(at, s_table, dense[:, 2], period=length)
    yaw = np.arctan2(ty, tx) + gaze + sway(walked)
    rot = _look(yaw, -0.2 + pitch(walked), roll(walked))
    t = np.column_stack([xy, 1.4 + height(walked)])
    rot = rot @ so3_exp(shake_r(i))
    return make_pose(rot, t + shake_t(i))
