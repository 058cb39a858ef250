"""The keyframes of a run and their poses, in one place.

The frontend tracks every frame; every ``keyframe_every``-th frame it fuses becomes a keyframe here
(:meth:`PoseStore.is_keyframe` is the one rule). A keyframe keeps its tracked (frontend) pose and its
corrected pose, the one the map uses: at first the tracked pose carried by the latest correction, so
that it joins the corrected map rather than the drifted one, then whatever bundle adjustment makes of it
(:meth:`PoseStore.correct`). The correction (corrected @ inverse(tracked) of the latest keyframe bundle
adjustment has seen) is what carries newly tracked frames into the corrected map, and a frame's final
pose keeps it relative to the latest keyframe at or before it (:meth:`PoseStore.refined`).

The tracking thread adds keyframes and reads the correction; the mapping thread corrects the keyframes
it holds. Each write replaces a whole array, so a reader sees the old pose or the new one. A mapping
process corrects its own copy, and the frontend's store takes its poses (:meth:`PoseStore.mirror`).
"""

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .geometry import invert


@dataclass
class Keyframe:
    """One keyframe: the frame it is and its two poses (camera-to-world, float64)."""

    frame_index: int
    tracked: np.ndarray
    """As the frontend tracked it."""
    pose: np.ndarray
    """As the map uses it (bundle adjustment's latest correction)."""


class PoseStore:
    """Every keyframe of a run with its tracked and corrected poses, and the current correction.

    Args:
        keyframe_every: every this many frames (by index) a fused frame is a keyframe.
    """

    def __init__(self, keyframe_every: int):
        self.keyframe_every = int(keyframe_every)
        self.keyframes: list[Keyframe] = []
        self.correction = np.eye(4)
        """Corrected @ inverse(tracked) pose of the latest keyframe bundle adjustment has seen."""
        self.version = 0
        """Counts changes to the corrected poses (for caches of them)."""

    def __len__(self) -> int:
        return len(self.keyframes)

    def is_keyframe(self, index: int) -> bool:
        """Whether frame ``index`` (its place in the sequence as read) becomes a keyframe when it is fused."""
        return index % self.keyframe_every == 0

    def add(self, frame_index: int, tracked: np.ndarray, pose: np.ndarray | None = None) -> int:
        """A new keyframe at its tracked pose (its corrected pose: that pose carried by :attr:`correction`,
        unless ``pose`` gives it); returns its id."""
        tracked = np.array(tracked, dtype=np.float64)
        pose = self.correction @ tracked if pose is None else np.array(pose, dtype=np.float64)
        self.keyframes.append(Keyframe(int(frame_index), tracked, pose))
        self.version += 1
        return len(self.keyframes) - 1

    def pose(self, k: int) -> np.ndarray:
        """The corrected pose of keyframe ``k`` (a copy)."""
        return self.keyframes[k].pose.copy()

    def frame_indices(self) -> list[int]:
        """The frame index of every keyframe, in order."""
        return [kf.frame_index for kf in self.keyframes]

    def correct(self, poses: Mapping[int, np.ndarray], seen: int) -> None:
        """Set the corrected poses of keyframes ``poses`` (keyframe id to pose); the correction becomes that
        of keyframe ``seen - 1``, the latest of the ``seen`` keyframes bundle adjustment worked on."""
        for k, pose in poses.items():
            self.keyframes[k].pose = np.array(pose, dtype=np.float64)
        if poses:
            self.version += 1
        if seen:
            last = self.keyframes[seen - 1]
            self.correction = last.pose @ invert(last.tracked)

    def mirror(self, poses: list[np.ndarray], correction: np.ndarray) -> None:
        """Take another store's corrected poses of the first ``len(poses)`` keyframes and its correction
        (the parent's copy of a mapping process's store, :mod:`~taichi_remix.mapping_process`)."""
        for kf, pose in zip(self.keyframes, poses):
            kf.pose = np.array(pose, dtype=np.float64)
        self.correction = np.array(correction, dtype=np.float64)
        self.version += 1

    def refined(self, frame_indices: np.ndarray, tracked: np.ndarray) -> np.ndarray:
        """Final poses [N, 4, 4] of frames with tracked poses [N, 4, 4]: each is kept relative to the latest
        keyframe at or before it, at that keyframe's corrected pose (frames before the first keyframe keep
        their tracked pose)."""
        out = np.array(tracked, dtype=np.float64, copy=True)
        if not self.keyframes:
            return out
        starts = np.array(self.frame_indices(), np.int64)
        slot = np.searchsorted(starts, np.asarray(frame_indices), side="right") - 1
        for i, k in enumerate(slot):
            if k >= 0:
                kf = self.keyframes[k]
                out[i] = kf.pose @ invert(kf.tracked) @ tracked[i]
        return out
