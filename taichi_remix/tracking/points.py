"""The pixels a frame is tracked by: valid depth within the cut-off, off depth edges, not seen at a
grazing angle (the authors score only pixels with a valid normal and cut depth at ``cut_dist``).

Why each filter matters, measured on the deep synthetic hall (4-5 m, 320x240):
- a grazing surface (a floor 4 m away) has a projective TSDF several times steeper than its metric
  distance, so its points dominate the mean |TSDF| and their nearest-voxel values jump by whole
  truncations between neighbouring voxels: the search then trades a 1.5 cm lateral error for them;
- pixels on a depth edge mix foreground and background and have no surface to fit;
- far depth carries noise beyond the truncation (Kinect v1: 2.6 cm at 4 m against a 3 cm band), and
  outliers at tens of metres (RealSense) land outside the volume altogether.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Intrinsics, pixel_rays


@dataclass(frozen=True)
class PointFilter:
    """Which pixels may be tracked by."""

    max_depth: float = 0.0
    """Depth cut-off in metres (0 = none)."""
    min_normal_cos: float = 0.0
    """Least |cos| between the viewing ray and the surface normal (0 = every pixel with a normal)."""
    normal_step: int = 2
    """Pixel offset of the central differences that estimate the normal (scaled with width / 640)."""
    depth_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Sensor noise model (a, b, z0): sigma(z) = a + b (z - z0)^2 metres; (0, 0, 0) = unweighted points."""
    sigma_floor: float = 0.003
    """Noise added in quadrature to the sensor's (the map's own error, metres)."""
    edge_jump: float = float("inf")
    """Neighbours ``normal_step`` px away that differ by more than this fraction of the depth per pixel
    make the pixel an edge (inf = no edge test)."""


def trackable(depth: np.ndarray, intr: Intrinsics, f: PointFilter) -> np.ndarray:
    """[H, W] bool: pixels with valid depth within the cut-off, a normal off depth edges, not grazing."""
    depth = np.asarray(depth, dtype=np.float32)
    ok = depth > 0
    if f.max_depth > 0:
        ok &= depth <= f.max_depth
    step = max(1, round(f.normal_step * intr.width / 640))
    h, w = depth.shape
    if (not np.isfinite(f.edge_jump) and f.min_normal_cos <= 0) or h <= 2 * step or w <= 2 * step:
        return ok  # no filter needs the neighbours (the default): skip the per-frame work
    pad = np.pad(depth, step, mode="constant")
    around = [pad[step:-step, :-2 * step], pad[step:-step, 2 * step:], pad[:-2 * step, step:-step],
              pad[2 * step:, step:-step]]
    near, far = np.minimum.reduce(around), np.maximum.reduce(around)
    if np.isfinite(f.edge_jump):
        ok &= (near > 0) & (far - near <= f.edge_jump * depth * 2 * step)
    if f.min_normal_cos > 0:  # a normal needs its four neighbours
        ok &= near > 0
        rays = pixel_rays(intr).astype(np.float32)
        pts = rays * depth[..., None]
        pad3 = np.pad(pts, ((step, step), (step, step), (0, 0)), mode="edge")
        du = pad3[step:-step, 2 * step:] - pad3[step:-step, :-2 * step]
        dv = pad3[2 * step:, step:-step] - pad3[:-2 * step, step:-step]
        n = np.cross(du, dv)
        cos = np.abs(np.sum(n * rays, axis=-1)) / np.maximum(
            np.linalg.norm(n, axis=-1) * np.linalg.norm(rays, axis=-1), 1e-12)
        ok &= cos >= f.min_normal_cos
    return ok


def point_weights(z: np.ndarray, f: PointFilter) -> np.ndarray | None:
    """Weights 1 / sigma(z) of points at depths ``z`` (mean 1), or None without a noise model.

    The fitness is a mean |TSDF| (an L1 cost), whose efficient weights are the inverse noise: a point
    at 1 m (Kinect v1: 1.6 mm) then counts as much as 6 points at 3 m (1.4 cm).
    """
    a, b, z0 = f.depth_sigma
    if a <= 0 and b <= 0:
        return None
    sigma = a + b * (np.asarray(z, np.float64) - z0) ** 2
    w = 1.0 / np.sqrt(sigma**2 + f.sigma_floor**2)
    return (w / max(float(w.mean()), 1e-12)).astype(np.float32) if len(w) else w.astype(np.float32)


class FramePoints:
    """A frame's trackable pixels, computed once, sampled on shifted grids by the search iterations."""

    def __init__(self, depth: np.ndarray, intr: Intrinsics, f: PointFilter):
        self.filter = f
        self.depth = np.asarray(depth, dtype=np.float32)
        self.mask = trackable(self.depth, intr, f)
        self.rays = pixel_rays(intr)
        self.width = intr.width

    def sample(self, stride: int, offset: int) -> np.ndarray:
        """Camera-frame points [M, 3] of the trackable pixels on a grid of ``stride`` shifted by ``offset``.

        ``stride`` is the pixel stride at 640 pixels of width, scaled to the frame's width, so a frame
        yields about as many points as the paper's 640x480 frames at any resolution.
        """
        step, o = self._grid(stride, offset)
        keep = self.mask[o::step, o::step]
        return self.rays[o::step, o::step][keep] * self.depth[o::step, o::step][keep, None]

    def values(self, image: np.ndarray, stride: int, offset: int) -> np.ndarray:
        """``image`` [H, W] at the pixels of :meth:`sample` with the same ``stride`` and ``offset``, in its order."""
        step, o = self._grid(stride, offset)
        return image[o::step, o::step][self.mask[o::step, o::step]]

    def _grid(self, stride: int, offset: int) -> tuple[int, int]:
        step = max(1, round(stride * self.width / 640))
        return step, offset % step
