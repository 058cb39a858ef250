"""7-Scenes / 3DMatch frame folders: ``frame-XXXXXX.{color.png|color.jpg,depth.png,pose.txt}``.

Frames live in the folder itself or in ``seq-NN/`` subfolders (the folder's own frames first, then the
subfolders by NN, each by frame number). These datasets have no clock, so the timestamp is the frame
number plus an offset per subfolder: the offset of a subfolder is the previous one's offset plus its
largest frame number plus one, which keeps timestamps strictly increasing and, for a single folder,
equal to the frame numbers. Depth is uint16 millimetres with 0 and 65535 meaning "no depth".
"""

from __future__ import annotations

import re
from pathlib import Path

from ..frame import FrameRecord, Sequence
from ..trajectory import read_pose_file
from ._common import Options, build_sequence, pair_images, read_camera_matrix, scan

NAME = "3dmatch"
NEEDS = "frame-XXXXXX.depth.png files, in the folder or in seq-NN/ subfolders"
DEPTH_SCALE = 1000.0
INVALID_DEPTH = 65535

_COLOR = re.compile(r"frame-(\d+)\.color\.(?:png|jpg)")
_DEPTH = re.compile(r"frame-(\d+)\.depth\.png")
_SEQ = re.compile(r"seq-(\d+)")


def detect(root: Path) -> bool:
    """Whether ``root`` holds 7-Scenes / 3DMatch frames."""
    return any(next(folder.glob("frame-*.depth.png"), None) is not None for folder in _folders(root))


def read(root: Path, options: Options) -> Sequence:
    """Open a 7-Scenes / 3DMatch sequence (frame order and timestamps: see the module docstring)."""
    records = []
    offset = 0
    for folder in _folders(root):
        pairs = pair_images(scan(folder, _COLOR, int), scan(folder, _DEPTH, int))
        for number, rgb, depth in pairs:
            pose = depth.with_name(depth.name.replace(".depth.png", ".pose.txt"))
            gt = read_pose_file(pose) if pose.is_file() else None
            records.append(FrameRecord(float(offset + number), rgb, depth, gt))
        if pairs:
            offset += pairs[-1][0] + 1
    intrinsics_file = root / "camera-intrinsics.txt"
    return build_sequence(
        root, NAME, records, options,
        lambda: read_camera_matrix(intrinsics_file) if intrinsics_file.is_file() else None,
        "camera-intrinsics.txt (a 3x3 camera matrix; 7-Scenes: 585,585,320,240)",
        DEPTH_SCALE, invalid_depth=INVALID_DEPTH)


def _folders(root: Path) -> list[Path]:
    """The root, then its seq-NN subfolders in numeric order."""
    seqs = [(int(m.group(1)), p) for p in root.iterdir() if p.is_dir() and (m := _SEQ.fullmatch(p.name))]
    return [root] + [p for _, p in sorted(seqs)]
