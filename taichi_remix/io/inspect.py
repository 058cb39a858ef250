"""A human-readable summary of a sequence (``taichi-remix info``)."""

from __future__ import annotations

import numpy as np

from .frame import Sequence


def describe(seq: Sequence, probe_frames: int = 3) -> list[tuple[str, str]]:
    """(label, value) rows: layout, frame count, resolution, intrinsics, depth range, ground truth.

    Reads the first ``probe_frames`` frames for the depth range.
    """
    intr = seq.intrinsics
    rows = [("sequence", str(seq.path)), ("layout", seq.layout), ("frames", str(len(seq))),
            ("resolution", f"{intr.width}x{intr.height}"),
            ("intrinsics", f"fx={intr.fx:g} fy={intr.fy:g} cx={intr.cx:g} cy={intr.cy:g}"),
            ("depth scale", f"{seq.depth_scale:g} per metre")]
    stamps = seq.timestamps
    if len(stamps):
        rows.append(("timestamps", f"{stamps[0]:.6f} .. {stamps[-1]:.6f}"))
    n_probe = min(probe_frames, len(seq))
    depths = [seq[i].depth for i in range(n_probe)]
    valid = np.concatenate([d[d > 0] for d in depths]) if depths else np.zeros(0)
    n_pixels = sum(d.size for d in depths)
    if valid.size:
        median = float(np.median(valid))
        rows.append(("depth", (f"{valid.min():.3f} .. {valid.max():.3f} m, median {median:.3f} m, "
                               f"{100 * valid.size / n_pixels:.1f}% valid (first {n_probe} frames)")))
    else:
        rows.append(("depth", f"no valid depth in the first {n_probe} frames"))
    n_gt = sum(r.gt_pose is not None for r in seq.records)
    rows.append(("ground truth", f"yes ({n_gt} of {len(seq)} frames)" if n_gt else "no"))
    return rows
