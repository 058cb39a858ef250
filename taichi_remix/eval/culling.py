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

from ..geometry import Intrinsics, measured_depth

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
    for depth, pose in views:
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        z, measured, _ = measured_depth(points[todo], depth, pose, intrinsics)
        seen[todo[(measured > 0) & (z <= measured + tolerance)]] = True
    return seen
