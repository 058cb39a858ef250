"""What the layout readers share: the user's overrides, intrinsics resolution, file scanning, parsers."""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ...errors import UserError
from ...geometry import Intrinsics
from ..frame import FrameRecord, Sequence
from ..images import read_depth
from ..textfile import read_number_rows

Key = TypeVar("Key", bound=Hashable)
MAX_IMAGE_SIZE = 100_000
"""Pixels along an image axis that a camera file may declare."""


@dataclass(frozen=True)
class Options:
    """The user's overrides, already checked by :func:`taichi_remix.io.sequence.open_sequence`.

    Attributes:
        intrinsics: (fx, fy, cx, cy) replacing the layout's intrinsics, or None.
        depth_scale: depth units per metre replacing the layout's default, or None.
        tolerance: seconds within which timestamps of different streams are matched.
        sort_timestamps: sort list files whose timestamps go backwards, instead of keeping the file's
            order (the recording's, as recorders write them; a clock reset every frame goes backwards).
    """

    intrinsics: tuple[float, float, float, float] | None = None
    depth_scale: float | None = None
    tolerance: float = 0.02
    sort_timestamps: bool = False


@dataclass(frozen=True)
class Camera:
    """Intrinsics as a layout's file gives them; a size of None is read off the first depth image."""

    fx: float
    fy: float
    cx: float
    cy: float
    source: str
    width: int | None = None
    height: int | None = None


def build_sequence(root: Path, layout: str, records: list[FrameRecord], options: Options,
                   camera: Callable[[], Camera | None], camera_hint: str, depth_scale: float,
                   invalid_depth: int | None = None, resize_color: bool = False) -> Sequence:
    """Resolve the intrinsics and depth scale and wrap ``records`` in a lazy :class:`Sequence`.

    Args:
        root: the sequence folder.
        layout: the layout name.
        records: frames in playback order.
        options: the user's overrides.
        camera: reads the layout's intrinsics (None when it has none); only called without an
            ``--intrinsics`` override, so that the flag also works around a broken file.
        camera_hint: what the layout would read intrinsics from, for the error when there are none.
        depth_scale: the layout's depth units per metre.
        invalid_depth: see :class:`Sequence`.
        resize_color: see :class:`Sequence`.

    Raises:
        UserError: no frames, no intrinsics, or intrinsics that make no sense (naming their source).
    """
    if not records:
        raise UserError(f"no frames found in this {layout} sequence", path=root)
    found = camera() if options.intrinsics is None else Camera(*options.intrinsics, source="--intrinsics")
    if found is None:
        raise UserError(f"no intrinsics: expected {camera_hint}, or pass --intrinsics fx,fy,cx,cy", path=root)
    width, height = found.width, found.height
    if width is None or height is None:
        # One depth image is the only pixel read at open time, and only when no file gives the size.
        height, width = read_depth(records[0].depth_path, 1.0)[0].shape
    intrinsics = Intrinsics(float(found.fx), float(found.fy), float(found.cx), float(found.cy), width, height)
    problem = intrinsics.problem()
    if problem:
        raise UserError(problem, path=found.source)
    scale = depth_scale if options.depth_scale is None else options.depth_scale
    return Sequence(root, layout, records, intrinsics, scale, invalid_depth, resize_color)


def scan(folder: Path, pattern: re.Pattern[str], key: Callable[[str], Key]) -> dict[Key, Path]:
    """The files of ``folder`` whose names match ``pattern`` in full, keyed by ``key(group 1)``.

    Raises:
        UserError: two files give the same key (e.g. ``frame-000001.color.png`` and ``.jpg``).
    """
    found: dict[Key, Path] = {}
    with os.scandir(folder) as entries:
        # Sorted so that which duplicate gets reported does not depend on the file system.
        for entry in sorted(entries, key=lambda e: e.name):
            match = pattern.fullmatch(entry.name)
            if match is None or not entry.is_file():
                continue
            k = key(match.group(1))
            if k in found:
                raise UserError(f"two images for one frame: {found[k].name} and {entry.name}", path=folder)
            found[k] = Path(entry.path)
    return found


def pair_images(colors: dict[Key, Path], depths: dict[Key, Path],
                sort_key: Callable[[Key], Any] | None = None) -> list[tuple[Key, Path, Path]]:
    """(key, colour path, depth path) for every frame, sorted by key (or by ``sort_key(key)``).

    Raises:
        UserError: a frame has only one of its two images (naming the lone file).
    """
    pairs = []
    for k in sorted(colors.keys() | depths.keys(), key=sort_key):
        if k not in depths:
            raise UserError("colour image without a depth image", path=colors[k])
        if k not in colors:
            raise UserError("depth image without a colour image", path=depths[k])
        pairs.append((k, colors[k], depths[k]))
    return pairs


def read_camera_matrix(path: Path) -> Camera:
    """A 3x3 camera matrix, or the upper-left 3x3 of a 4x4 one (ScanNet), as a :class:`Camera`."""
    values = [x for _, row in read_number_rows(path) for x in row]
    if len(values) not in (9, 16):
        raise UserError(f"expected a 3x3 or 4x4 camera matrix, found {len(values)} numbers", path=path)
    n = 3 if len(values) == 9 else 4
    K = np.array(values).reshape(n, n)
    return Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], source=str(path))


def read_json_object(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``.

    Raises:
        UserError: the file is not valid JSON or holds something other than an object.
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig", errors="replace"))
    except json.JSONDecodeError as e:
        raise UserError(f"not valid JSON ({e.msg} at line {e.lineno})", path=path) from None
    if not isinstance(data, dict):
        raise UserError("expected a JSON object", path=path)
    return data


def json_number(data: dict[str, Any], key: str, path: Path) -> float:
    """``data[key]`` as a float; a missing, non-numeric or non-finite entry (JSON readers take NaN, and
    1e400 as infinity) is a UserError naming ``key``."""
    value = data.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{key!r} must be a finite number, got {value!r}", path=path)
    return float(value)


def json_size(data: dict[str, Any], key: str, path: Path) -> int:
    """``data[key]`` as an image size in pixels (a whole number from 1 to :data:`MAX_IMAGE_SIZE`)."""
    value = json_number(data, key, path)
    if not (value == int(value) and 1 <= value <= MAX_IMAGE_SIZE):
        raise UserError(f"{key!r} must be a whole number of pixels from 1 to {MAX_IMAGE_SIZE}, got {value:g}",
                        path=path)
    return int(value)


def nearest(reference: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query, the index of the nearest value in the sorted, non-empty ``reference`` and the
    absolute difference to it."""
    j = np.searchsorted(reference, queries)
    lo = np.clip(j - 1, 0, len(reference) - 1)
    hi = np.clip(j, 0, len(reference) - 1)
    pick = np.where(np.abs(reference[hi] - queries) < np.abs(reference[lo] - queries), hi, lo)
    return pick, np.abs(reference[pick] - queries)
