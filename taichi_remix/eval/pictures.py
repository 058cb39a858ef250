"""Pictures of a run for people: the trajectory against the ground truth, an error-coloured mesh, and
rendered views beside the input frames. Figures are drawn with matplotlib (Agg) and written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.atomic import atomic_path

ERROR_CMAP = "turbo"
UNSEEN_GREY = 0.6  # colour of mesh vertices culled from the evaluation


def _figure(*args, **kwargs):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, plt.figure(*args, **kwargs)


def _save(plt, fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def error_colors(errors: np.ndarray, max_error: float) -> np.ndarray:
    """[N, 3] colours in [0, 1] for per-vertex errors (metres): the error colour map from 0 to
    ``max_error``, grey where the error is nan (culled)."""
    from matplotlib import colormaps

    errors = np.asarray(errors, dtype=np.float64)
    colors = colormaps[ERROR_CMAP](np.clip(np.nan_to_num(errors) / max_error, 0.0, 1.0))[:, :3]
    colors[~np.isfinite(errors)] = UNSEEN_GREY
    return colors


def _ground_axes(gt: np.ndarray) -> np.ndarray:
    """Rows: two horizontal axes and the vertical one. z when the ground truth's own smallest spread is
    close to z (synthetic data are z up), else the trajectory's principal axes."""
    centred = gt - gt.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    if abs(vt[2, 2]) > 0.9 or np.ptp(centred[:, 2]) < 0.2 * np.ptp(centred[:, :2], axis=0).max():
        return np.eye(3)
    return vt


def trajectory_png(path: Path, stamps: np.ndarray, estimate: np.ndarray, truth: np.ndarray,
                   errors: np.ndarray, title: str) -> None:
    """Top view and height over time of the aligned estimate (coloured by ATE error) and the truth.

    Args:
        estimate, truth: [N, 3] matched positions, the estimate already aligned onto the truth.
        errors: [N] per-pose errors, metres.
    """
    axes = _ground_axes(truth)
    est, gt = estimate @ axes.T, truth @ axes.T
    t = np.asarray(stamps) - stamps[0]
    plt, fig = _figure(figsize=(11, 4.8))
    top, height = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    cm = 100 * np.asarray(errors)
    top.plot(gt[:, 0], gt[:, 1], "k-", lw=1.2, label="ground truth")
    dots = top.scatter(est[:, 0], est[:, 1], c=cm, cmap=ERROR_CMAP, s=9, vmin=0, label="estimate")
    top.plot(gt[0, 0], gt[0, 1], "ko", ms=6, mfc="none")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title("top view")
    top.legend(loc="best", fontsize=8)
    height.plot(t, gt[:, 2], "k-", lw=1.2, label="ground truth")
    height.scatter(t, est[:, 2], c=cm, cmap=ERROR_CMAP, s=9, vmin=0, label="estimate")
    height.set_xlabel("time (s)")
    height.set_ylabel("height (m)")
    height.set_title("height over time")
    fig.colorbar(dots, ax=[top, height], label="ATE error (cm)", shrink=0.85)
    fig.suptitle(title, fontsize=10)
    _save(plt, fig, path)


def view_png(path: Path, rgb: np.ndarray, depth: np.ndarray, rendered_rgb: np.ndarray,
             rendered_depth: np.ndarray, title: str) -> None:
    """Input colour and depth beside the rendering, with the depth error (valid input depth only)."""
    plt, fig = _figure(figsize=(12, 6.4))
    valid = depth > 0
    far = float(np.percentile(depth[valid], 99)) if valid.any() else 1.0
    error = np.where(valid & (rendered_depth > 0), 100 * np.abs(rendered_depth - depth), np.nan)
    panels = [(rgb, "input colour", {}), (np.clip(rendered_rgb, 0, 1), "rendered colour", {}),
              (np.where(rendered_depth > 0, 0.0, 1.0), "not covered (white)", {"cmap": "gray", "vmin": 0, "vmax": 1}),
              (np.where(valid, depth, np.nan), "input depth (m)", {"cmap": "viridis", "vmin": 0, "vmax": far}),
              (np.where(rendered_depth > 0, rendered_depth, np.nan), "rendered depth (m)",
               {"cmap": "viridis", "vmin": 0, "vmax": far}),
              (error, "|depth error| (cm)", {"cmap": ERROR_CMAP, "vmin": 0, "vmax": 5})]
    for k, (image, name, style) in enumerate(panels):
        ax = fig.add_subplot(2, 3, k + 1)
        shown = ax.imshow(image, **style)
        if "vmax" in style and k >= 3:
            fig.colorbar(shown, ax=ax, shrink=0.8)
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(plt, fig, path)
