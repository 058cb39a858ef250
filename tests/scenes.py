"""Analytic depth images for volume tests: planes and spheres seen by a pinhole camera."""

import numpy as np

from taichi_remix.geometry import Intrinsics, pixel_rays

SMALL = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)


def plane_depth(intr: Intrinsics, pose: np.ndarray, normal, offset: float, max_depth: float = 8.0) -> np.ndarray:
    """z-depth of the plane ``normal . x = offset`` (world) seen from camera-to-world ``pose``."""
    rays = pixel_rays(intr) @ pose[:3, :3].T  # world directions whose camera z is 1
    n = np.asarray(normal, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (offset - n @ pose[:3, 3]) / (rays @ n)
    t[~np.isfinite(t) | (t <= 0) | (t > max_depth)] = 0
    return t.astype(np.float32)


def sphere_depth(intr: Intrinsics, pose: np.ndarray, center, radius: float) -> np.ndarray:
    """z-depth of the near side of a sphere (0 where the ray misses it)."""
    rays = pixel_rays(intr) @ pose[:3, :3].T
    oc = pose[:3, 3] - np.asarray(center, float)
    a = np.sum(rays * rays, -1)
    b = 2 * rays @ oc
    c = oc @ oc - radius**2
    disc = b * b - 4 * a * c
    t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0)
    return np.where(t > 0, t, 0).astype(np.float32)


def colour_image(intr: Intrinsics, seed: int = 0) -> np.ndarray:
    """A random uint8 colour image."""
    return np.random.default_rng(seed).integers(0, 256, (intr.height, intr.width, 3), dtype=np.uint8)
