"""Loading colour and depth images with the checks a user's files need (dtype, size, corruption)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..errors import UserError


def _imread(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise UserError("image file not found", path=path)
    if _truncated_jpeg(path):
        raise UserError("truncated JPEG (the file stops before its end-of-image marker)", path=path)
    image = cv2.imread(str(path), flags)
    if image is None:
        raise UserError("not a readable image (corrupt or unsupported format)", path=path)
    return image


def _truncated_jpeg(path: Path) -> bool:
    """Whether ``path`` is a JPEG that stops before its end-of-image marker (an interrupted copy).

    libjpeg decodes such a file with a grey lower part and only a message on stderr, so it is caught here;
    trailing zero padding after the marker is allowed.
    """
    with open(path, "rb") as f:
        if f.read(2) != b"\xff\xd8":
            return False
        f.seek(max(2, f.seek(0, os.SEEK_END) - 64))
        return not f.read().rstrip(b"\0").endswith(b"\xff\xd9")


def read_color(path: str | Path) -> np.ndarray:
    """Read a colour image as [H, W, 3] uint8 RGB (grey images are repeated, alpha is dropped).

    Raises:
        UserError: the file is missing, unreadable, or not 8-bit.
    """
    path = Path(path)
    image = _imread(path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint8:
        raise UserError(f"colour image must be 8-bit, got {image.dtype}", path=path)
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise UserError(f"colour image has an unsupported shape {image.shape}", path=path)
    return np.ascontiguousarray(cv2.cvtColor(image[:, :, :3], cv2.COLOR_BGR2RGB))


def read_depth(path: str | Path, scale: float, invalid: int | None = None) -> tuple[np.ndarray, int]:
    """Read a depth image as [H, W] float32 metres, 0 = missing.

    16-bit images are divided by ``scale`` (units per metre); float images (e.g. 32-bit TIFF) are taken
    as metres already. Non-finite and negative values become 0, as does the integer ``invalid`` marker.

    Returns:
        The depth in metres and the number of non-finite values that were replaced by 0.

    Raises:
        UserError: the file is missing, unreadable, multi-channel, or 8-bit.
    """
    path = Path(path)
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise UserError(f"depth image must have one channel, got shape {raw.shape}", path=path)
    if raw.dtype == np.uint16:
        depth = raw.astype(np.float32) / np.float32(scale)
        if invalid is not None:
            depth[raw == invalid] = 0.0
        return depth, 0
    if raw.dtype in (np.float32, np.float64):
        depth = raw.astype(np.float32)
        bad = ~np.isfinite(depth)
        n_bad = int(bad.sum())
        depth[bad | (depth < 0)] = 0.0
        return depth, n_bad
    bits = 8 * raw.dtype.itemsize
    raise UserError(f"depth image must be 16-bit (or float metres), got {bits}-bit {raw.dtype}; "
                    "an 8-bit depth image has lost its precision", path=path)


def write_depth_png(path: str | Path, depth: np.ndarray, scale: float) -> None:
    """Write [H, W] depth in metres as a 16-bit PNG with ``scale`` units per metre (0 = missing)."""
    raw = np.clip(np.round(np.nan_to_num(depth, nan=0.0) * scale), 0, 65535).astype(np.uint16)
    if not cv2.imwrite(str(path), raw):
        raise UserError("could not write depth image", path=path)


def write_color(path: str | Path, rgb: np.ndarray) -> None:
    """Write an [H, W, 3] uint8 RGB image (format from the suffix)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise UserError("could not write colour image", path=path)
