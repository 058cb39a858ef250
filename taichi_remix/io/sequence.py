"""Opening an RGB-D sequence folder: layout detection, the user's overrides, frame selection."""

from __future__ import annotations

import math
import os
from pathlib import Path

from ..errors import UserError
from .frame import Sequence
from .layouts import DETECTION_ORDER, READERS, Options

LAYOUTS: tuple[str, ...] = tuple(READERS)  # ("tum", "3dmatch", "replica", "scannet", "generic")
ALIASES = {"7scenes": "3dmatch"}


DEPTH_SCALE_RANGE = (1e-3, 1e7)
"""Depth units per metre a 16-bit image may use (kilometres to tenths of a micrometre)."""

def detect_layout(path: str | os.PathLike) -> str:
    """The name of the layout of the sequence folder ``path``.

    Raises:
        UserError: the folder is missing or matches no layout (the message lists what each needs).
    """
    root = _folder(path)
    for name in DETECTION_ORDER:
        if READERS[name].detect(root):
            return name
    needs = "; ".join(f"{name} (needs {READERS[name].NEEDS})" for name in DETECTION_ORDER)
    raise UserError(f"unknown layout: expected one of {needs}", path=root)


def open_sequence(path: str | os.PathLike, dataset: str | None = None,
                  intrinsics: tuple[float, float, float, float] | None = None,
                  depth_scale: float | None = None, start: int = 0, stride: int = 1,
                  max_frames: int | None = None, tolerance: float = 0.02,
                  sort_timestamps: bool = False) -> Sequence:
    """Open the RGB-D sequence in ``path``; pixels are loaded only when frames are accessed.

    Args:
        path: the sequence folder.
        dataset: a layout name from :data:`LAYOUTS` (or "7scenes") overriding auto-detection.
        intrinsics: (fx, fy, cx, cy) overriding the layout's; the size is the first depth image's.
        depth_scale: depth units per metre in 16-bit images, overriding the layout's default.
        start, stride, max_frames: keep frames ``[start::stride][:max_frames]``.
        tolerance: seconds within which timestamps are matched (TUM streams, ground truth).
        sort_timestamps: sort TUM list files whose timestamps go backwards (default: keep their order).

    Raises:
        UserError: a missing folder, an unknown layout, no frames, a missing or malformed file,
            nonsensical intrinsics or arguments; the message is one line naming the culprit.
    """
    root = _folder(path)
    options = _options(intrinsics, depth_scale, tolerance, sort_timestamps)
    if dataset is None:
        name = detect_layout(root)
    else:
        name = ALIASES.get(dataset.lower(), dataset.lower())
        if name not in READERS:
            raise UserError(f"unknown dataset {dataset!r}: expected one of {', '.join(LAYOUTS)} "
                            f"(or {', '.join(ALIASES)})")
        if not READERS[name].detect(root):
            raise UserError(f"not a {name} sequence: expected {READERS[name].NEEDS}", path=root)
    sequence = READERS[name].read(root, options)
    selected = sequence.select(start, stride, max_frames)
    if not len(selected):
        raise UserError(f"start={start} is past the last frame (the sequence has {len(sequence)})", path=root)
    return selected


def _folder(path: str | os.PathLike) -> Path:
    root = Path(path)
    if not root.exists():
        raise UserError("sequence folder not found", path=root)
    if not root.is_dir():
        raise UserError("not a folder: give the sequence folder, not a file in it", path=root)
    return root


def _options(intrinsics: tuple[float, float, float, float] | None, depth_scale: float | None,
             tolerance: float, sort_timestamps: bool) -> Options:
    if intrinsics is not None:
        try:
            fx, fy, cx, cy = (float(v) for v in intrinsics)
        except (TypeError, ValueError):
            raise UserError(f"--intrinsics takes 4 numbers fx,fy,cx,cy, got {intrinsics!r}") from None
        intrinsics = (fx, fy, cx, cy)
    if depth_scale is not None and not (DEPTH_SCALE_RANGE[0] <= depth_scale <= DEPTH_SCALE_RANGE[1]):
        raise UserError(f"--depth-scale must be {DEPTH_SCALE_RANGE[0]:g} to {DEPTH_SCALE_RANGE[1]:g} depth units "
                        f"per metre (1000: millimetres), got {depth_scale:g}")
    if not (tolerance >= 0 and math.isfinite(tolerance)):
        raise UserError(f"--tolerance must be a non-negative number of seconds, got {tolerance}")
    return Options(intrinsics, depth_scale, tolerance, bool(sort_timestamps))
