"""A Kinect-like sensor model applied to exact renders.

Depth: Gaussian noise growing with depth, disparity quantisation, dropouts along depth discontinuities
and at random pixels, and the sensor's working range. Colour: slight Gaussian noise.
"""

from __future__ import annotations

import cv2
import numpy as np

MIN_RANGE = 0.3   # metres
MAX_RANGE = 6.0
_DISPARITY = 1.0 / 2.85e-3  # disparity units per inverse metre: a step of 2.85e-3 * z^2 in depth
_EDGE_JUMP = 0.05           # relative depth jump between neighbours that makes an edge
_EDGE_DROP = 0.85           # chance that a pixel near an edge is missing
_RANDOM_DROP = 0.005        # chance that any pixel is missing
_COLOR_SIGMA = 0.012


def depth_sigma(z: np.ndarray) -> np.ndarray:
    """Standard deviation (m) of the Gaussian depth noise at depth ``z`` (m)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def quantisation_step(z: np.ndarray) -> np.ndarray:
    """Depth step (m) of one disparity unit at depth ``z`` (m)."""
    return z**2 / _DISPARITY


def in_range(depth: np.ndarray) -> np.ndarray:
    """Pixels whose depth the sensor can measure at all."""
    return (depth >= MIN_RANGE) & (depth <= MAX_RANGE)


def _edges(depth: np.ndarray) -> np.ndarray:
    """Pixels within one pixel of a depth discontinuity (or of missing depth)."""
    edge = np.zeros(depth.shape, dtype=np.uint8)
    for axis in (0, 1):
        a = depth.take(np.arange(depth.shape[axis] - 1), axis=axis)
        b = depth.take(np.arange(1, depth.shape[axis]), axis=axis)
        jump = np.abs(a - b) > _EDGE_JUMP * np.minimum(a, b)
        lo = [slice(None)] * 2
        hi = [slice(None)] * 2
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        edge[tuple(lo)] |= jump
        edge[tuple(hi)] |= jump
    return cv2.dilate(edge, np.ones((3, 3), np.uint8)) > 0


def kinect(depth: np.ndarray, rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Sensor readings of an exact frame.

    Args:
        depth: [H, W] exact z-depth in metres, 0 = no surface.
        rgb: [H, W, 3] exact colours in [0, 1].
        rng: the sequence's generator; the same number of values is drawn for every frame.

    Returns:
        Noisy depth (0 = missing, else within [MIN_RANGE, MAX_RANGE]) and noisy colours in [0, 1].
    """
    drop = (_edges(depth) & (rng.random(depth.shape) < _EDGE_DROP)) | (rng.random(depth.shape) < _RANDOM_DROP)
    noisy = depth + rng.standard_normal(depth.shape) * depth_sigma(depth)
    valid = (depth > 0) & (noisy > 0) & ~drop
    with np.errstate(divide="ignore"):
        noisy = np.where(valid, _DISPARITY / np.round(_DISPARITY / np.where(valid, noisy, 1.0)), 0.0)
    noisy[~in_range(noisy)] = 0.0
    color = np.clip(rgb + rng.normal(0.0, _COLOR_SIGMA, rgb.shape), 0.0, 1.0)
    return noisy, color
