"""Mesh culling for fair surface metrics (the paper's appendix, after NICE-SLAM): keep the parts of a
surface that some frame saw, judged by the frame's depth image.

A point survives when, in at least one of the views, it lies in front of the camera inside the image,
the depth image has a measurement at its pixel, and the point is not behind that measurement by more
than ``tolerance``. The reconstruction is culled with the estimated poses, the ground truth with the
ground-truth poses, both against the same (input) depth images.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ..geometry import Intrinsics, invert

TOLERANCE = 0.03  # metres a point may lie behind the measured depth and still count as seen


def seen_mask(points: np.ndarray, views: Iterable[tuple[np.ndarray, np.ndarray]], intrinsics: Intrinsics,
              tolerance: float = TOLERANCE) -> np.ndarray:
    """Which of ``points`` [N, 3] (world) some view saw.

    Args:
        views: (depth [H, W] metres with 0 = missing, camera-to-world pose 4x4) pairs.

    Returns:
        [N] bool.
    """
    points = np.asarray(points, dtype=np.float64)
    seen = np.zeros(len(points), dtype=bool)
    w, h = intrinsics.width, intrinsics.height
    for depth, pose in views:
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        w2c = invert(pose)
        cam = points[todo] @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        front = z > 1e-6
        z_safe = np.where(front, z, 1.0)
        u = np.round(intrinsics.fx * cam[:, 0] / z_safe + intrinsics.cx).astype(np.int64)
        v = np.round(intrinsics.fy * cam[:, 1] / z_safe + intrinsics.cy).astype(np.int64)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        measured = np.zeros(len(todo))
        measured[inside] = depth[v[inside], u[inside]]
        seen[todo[inside & (measured > 0) & (z <= measured + tolerance)]] = True
    return seen
