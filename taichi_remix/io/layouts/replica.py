"""Replica in the NICE-SLAM layout: ``results/frameNNNNNN.jpg``, ``results/depthNNNNNN.png``, ``traj.txt``.

The folder given is the scene folder (holding ``results/``) or its parent, which holds
``cam_params.json`` and exactly one scene folder. ``cam_params.json`` may sit in either. Line k of
``traj.txt`` is the pose of frame k; the frames are the image pairs present (NICE-SLAM's downloads list
poses for frames that a trimmed copy may lack). Timestamps are the frame numbers.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

from ...errors import UserError
from ..frame import FrameRecord, Sequence
from ..trajectory import read_matrix_per_line
from ._common import (Camera, Options, build_sequence, json_number, json_size, pair_images, read_json_object,
                      scan)

NAME = "replica"
NEEDS = ("results/frameNNNNNN.jpg and results/depthNNNNNN.png, in the folder or in its one scene "
         "subfolder beside cam_params.json")
DEPTH_SCALE = 6553.5

_COLOR = re.compile(r"frame(\d+)\.(?:jpg|png)")
_DEPTH = re.compile(r"depth(\d+)\.png")


def detect(root: Path) -> bool:
    """Whether ``root`` is a Replica scene folder or the parent of scene folders."""
    return bool(_scenes(root))


def read(root: Path, options: Options) -> Sequence:
    """Open a Replica (NICE-SLAM layout) sequence."""
    scenes = _scenes(root)
    if len(scenes) > 1:
        raise UserError(f"holds {len(scenes)} scene folders ({', '.join(p.name for p in scenes)}): "
                        "give one of them", path=root)
    scene = scenes[0]
    traj = scene / "traj.txt"
    poses = read_matrix_per_line(traj) if traj.is_file() else []
    records = [FrameRecord(float(n), rgb, depth, poses[n] if n < len(poses) else None)
               for n, rgb, depth in pair_images(scan(scene / "results", _COLOR, int),
                                                scan(scene / "results", _DEPTH, int))]
    params = next((p for p in (scene / "cam_params.json", scene.resolve().parent / "cam_params.json")
                   if p.is_file()), None)
    scale = DEPTH_SCALE
    if params is not None and options.depth_scale is None:
        scale = _depth_scale(params)
    return build_sequence(scene, NAME, records, options,
                          lambda: None if params is None else _camera(params),
                          "cam_params.json in the scene folder or its parent", scale)


def _scenes(root: Path) -> list[Path]:
    if (root / "results").is_dir():
        return [root]
    if (root / "cam_params.json").is_file():
        return sorted(p for p in root.iterdir() if (p / "results").is_dir())
    return []


def _camera_block(path: Path) -> dict:
    camera = read_json_object(path).get("camera")
    if not isinstance(camera, dict):
        raise UserError("expected a 'camera' object with w, h, fx, fy, cx, cy", path=path)
    return camera


def _camera(path: Path) -> Camera:
    camera = _camera_block(path)
    fx, fy, cx, cy = (json_number(camera, k, path) for k in ("fx", "fy", "cx", "cy"))
    return Camera(fx, fy, cx, cy, source=str(path), width=json_size(camera, "w", path),
                  height=json_size(camera, "h", path))


def _depth_scale(path: Path) -> float:
    camera = _camera_block(path)
    if "scale" not in camera:
        return DEPTH_SCALE
    scale = json_number(camera, "scale", path)
    if not (scale > 0 and math.isfinite(scale)):
        raise UserError(f"'scale' (depth units per metre) must be positive, got {scale:g}", path=path)
    return scale
