"""ScanNet exported frames: ``color/N.jpg``, ``depth/N.png`` (mm), ``pose/N.txt``, ``intrinsic/``.

Frames are sorted by N numerically. ScanNet marks frames its reconstruction lost with an all-inf pose;
they are kept, without ground truth. The exported colour images are larger than the depth ones
(1296x968 against 640x480) and are resized to the depth size on load; the intrinsics are the depth
camera's (``intrinsic/intrinsic_depth.txt``, 4x4 or 3x3). Timestamps are the frame numbers.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..frame import FrameRecord, Sequence
from ..trajectory import read_pose_file
from ._common import Options, build_sequence, pair_images, read_camera_matrix, scan

NAME = "scannet"
NEEDS = "color/ and depth/ folders beside pose/ or intrinsic/"
DEPTH_SCALE = 1000.0

_COLOR = re.compile(r"(\d+)\.(?:jpg|png)")
_DEPTH = re.compile(r"(\d+)\.png")


def detect(root: Path) -> bool:
    """Whether ``root`` looks like an exported ScanNet scan."""
    return (root / "color").is_dir() and (root / "depth").is_dir() \
        and ((root / "pose").is_dir() or (root / "intrinsic").is_dir())


def read(root: Path, options: Options) -> Sequence:
    """Open an exported ScanNet scan."""
    records = []
    for number, rgb, depth in pair_images(scan(root / "color", _COLOR, int),
                                          scan(root / "depth", _DEPTH, int)):
        pose = root / "pose" / f"{depth.stem}.txt"
        gt = read_pose_file(pose) if pose.is_file() else None
        records.append(FrameRecord(float(number), rgb, depth, gt))
    intrinsics_file = root / "intrinsic" / "intrinsic_depth.txt"
    return build_sequence(root, NAME, records, options,
                          lambda: read_camera_matrix(intrinsics_file) if intrinsics_file.is_file() else None,
                          "intrinsic/intrinsic_depth.txt", DEPTH_SCALE, resize_color=True)
