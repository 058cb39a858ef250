"""A generic folder: ``color/`` (or ``rgb/``) and ``depth/`` images paired by file stem.

Frames are sorted by stem in natural order (``2`` before ``10``); the timestamp is the frame index.
Intrinsics come from an Open3D ``PinholeCameraIntrinsic`` JSON file, ground truth optionally from a
TUM trajectory (by order when it has one pose per frame, else by timestamp = frame index) or an
Open3D ``.log`` (one pose per frame, in order).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import UserError
from ..frame import FrameRecord, Sequence
from ..trajectory import read_open3d_log, read_tum
from ._common import (Camera, Options, build_sequence, json_size, nearest, pair_images, read_json_object,
                      scan)

NAME = "generic"
NEEDS = "color/ or rgb/ beside depth/, image folders paired by file name"
DEPTH_SCALE = 1000.0
INTRINSIC_FILES = ("intrinsic.json", "intrinsics.json", "camera_intrinsic.json")
TRAJECTORY_FILES = ("groundtruth.txt", "trajectory.txt", "trajectory.log")

_IMAGE = re.compile(r"(.+)\.(?:png|jpe?g|tiff?|bmp|exr)", re.IGNORECASE)


def detect(root: Path) -> bool:
    """Whether ``root`` has a colour and a depth image folder."""
    return _color_folder(root) is not None and (root / "depth").is_dir()


def read(root: Path, options: Options) -> Sequence:
    """Open a generic colour + depth folder."""
    color = _color_folder(root)
    assert color is not None, "read() is only called on folders that detect() accepts"
    pairs = pair_images(scan(color, _IMAGE, str), scan(root / "depth", _IMAGE, str), sort_key=_natural)
    poses = _trajectory(root, len(pairs), options.tolerance)
    records = [FrameRecord(float(i), rgb, depth, pose)
               for i, ((_, rgb, depth), pose) in enumerate(zip(pairs, poses))]
    return build_sequence(root, NAME, records, options, lambda: _camera(root),
                          " or ".join(INTRINSIC_FILES) + " (Open3D PinholeCameraIntrinsic)", DEPTH_SCALE)


def _color_folder(root: Path) -> Path | None:
    return next((root / name for name in ("color", "rgb") if (root / name).is_dir()), None)


def _natural(stem: str) -> tuple[Any, ...]:
    # re.split with a group alternates text and digit runs, so equal positions compare like with like.
    return tuple(int(p) if i % 2 else p for i, p in enumerate(re.split(r"(\d+)", stem)))


def _camera(root: Path) -> Camera | None:
    path = next((root / name for name in INTRINSIC_FILES if (root / name).is_file()), None)
    if path is None:
        return None
    data = read_json_object(path)
    m = data.get("intrinsic_matrix")
    if not isinstance(m, list) or len(m) != 9 or not all(isinstance(v, (int, float)) for v in m):
        raise UserError("'intrinsic_matrix' must be 9 numbers (a 3x3 matrix, column-major)", path=path)
    width, height = json_size(data, "width", path), json_size(data, "height", path)
    # Column-major, as Open3D writes it: fx, 0, 0, 0, fy, 0, cx, cy, 1.
    return Camera(m[0], m[4], m[6], m[7], source=str(path), width=width, height=height)


def _trajectory(root: Path, n_frames: int, tolerance: float) -> list[np.ndarray | None]:
    path = next((root / name for name in TRAJECTORY_FILES if (root / name).is_file()), None)
    if path is None:
        return [None] * n_frames
    if path.suffix == ".log":
        poses = read_open3d_log(path)
        if len(poses) != n_frames:
            raise UserError(f"{len(poses)} poses for {n_frames} frames (an Open3D .log needs one per frame)",
                            path=path)
        return list(poses)
    times, tum_poses = read_tum(path)
    if len(tum_poses) == n_frames:
        return list(tum_poses)
    order = np.argsort(times, kind="stable")
    pick, dist = nearest(times[order], np.arange(n_frames, dtype=np.float64))
    return [tum_poses[order[k]] if d <= tolerance else None for k, d in zip(pick, dist)]
