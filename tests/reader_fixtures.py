"""Tiny dataset folders written with OpenCV for the reader tests."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from taichi_remix.errors import UserError
from taichi_remix.io.sequence import open_sequence

W, H = 32, 24


def write_rgb(path: Path, w: int = W, h: int = H, value: int = 100) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.zeros((h, w, 3), np.uint8)
    image[..., 2] = value  # red in OpenCV's BGR order
    assert cv2.imwrite(str(path), image)
    return path


def write_depth(path: Path, value: int, w: int = W, h: int = H, invalid: int = 0) -> Path:
    """A uint16 depth image of ``value`` with pixel (0, 0) set to ``invalid``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = np.full((h, w), value, np.uint16)
    raw[0, 0] = invalid
    assert cv2.imwrite(str(path), raw)
    return path


def pose_rows(tx: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = tx
    return pose


def write_matrix(path: Path, matrix: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:.6f}" for v in row) for row in matrix) + "\n")


def error_of(**kwargs) -> str:
    """The message of the UserError that open_sequence raises (asserting that it is one line)."""
    with pytest.raises(UserError) as info:
        open_sequence(**kwargs)
    message = str(info.value)
    assert "\n" not in message
    return message


def make_tum(root: Path, n: int = 4, calibration: str | None = "30 31 15.5 11.5 0.1 -0.2 0 0 0") -> Path:
    """rgb at 1.0 + 0.1 k, depth 4 ms later, ground truth 1 ms after rgb for all frames but the last."""
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(n):
        t = 1.0 + 0.1 * k
        write_rgb(root / "rgb" / f"{t:.6f}.png")
        write_depth(root / "depth" / f"{t + 0.004:.6f}.png", 5000 * (k + 1))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        if k < n - 1:
            gt_lines.append(f"{t + 0.001:.6f} {k} 0 0 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    if calibration is not None:
        (root / "calibration.txt").write_text(calibration + "\n")
    return root


def make_generic(root: Path, stems: tuple[str, ...] = ("2", "10", "1")) -> Path:
    for s in stems:
        write_rgb(root / "color" / f"{s}.png")
        write_depth(root / "depth" / f"{s}.png", 1500)
    K = [30.0, 0, 0, 0, 31.0, 0, 15.5, 11.5, 1]  # column-major
    (root / "intrinsic.json").write_text(f'{{"width": {W}, "height": {H}, "intrinsic_matrix": {K}}}')
    return root
