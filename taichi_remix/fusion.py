"""Fusing frames at known poses into a fine TSDF volume and the coarse grid.

The fine mesh comes from a static :class:`~taichi_remix.volume.sparse.SparseVolume` at the moving
volume's resolution covering the whole sequence (the explicit result a TSDF-fusion user expects; runs
with the residual mesh the mixed field instead and leave it out: its memory grows with the scene at
1 cm); the coarse mesh from the global coarse grid, which fuses every keyframe at reduced resolution so that
bundle adjustment can later re-integrate them.
"""

import time
from dataclasses import dataclass, field

import numpy as np

from .config import Config
from .io.frame import Frame
from .profiling import section
from .volume.coarse import CoarseGrid
from .volume.sparse import SparseVolume

# Metres per axis the fine fusion volume addresses (centred on the origin).
FINE_EXTENT = 160.0


@dataclass
class FrameTiming:
    """Milliseconds spent on one frame."""

    index: int
    timestamp: float
    fine_ms: float
    coarse_ms: float


@dataclass
class KnownPoseFusion:
    """The volumes of a run fused at given poses, and what it cost."""

    fine: SparseVolume | None
    """The fine fusion volume, or None when the run does not keep one."""
    coarse: CoarseGrid
    timings: list[FrameTiming] = field(default_factory=list)

    @classmethod
    def from_config(cls, cfg: Config, fine: bool = True) -> "KnownPoseFusion":
        mv = cfg.moving_volume
        volume = SparseVolume(mv.voxel_size, mv.trunc_voxels * mv.voxel_size, mv.max_weight,
                              extent=(FINE_EXTENT,) * 3, with_color=True) if fine else None
        return cls(volume, CoarseGrid(cfg.coarse))

    def add(self, frame: Frame, pose: np.ndarray, keyframe_pose: np.ndarray | None = None) -> None:
        """Fuse ``frame`` at camera-to-world ``pose``; a keyframe also into the coarse grid, at its
        ``keyframe_pose`` (the pose store's corrected pose)."""
        t0 = time.perf_counter()
        if self.fine is not None:
            with section("fine volume"):
                self.fine.integrate(frame.depth, frame.rgb, frame.intrinsics, pose)
        t1 = time.perf_counter()
        if keyframe_pose is not None:
            with section("coarse grid"):
                self.coarse.integrate(frame.index, frame.depth, frame.rgb, frame.intrinsics, keyframe_pose)
        t2 = time.perf_counter()
        self.timings.append(FrameTiming(frame.index, frame.timestamp, 1e3 * (t1 - t0), 1e3 * (t2 - t1)))

    def timings_csv(self) -> str:
        """Per-frame timings as CSV text."""
        rows = ["frame,timestamp,fine_ms,coarse_ms"]
        rows += [f"{t.index},{t.timestamp:.6f},{t.fine_ms:.3f},{t.coarse_ms:.3f}" for t in self.timings]
        return "\n".join(rows) + "\n"
