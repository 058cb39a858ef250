"""Particle swarm templates (PST): fixed point sets in the unit 6-D ball that the tracker scales and
scores each iteration (ROSEFusion's randomized optimization, RemixFusion appendix).

Row 0 of every template is the origin (the current pose itself); the other rows are spread evenly over
the ball by farthest-point sampling of a dense uniform sample, so a template covers the search region
with no clusters or holes. Templates are deterministic for their (size, index) and cached on disk
beside the kernel cache, since a 10 240-point template takes seconds to build.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_path

DIMS = 6  # rows read as [tx, ty, tz, qx, qy, qz]
CANDIDATES_PER_POINT = 4
VERSION = 2


def uniform_ball(n: int, rng: np.random.Generator, dims: int = DIMS) -> np.ndarray:
    """``n`` points uniformly distributed in the unit ball of ``dims`` dimensions."""
    directions = rng.normal(size=(n, dims))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * rng.uniform(0.0, 1.0, (n, 1)) ** (1.0 / dims)


def farthest_points(candidates: np.ndarray, n: int, first: np.ndarray) -> np.ndarray:
    """``n`` points: ``first``, then repeatedly the candidate farthest from all points chosen so far."""
    chosen = np.empty((n, candidates.shape[1]), candidates.dtype)
    chosen[0] = first
    dist = np.sum((candidates - first) ** 2, axis=1)
    for i in range(1, n):
        k = int(np.argmax(dist))
        chosen[i] = candidates[k]
        np.minimum(dist, np.sum((candidates - candidates[k]) ** 2, axis=1), out=dist)
    return chosen


def build_template(size: int, index: int) -> np.ndarray:
    """The template ``index`` of ``size`` rows, [size, 6] float32 (row 0 = 0), built from scratch."""
    if size < 1:
        raise ValueError(f"a template needs at least one row, got {size}")
    rng = np.random.default_rng([VERSION, size, index])
    candidates = uniform_ball(size * CANDIDATES_PER_POINT, rng).astype(np.float32)
    return farthest_points(candidates, size, np.zeros(DIMS, np.float32)).astype(np.float32)


def template_cache_dir() -> Path:
    """Where built templates are kept (``$TAICHI_REMIX_CACHE/../pst`` or ``~/.cache/taichi-remix/pst``)."""
    from ..backend import kernel_cache_dir

    return kernel_cache_dir().parent / "pst"


def load_template(size: int, index: int, cache_dir: Path | None = None) -> np.ndarray:
    """Template ``index`` of ``size`` rows, from the disk cache or built (and cached) on first use."""
    folder = Path(cache_dir) if cache_dir is not None else template_cache_dir()
    path = folder / f"pst_v{VERSION}_{size}_{index}.npy"
    if path.is_file():
        try:
            cached = np.load(path)
            if cached.shape == (size, DIMS):
                return cached
        except (OSError, ValueError):
            pass  # a damaged cache entry is rebuilt below
    template = build_template(size, index)
    try:
        os.makedirs(folder, exist_ok=True)
        with atomic_path(path) as tmp:
            np.save(tmp, template)
    except OSError:  # an unwritable cache only costs the rebuild next time
        pass
    return template


def templates(sizes: tuple[int, ...], per_size: int, cache_dir: Path | None = None) -> dict[int, list[np.ndarray]]:
    """{size: [per_size templates]} for the tracker's schedule."""
    return {s: [load_template(s, i, cache_dir) for i in range(per_size)] for s in sizes}
