"""Where a run's camera poses come from: tracked against the map, the sequence's ground truth, or given."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from .errors import UserError

if TYPE_CHECKING:
    from .io.frame import Frame, Sequence

PoseKind = Literal["tracked", "gt", "given"]


@dataclass(frozen=True, eq=False)
class PoseSource:
    """The poses a run fuses its frames at.

    ``tracked`` (the default) tracks every frame against the moving volume; ``gt`` fuses each frame at its
    ground-truth pose (``fuse --poses gt``); ``given`` at ``poses[frame.index]``, camera-to-world, metres
    (a frame whose row holds a NaN has no pose). A frame without a known pose is reported and not fused.
    """

    kind: PoseKind = "tracked"
    poses: np.ndarray | None = None
    """[N, 4, 4] the given poses, by frame index (``given`` only)."""

    def __post_init__(self) -> None:
        if self.kind not in ("tracked", "gt", "given"):
            raise UserError(f"unknown pose source '{self.kind}' (choose tracked, gt or given poses)")
        if (self.kind == "given") != (self.poses is not None):
            raise UserError("given poses need the poses, and only they do")
        if self.poses is not None:
            poses = np.asarray(self.poses, dtype=np.float64)
            if poses.ndim != 3 or poses.shape[1:] != (4, 4):
                raise UserError(f"given poses must be an [N, 4, 4] array, got shape {poses.shape}")
            object.__setattr__(self, "poses", poses)

    @classmethod
    def of(cls, value: PoseSource | str | np.ndarray) -> PoseSource:
        """``value`` as a pose source: one already, ``"tracked"``/``"gt"``, or an [N, 4, 4] array of poses."""
        if isinstance(value, PoseSource):
            return value
        if isinstance(value, str):
            return cls(value)  # type: ignore[arg-type]
        return cls("given", value)

    @property
    def tracks(self) -> bool:
        """Whether the run tracks its frames (else it fuses them at known poses)."""
        return self.kind == "tracked"

    def check(self, sequence: Sequence) -> None:
        """Refuse (one line) a sequence this source can give no pose for: ``gt`` on frames without ground
        truth, given poses that hold no finite pose for any of its frames."""
        if self.kind == "gt" and not sequence.has_ground_truth:
            raise UserError("--poses gt needs ground-truth poses, and this sequence has none", path=sequence.path)
        if self.kind == "given" and not np.isfinite(self.poses[:len(sequence)]).all(axis=(1, 2)).any():
            raise UserError(f"the given poses ({len(self.poses)}) hold no finite pose for any of the sequence's "
                            f"{len(sequence)} frames", path=sequence.path)

    def pose_of(self, frame: Frame) -> np.ndarray | None:
        """The known pose of ``frame`` (None: it has none; always None when tracking)."""
        if self.kind == "gt":
            return frame.gt_pose
        if self.kind == "given" and frame.index < len(self.poses):
            pose = self.poses[frame.index]
            return pose if np.isfinite(pose).all() else None
        return None
