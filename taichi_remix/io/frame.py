"""The one frame type every reader yields, and the lazily loaded sequence behind it."""

from __future__ import annotations

from collections.abc import Iterator
from collections.abc import Sequence as _SequenceABC
import dataclasses
import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import UnreadableFrame, UserError, warn
from ..geometry import Intrinsics
from .images import read_color, read_depth


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame, whatever the dataset layout.

    Attributes:
        index: position in the (selected) sequence, 0-based.
        timestamp: seconds (TUM) or the frame number where a layout has no clock.
        rgb: [H, W, 3] uint8 colour, registered to the depth image.
        depth: [H, W] float32 z-depth in metres, 0 = missing.
        intrinsics: pinhole intrinsics of ``depth`` (and ``rgb``).
        gt_pose: 4x4 float64 camera-to-world ground-truth pose, or None.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    gt_pose: np.ndarray | None = None

    def within_range(self, min_depth: float, max_depth: float) -> tuple[Frame, int]:
        """This frame with depth outside [``min_depth``, ``max_depth``] metres set to missing (0 = no bound),
        and how many readings that dropped (itself and 0 when none)."""
        out = (self.depth > 0) & (self.depth < min_depth)
        if max_depth > 0:
            out |= self.depth > max_depth
        dropped = int(out.sum())
        if not dropped:
            return self, 0
        return dataclasses.replace(self, depth=np.where(out, 0.0, self.depth).astype(np.float32)), dropped


@dataclass(frozen=True)
class FrameRecord:
    """Where one frame's pixels live on disk, plus what is known without loading them."""

    timestamp: float
    rgb_path: Path
    depth_path: Path
    gt_pose: np.ndarray | None = None


class Sequence(_SequenceABC):
    """An RGB-D sequence whose pixels are loaded only when a frame is accessed.

    Readers build one from a list of :class:`FrameRecord` (cheap: paths and poses only), so a
    10 000-frame sequence costs a few megabytes until frames are read.

    Args:
        path: the sequence folder.
        layout: the layout name ("tum", "3dmatch", "replica", "scannet", "generic", ...).
        records: frames in playback order.
        intrinsics: intrinsics of the depth images.
        depth_scale: depth units per metre in 16-bit images (5000 TUM, 1000 mm, 6553.5 Replica).
        invalid_depth: an integer depth value meaning "missing" (65535 in 7-Scenes), or None.
        resize_color: resize colour images to the depth size (ScanNet exports them larger); a notice
            is printed once. Everywhere else a size mismatch is an error.

    A frame without any valid depth pixel loads like any other; the first one gets a one-line warning
    naming its file. Once every frame has been loaded and found so, loading the last of them raises
    :class:`UserError` instead: nothing in the sequence can be reconstructed.
    """

    def __init__(self, path: Path, layout: str, records: list[FrameRecord], intrinsics: Intrinsics,
                 depth_scale: float, invalid_depth: int | None = None, resize_color: bool = False):
        self.path = Path(path)
        self.layout = layout
        self.records = records
        self.intrinsics = intrinsics
        self.depth_scale = depth_scale
        self.invalid_depth = invalid_depth
        self.resize_color = resize_color
        self._warned: set[str] = set()
        self._empty: set[int] = set()  # indices of the loaded frames without valid depth

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> Frame:  # type: ignore[override]
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i %= len(self)
        return self._load(i, self.records[i])

    def __iter__(self) -> Iterator[Frame]:
        for i, record in enumerate(self.records):
            yield self._load(i, record)

    @property
    def has_ground_truth(self) -> bool:
        """Whether any frame has a ground-truth pose."""
        return any(r.gt_pose is not None for r in self.records)

    @property
    def timestamps(self) -> np.ndarray:
        """[N] float64 timestamps of the frames."""
        return np.array([r.timestamp for r in self.records], dtype=np.float64)

    def fingerprint(self) -> str:
        """A short SHA-256 of what identifies the frames: the layout, the image size, and each frame's
        timestamp and file names relative to the sequence folder (a moved sequence keeps it)."""
        intr = self.intrinsics
        h = hashlib.sha256(f"{self.layout} {intr.width}x{intr.height} {len(self.records)}".encode())
        for r in self.records:
            h.update(f"\n{r.timestamp:.6f} {_relative(r.rgb_path, self.path)} {_relative(r.depth_path, self.path)}"
                     .encode())
        return h.hexdigest()[:16]

    def select(self, start: int = 0, stride: int = 1, max_frames: int | None = None) -> Sequence:
        """The sub-sequence ``records[start::stride][:max_frames]`` (no pixels are loaded)."""
        if start < 0 or stride < 1 or (max_frames is not None and max_frames < 1):
            raise UserError(f"bad frame selection start={start} stride={stride} max_frames={max_frames}")
        records = self.records[start::stride][:max_frames]
        out = Sequence(self.path, self.layout, records, self.intrinsics, self.depth_scale,
                       self.invalid_depth, self.resize_color)
        out._warned = self._warned
        return out

    def blank(self, i: int) -> Frame:
        """Frame ``i`` without depth or colour: what stands in for a frame whose images cannot be read
        (it is tracked and fused as a frame without depth, and keeps its place in the trajectory)."""
        record, intr = self.records[i], self.intrinsics
        self._empty.add(i)
        return Frame(i, record.timestamp, np.zeros((intr.height, intr.width, 3), np.uint8),
                     np.zeros((intr.height, intr.width), np.float32), intr, record.gt_pose)

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            warn(message)

    def _load(self, index: int, record: FrameRecord) -> Frame:
        try:
            rgb, depth = self._pixels(record)
        except UserError as e:
            raise UnreadableFrame(str(e)) from None
        if not depth.any():
            self._empty.add(index)
            if len(self._empty) == len(self):
                raise UserError(f"none of the {len(self)} depth images has a valid pixel (all 0 or invalid): "
                                "nothing to reconstruct", path=self.path)
            self._warn_once("empty", f"{record.depth_path}: no valid depth (every pixel 0 or invalid), the "
                            "frame cannot be tracked or fused (further such frames not reported)")
        return Frame(index, record.timestamp, rgb, depth, self.intrinsics, record.gt_pose)

    def _pixels(self, record: FrameRecord) -> tuple[np.ndarray, np.ndarray]:
        """(rgb, depth) of a frame, checked against the sequence's image size."""
        depth, n_nonfinite = read_depth(record.depth_path, self.depth_scale, self.invalid_depth)
        if n_nonfinite:
            self._warn_once("nonfinite", f"{record.depth_path}: {n_nonfinite} NaN/inf depth values "
                            "treated as missing (further frames not reported)")
        rgb = read_color(record.rgb_path)
        intr = self.intrinsics
        if depth.shape != (intr.height, intr.width):
            raise UserError(f"depth image is {depth.shape[1]}x{depth.shape[0]} but the intrinsics "
                            f"are for {intr.width}x{intr.height}", path=record.depth_path)
        if rgb.shape[:2] != depth.shape:
            if not self.resize_color:
                raise UserError(f"colour image is {rgb.shape[1]}x{rgb.shape[0]} but its depth image "
                                f"{record.depth_path.name} is {depth.shape[1]}x{depth.shape[0]}",
                                path=record.rgb_path)
            self._warn_once("resize", f"colour {rgb.shape[1]}x{rgb.shape[0]} resized to the depth size "
                            f"{depth.shape[1]}x{depth.shape[0]} ({self.layout} exports them apart)")
            rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        return rgb, depth


def _relative(path: Path, root: Path) -> str:
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return Path(path).as_posix()
