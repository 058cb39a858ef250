"""Procedural surface colours, evaluated from a primitive's local coordinates.

Colours are view-independent on purpose: albedo times a fixed Lambertian term of the world normal, so
a surface point has the same colour in every frame (what a fusion engine's colour averaging assumes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATTERNS = ("checker", "stripes", "tiles", "waves", "rings")

# One fixed light from above and aside; 0.6 + 0.4 * cos keeps every face lit (no black undersides).
_LIGHT = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
# A smooth, low-contrast variation laid over every pattern so that no face is a flat colour.
_MOD_DIR = np.array([[0.61, 0.37, 0.23], [-0.29, 0.71, 0.41], [0.44, -0.33, 0.83]])


@dataclass(frozen=True)
class Material:
    """A procedural texture.

    Attributes:
        pattern: one of :data:`PATTERNS`.
        colors: 2 or 3 RGB colours in [0, 1] (tiles: two tile tints and the grout colour).
        scale: cell size or period in metres.
        axis: local axis of stripes and rings (0, 1, 2).
    """

    pattern: str
    colors: tuple[tuple[float, float, float], ...]
    scale: float = 0.1
    axis: int = 2

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS or len(self.colors) < 2 or self.scale <= 0:
            raise ValueError(f"bad material {self}")


def _hash(cells: np.ndarray) -> np.ndarray:
    """A pseudo-random value in [0, 1) per integer cell [N, 3] (stable across runs and platforms)."""
    x = np.sin(cells @ np.array([12.9898, 78.233, 37.719])) * 43758.5453
    return x - np.floor(x)


def albedo(material: Material, q: np.ndarray, n_local: np.ndarray) -> np.ndarray:
    """Albedo [N, 3] in [0, 1] at local points ``q`` [N, 3] with local unit normals ``n_local`` [N, 3]."""
    m = material
    cols = np.asarray(m.colors, dtype=np.float64)
    # The offset keeps cell boundaries away from faces that sit at round local coordinates.
    f = q / m.scale + np.array([0.313, 0.271, 0.157])
    if m.pattern == "checker":
        parity = np.floor(f).astype(np.int64).sum(axis=1) % 2
        out = cols[parity]
    elif m.pattern == "stripes":
        out = cols[np.floor(f[:, m.axis]).astype(np.int64) % len(cols)]
    elif m.pattern == "tiles":
        cells = np.floor(f)
        frac = f - cells
        # Grout only along the in-plane axes: the axis along the normal is constant on a face.
        in_plane = np.abs(n_local) < 0.7
        near_edge = (np.minimum(frac, 1.0 - frac) < 0.04) & in_plane
        tint = _hash(cells)[:, None]
        out = cols[0] * (1.0 - tint) + cols[1] * tint
        if len(cols) > 2:
            out = np.where(near_edge.any(axis=1)[:, None], cols[2], out)
    elif m.pattern == "waves":
        w = 0.5 + 0.5 * np.sin(2.0 * np.pi * (f @ _MOD_DIR.T))  # one phase per channel
        out = cols[0] * (1.0 - w) + cols[1] * w
    else:  # rings (wood-like), around the local axis
        other = [k for k in range(3) if k != m.axis]
        r = np.hypot(f[:, other[0]], f[:, other[1]]) + 0.15 * np.sin(3.0 * f[:, m.axis])
        w = (0.5 + 0.5 * np.sin(2.0 * np.pi * r))[:, None]
        out = cols[0] * (1.0 - w) + cols[1] * w
    mod = 1.0 + 0.12 * np.sin(2.0 * np.pi * (q @ _MOD_DIR[0]) / 0.9 + 1.3)
    return np.clip(out * mod[:, None], 0.0, 1.0)


def shade(normals: np.ndarray) -> np.ndarray:
    """The fixed Lambertian factor [N] of world unit normals [N, 3]."""
    return 0.6 + 0.4 * (normals @ _LIGHT)


def surface_color(material: Material, q: np.ndarray, n_local: np.ndarray, n_world: np.ndarray) -> np.ndarray:
    """Final RGB [N, 3] in [0, 1]: albedo times shading."""
    return np.clip(albedo(material, q, n_local) * shade(n_world)[:, None], 0.0, 1.0)
