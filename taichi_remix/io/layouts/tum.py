"""TUM RGB-D benchmark folders: ``rgb.txt`` + ``depth.txt`` (or ``associations.txt``), ``groundtruth.txt``.

Colour and depth streams are paired like TUM's ``associate.py``: every (rgb, depth) pair closer than the
tolerance is a candidate, candidates are taken greedily from the closest, each frame used once. The
ground-truth pose of a frame is the one nearest its rgb timestamp, within the tolerance.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ...errors import UserError, warn
from ..frame import FrameRecord, Sequence
from ..trajectory import read_tum
from ..textfile import read_number_rows
from ._common import Camera, Options, build_sequence, nearest

NAME = "tum"
NEEDS = "rgb.txt and depth.txt, or associations.txt"
DEPTH_SCALE = 5000.0

# The calibration published with the benchmark for its three Kinects (640x480); the folder names of the
# original downloads say which one recorded a sequence.
_FREIBURG = {"1": (517.3, 516.5, 318.6, 255.3), "2": (520.9, 521.0, 325.1, 249.7),
             "3": (535.4, 539.2, 320.1, 247.6)}


def detect(root: Path) -> bool:
    """Whether ``root`` looks like a TUM sequence."""
    return ((root / "rgb.txt").is_file() and (root / "depth.txt").is_file()) \
        or (root / "associations.txt").is_file()


def read(root: Path, options: Options) -> Sequence:
    """Open a TUM sequence (see the module docstring for the pairing rules)."""
    assoc = root / "associations.txt"
    if assoc.is_file():
        times, rgb, depth = _read_associations(assoc, options.sort_timestamps)
        sources = (assoc.name, assoc.name)
    else:
        times, rgb, depth = _associate(root / "rgb.txt", root / "depth.txt", options.tolerance,
                                       options.sort_timestamps)
        sources = ("rgb.txt", "depth.txt")
    poses = _ground_truth(root / "groundtruth.txt", times, options.tolerance)
    records = [FrameRecord(float(t), root / r, root / d, p) for t, r, d, p in zip(times, rgb, depth, poses)]
    for record in records:
        for path, source in zip((record.rgb_path, record.depth_path), sources):
            if not os.path.isfile(path):
                raise UserError(f"image file not found (listed in {source})", path=path)
    return build_sequence(root, NAME, records, options, lambda: _camera(root),
                          "calibration.txt ('fx fy cx cy') or a rgbd_dataset_freiburgN_* folder name",
                          DEPTH_SCALE)


def _lines(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of the lines that are neither blank nor '#' comments."""
    if not path.is_file():
        raise UserError("file not found", path=path)
    text = path.read_text(encoding="utf-8-sig", errors="replace")
    return [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1)
            if line.strip() and not line.lstrip().startswith("#")]


def _read_list(path: Path, sort: bool) -> tuple[np.ndarray, list[str], bool]:
    """Timestamps and relative paths of a TUM list file in recording order (:func:`_ordered`), and
    whether that order is by time."""
    times, names, lines = [], [], []
    for lineno, line in _lines(path):
        parts = line.split(None, 1)
        if len(parts) < 2:
            raise UserError(f"line {lineno}: expected '<timestamp> <image path>'", path=path)
        times.append(_timestamp(parts[0], path, lineno))
        names.append(parts[1])
        lines.append(lineno)
    return _ordered(path, np.array(times, dtype=np.float64), names, lines, sort)


def _read_associations(path: Path, sort: bool) -> tuple[np.ndarray, list[str], list[str]]:
    """rgb timestamps, rgb paths and depth paths of an ``associations.txt`` (columns in either order)."""
    times, rgb, depth, lines = [], [], [], []
    for lineno, line in _lines(path):
        lines.append(lineno)
        values = line.split()
        if len(values) != 4:
            raise UserError(f"line {lineno}: expected '<time> <image> <time> <image>'", path=path)
        first_is_depth = "depth" in values[1].lower()
        if first_is_depth == ("depth" in values[3].lower()):
            raise UserError(f"line {lineno}: cannot tell which image is the depth one (expect 'depth' "
                            "in exactly one of the two paths)", path=path)
        c = 2 if first_is_depth else 0
        times.append(_timestamp(values[c], path, lineno))
        rgb.append(values[c + 1])
        depth.append(values[3 - c])
    times_ordered, order, _ = _ordered(path, np.array(times, dtype=np.float64), list(range(len(rgb))), lines, sort)
    return times_ordered, [rgb[i] for i in order], [depth[i] for i in order]


def _timestamp(text: str, path: Path, lineno: int) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value):
        raise UserError(f"line {lineno}: bad timestamp {text[:40]!r}", path=path)
    return value


def _ordered(path: Path, times: np.ndarray, items: list, lines: list[int], sort: bool
             ) -> tuple[np.ndarray, list, bool]:
    """(times, items, by time) in recording order: as the file lists them when their timestamps go
    backwards (recorders write frames in order; a clock reset every frame runs backwards), with one
    warning, unless ``sort``; else sorted, one entry per timestamp (:func:`_sorted_unique`)."""
    back = np.flatnonzero(times[1:] < times[:-1])
    if len(back) and not sort:
        more = f" and {len(back) - 1} more places" if len(back) > 1 else ""
        warn(f"{path}: timestamps go backwards (line {lines[back[0] + 1]}{more}): frames kept in the file's "
             "order (--sort-timestamps sorts them)")
        return times, items, False
    t, kept = _sorted_unique(path, times, items)
    return t, kept, True


def _sorted_unique(path: Path, times: np.ndarray, items: list) -> tuple[np.ndarray, list]:
    """``times`` sorted and ``items`` in the same order, the later entries of a repeated timestamp dropped;
    one warning names the file when anything had to change."""
    order = np.argsort(times, kind="stable")
    t = times[order]
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = t[1:] > t[:-1]
    unsorted = bool(np.any(times[1:] < times[:-1]))
    n_dup = int(len(t) - keep.sum())
    if unsorted or n_dup:
        what = ["timestamps out of order: sorted"] if unsorted else []
        what += [f"{n_dup} duplicated timestamp(s) dropped"] if n_dup else []
        warn(f"{path}: " + "; ".join(what))
    order = order[keep]
    return t[keep], [items[i] for i in order]


def _associate(rgb_list: Path, depth_list: Path, tolerance: float, sort: bool
               ) -> tuple[np.ndarray, list[str], list[str]]:
    """Pair the two streams one-to-one, closest pairs first; unpaired rgb frames are dropped (one warning).
    Lists in file order whose timestamps go backwards are paired line by line."""
    rgb_t, rgb, rgb_by_time = _read_list(rgb_list, sort)
    depth_t, depth, depth_by_time = _read_list(depth_list, sort)
    if not (rgb_by_time and depth_by_time):
        if len(rgb) != len(depth):
            raise UserError(f"timestamps that go backwards pair colour and depth line by line, but this file "
                            f"lists {len(rgb)} images and {depth_list.name} {len(depth)}: write an "
                            "associations.txt, or pass --sort-timestamps", path=rgb_list)
        return rgb_t, rgb, depth
    if not len(rgb_t) or not len(depth_t):
        return np.zeros(0), [], []  # an empty sequence, reported as such by build_sequence
    # Candidate pairs: for each rgb frame, the (sorted) depth frames within the tolerance. Their number
    # stays small, so this is linear where associate.py's all-pairs comparison is quadratic.
    lo = np.searchsorted(depth_t, rgb_t - tolerance, "left")
    hi = np.searchsorted(depth_t, rgb_t + tolerance, "right")
    counts = hi - lo
    ii = np.repeat(np.arange(len(rgb_t)), counts)
    jj = np.repeat(lo - (np.cumsum(counts) - counts), counts) + np.arange(int(counts.sum()))
    diff = np.abs(rgb_t[ii] - depth_t[jj])
    depth_of = np.full(len(rgb_t), -1)
    depth_used = np.zeros(len(depth_t), dtype=bool)
    order = np.lexsort((jj, ii, diff))  # closest first; ties broken by position, for determinism
    for i, j in zip(ii[order].tolist(), jj[order].tolist()):
        if depth_of[i] < 0 and not depth_used[j]:
            depth_of[i] = j
            depth_used[j] = True
    paired = depth_of >= 0
    if not paired.any():
        raise UserError(f"no rgb frame has a depth frame (from {depth_list.name}) within {tolerance:g} s",
                        path=rgb_list)
    if not paired.all():
        gap = float(nearest(depth_t, rgb_t[~paired])[1].max())
        warn(f"{rgb_list}: {int((~paired).sum())} rgb frame(s) without a depth frame within "
             f"{tolerance:g} s dropped (largest gap to the nearest depth frame {gap:.3f} s)")
    index = np.flatnonzero(paired)
    return rgb_t[index], [rgb[i] for i in index], [depth[j] for j in depth_of[index]]


def _ground_truth(path: Path, times: np.ndarray, tolerance: float) -> list[np.ndarray | None]:
    if not path.is_file():
        return [None] * len(times)
    gt_t, gt_poses = read_tum(path)
    order = np.argsort(gt_t, kind="stable")
    pick, dist = nearest(gt_t[order], times)
    return [gt_poses[order[k]] if d <= tolerance else None for k, d in zip(pick, dist)]


def _camera(root: Path) -> Camera | None:
    calib = root / "calibration.txt"
    if calib.is_file():
        rows = read_number_rows(calib)
        if not rows or len(rows[0][1]) < 4:
            raise UserError("expected 'fx fy cx cy' (then optional distortion) on the first line", path=calib)
        fx, fy, cx, cy = rows[0][1][:4]
        return Camera(fx, fy, cx, cy, source=str(calib))
    match = re.match(r"rgbd_dataset_freiburg([123])(_|$)", root.resolve().name)
    if match:
        return Camera(*_FREIBURG[match.group(1)], source=str(root), width=640, height=480)
    return None
