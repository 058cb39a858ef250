"""What a run produced (:meth:`~taichi_remix.slam.Reconstruction.run`): poses, tracking health, timings and
the meshes."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .pipeline import TrackedFrame
    from .slam import Reconstruction
    from .volume.mesh import Mesh


@dataclass
class RunResult:
    """The outcome of a run, read from its :class:`~taichi_remix.slam.Reconstruction` when it returned.

    The meshes are extracted on first access (seconds for a room).
    """

    finished: bool
    """False when ``should_stop`` ended the run before its last frame (then without the final pass)."""
    timestamps: np.ndarray
    """[N] the input timestamps of the processed frames."""
    poses: np.ndarray
    """[N, 4, 4] camera-to-world poses after bundle adjustment (``traj.txt``)."""
    frontend_poses: np.ndarray
    """[N, 4, 4] the poses as tracked, or as given (``traj_frontend.txt``)."""
    tracking: list[TrackedFrame]
    """Per frame: fitness, valid points, whether it was tracked (``ok``), time and search effort."""
    wall_s: float
    """Seconds from the first frame to the end of the final mapping pass."""
    tracking_s: float
    """Seconds the frontend spent (tracking and fusion)."""
    mapping_s: float
    """Seconds mapping spent (mapping, BA, re-integration; overlapping the frontend when threaded)."""
    reconstruction: Reconstruction = field(repr=False)

    @property
    def flagged(self) -> list[int]:
        """Indices of the frames that could not be tracked (or had no known pose) and were not fused."""
        return [f.index for f in self.tracking if not f.ok]

    @property
    def frames_per_s(self) -> float:
        """Frames per second of wall time, everything included."""
        return len(self.timestamps) / self.wall_s if self.wall_s > 0 else float("nan")

    @cached_property
    def mesh(self) -> Mesh:
        """The run's mesh (``mesh.ply``; :meth:`~taichi_remix.slam.Reconstruction.mesh`)."""
        return self.reconstruction.mesh()

    @cached_property
    def coarse_mesh(self) -> Mesh:
        """The coarse grid's mesh (``mesh_coarse.ply``)."""
        return self.reconstruction.coarse_mesh()
