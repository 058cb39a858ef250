"""Rendering metrics: the reconstructed mesh rendered at the estimated poses against the input frames.

PSNR, SSIM and depth L1 per frame over the pixels with valid input depth that the mesh covers (the
paper filters pixels with missing depth, after SplaTAM); ``coverage`` says which share of the
valid-depth pixels the mesh covers at all. The paper volume-renders its field; we rasterise the meshes a
run writes (:class:`~.raster.MeshRenderer`), so ``taichi-remix eval`` reproduces the figures from the run
folder alone. LPIPS needs network weights that cannot be fetched offline and is not computed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skimage.metrics import structural_similarity


@dataclass(frozen=True)
class FrameScores:
    """One frame's rendering scores."""

    psnr: float
    """dB, colours in [0, 1]."""
    ssim: float
    depth_l1: float
    """Mean absolute depth difference, metres."""
    coverage: float
    """Share of valid-depth pixels the rendering covers."""


def frame_scores(rgb: np.ndarray, depth: np.ndarray, rendered_rgb: np.ndarray,
                 rendered_depth: np.ndarray) -> FrameScores:
    """Scores of a rendering (float RGB in [0, 1], depth in metres, 0 = empty) against an input frame
    (uint8 RGB, depth in metres, 0 = missing). A frame the rendering does not cover scores nan."""
    valid = depth > 0
    mask = valid & (rendered_depth > 0)
    coverage = float(mask.sum() / max(valid.sum(), 1))
    if not mask.any():
        return FrameScores(float("nan"), float("nan"), float("nan"), coverage)
    truth = rgb.astype(np.float64) / 255.0
    rendered = np.asarray(rendered_rgb, dtype=np.float64)
    mse = float(np.mean((rendered[mask] - truth[mask]) ** 2))
    psnr = 10.0 * np.log10(1.0 / max(mse, 1e-12))
    _, ssim_map = structural_similarity(truth, rendered, channel_axis=2, data_range=1.0, full=True)
    ssim = float(ssim_map[mask].mean())
    depth_l1 = float(np.abs(rendered_depth[mask] - depth[mask]).mean())
    return FrameScores(psnr, ssim, depth_l1, coverage)


def summarise(scores: dict[int, FrameScores]) -> dict[str, float | int | list[int]]:
    """Means over the frames with a score (metrics.json's ``rendering`` entry of one mesh)."""
    rows = [s for s in scores.values() if np.isfinite(s.psnr)]
    mean = (lambda key: float(np.mean([getattr(s, key) for s in rows]))) if rows else (lambda key: float("nan"))
    return {"psnr_db": mean("psnr"), "ssim": mean("ssim"), "depth_l1_m": mean("depth_l1"),
            "coverage": float(np.mean([s.coverage for s in scores.values()])) if scores else float("nan"),
            "frames": sorted(scores)}
