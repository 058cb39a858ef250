"""The explicit pipeline (the frontend of a run): track each frame against the moving volume, then fuse it.

The first frame with depth starts the map at its ground-truth pose when there is one (so trajectories
share a frame), else at the identity. A frame the tracker flags (too few valid points, e.g. depth missing, or fitness above the
threshold) is reported and not fused, and tracking is lost until a frame tracks again. Each search starts
from the last good pose; when that start fits badly (the camera moved on while lost) the tracker first
searches wide against the coarse grid. Once a frame is tracked, the lost frames' poses are interpolated
(by timestamp) between the poses on either side of the gap; until then they hold the last good pose.

With known poses (a :class:`~taichi_remix.pose_source.PoseSource` of ground truth, ``fuse --poses gt``, or
of given poses) nothing is tracked: every frame is fused at its pose, and a frame without one is
reported (``ok`` false) and not fused.
"""

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from .backend import TAICHI_LOCK
from .config import Config
from .fusion import KnownPoseFusion
from .geometry import interpolate_pose, invert
from .io.frame import Frame
from .pose_source import PoseSource
from .pose_store import PoseStore
from .profiling import section
from .tracking.tracker import Tracker
from .volume.moving import MovingVolume


@dataclass
class TrackedFrame:
    """What tracking made of one frame."""

    index: int
    timestamp: float
    pose: np.ndarray
    fitness: float
    valid_points: int
    ok: bool
    track_ms: float
    search_size: float = 0.0
    """Largest final search size over the six dimensions (how far the search still looked)."""
    iterations: int = 0
    """Iterations of the randomized search (how hard the frame was)."""
    keyframe: int | None = None
    """Its id in the pose store when the frame became a keyframe."""


@dataclass
class ExplicitPipeline:
    """Moving volume + tracker + the fine and coarse fusion of :class:`~taichi_remix.fusion.KnownPoseFusion`."""

    cfg: Config
    fusion: KnownPoseFusion
    tracker: Tracker
    pose_store: PoseStore
    """The run's keyframes: a fused frame the store makes one is fused into the coarse grid at its
    corrected pose (the fine and moving volumes keep the tracked pose)."""
    moving: MovingVolume | None = None
    frames: list[TrackedFrame] = field(default_factory=list)
    pose_source: PoseSource = field(default_factory=PoseSource)
    """Where the poses come from: tracked (the default), or known (ground truth or given) and fused at."""
    out_of_range: dict[int, int] = field(default_factory=dict)
    """Depth readings outside the sensor's range (``sensor.min_depth``/``max_depth``) dropped, by frame
    index (frames that had any)."""

    @classmethod
    def from_config(cls, cfg: Config, pose_source: PoseSource | None = None, fine: bool = True,
                    pose_store: PoseStore | None = None) -> "ExplicitPipeline":
        """The pipeline of ``cfg`` (tracking unless ``pose_source`` knows the poses); ``fine``: keep the
        fine fusion volume (the explicit mesh); ``pose_store``: the run's (a new one by default)."""
        sigma = cfg.sensor.depth_sigma if cfg.tracking.noise_weights else (0.0, 0.0, 0.0)
        # a nearest-voxel lookup is off by up to half a voxel: a uniform error of sd voxel / sqrt(12)
        tracker = Tracker(cfg.tracking, depth_sigma=sigma, map_sigma=cfg.moving_volume.voxel_size / math.sqrt(12))
        return cls(cfg, KnownPoseFusion.from_config(cfg, fine), tracker,
                   pose_store if pose_store is not None else PoseStore(cfg.mapping.keyframe_every),
                   pose_source=pose_source or PoseSource())

    def _good_poses(self, n: int) -> list[np.ndarray]:
        """The poses of the last ``n`` well-tracked frames, latest first."""
        good = []
        for f in reversed(self.frames):
            if f.ok:
                good.append(f.pose)
                if len(good) == n:
                    break
        return good

    def _initial_pose(self) -> np.ndarray:
        """Where the search starts: the last well-tracked pose (or its constant-velocity prediction)."""
        good = self._good_poses(2)
        if self.cfg.tracking.constant_velocity and len(good) == 2:
            return good[0] @ invert(good[1]) @ good[0]
        return good[0]

    def _fuse(self, frame: Frame, tracked: TrackedFrame) -> None:
        """Fuse a placed or well-tracked frame (a keyframe, which joins the pose store, also into the coarse
        grid at its corrected pose)."""
        keyframe_pose = None
        if self.pose_store.is_keyframe(frame.index):
            tracked.keyframe = self.pose_store.add(frame.index, tracked.pose)
            keyframe_pose = self.pose_store.pose(tracked.keyframe)
        self.fusion.add(frame, tracked.pose, keyframe_pose)

    def in_range(self, frame: Frame) -> Frame:
        """``frame`` without the depth readings outside the sensor's range, counted in :attr:`out_of_range`
        (a frame already cut passes unchanged)."""
        frame, dropped = frame.within_range(self.cfg.sensor.min_depth, self.cfg.sensor.max_depth)
        if dropped:
            self.out_of_range[frame.index] = dropped
        return frame

    def process(self, frame: Frame) -> TrackedFrame:
        """Track ``frame`` (the first one is placed at its ground truth or the identity) and fuse it, once its
        depth is cut to the sensor's range (:meth:`in_range`)."""
        return self.track_and_fuse(self.in_range(frame))

    def track_and_fuse(self, frame: Frame) -> TrackedFrame:
        """:meth:`process` of a frame already cut to the sensor's range."""
        t0 = time.perf_counter()
        if not self.pose_source.tracks:
            return self._fuse_at_known_pose(frame)
        if self.moving is None:  # no map yet: the first frame with depth starts it
            pose = frame.gt_pose if frame.gt_pose is not None else np.eye(4)
            valid = int((frame.depth > 0).sum())
            if valid:
                self.moving = MovingVolume(self.cfg.moving_volume, pose[:3, 3])
            tracked = TrackedFrame(frame.index, frame.timestamp, pose, 0.0 if valid else np.inf, valid, valid > 0,
                                   0.0)
        else:
            init = self._initial_pose()
            with section("tracking"):
                result = self.tracker.track(frame, self.moving, init, coarse=self.fusion.coarse.volume)
            pose = result.pose if result.ok else self._good_poses(1)[0]
            tracked = TrackedFrame(frame.index, frame.timestamp, pose, result.fitness, result.valid_points,
                                   result.ok, 1e3 * (time.perf_counter() - t0), float(result.search_size.max()),
                                   result.iterations)
        if tracked.ok:
            if self.lost_since is not None:
                self._fill_gap(tracked)
            self.tracker.remember(frame, pose)
            TAICHI_LOCK.handover()  # the mapping worker's next Taichi call may run here
            with section("fusion"):
                with section("moving volume"):
                    self.moving.follow(pose[:3, 3])
                    self.moving.integrate(frame.depth, frame.rgb, frame.intrinsics, pose)
                self._fuse(frame, tracked)
        self.frames.append(tracked)
        return tracked

    @property
    def lost_since(self) -> int | None:
        """Index of the first frame of the current tracking loss (the last frames all flagged), else None."""
        if not self.pose_source.tracks or not self.frames or self.frames[-1].ok:
            return None
        k = len(self.frames) - 1
        while k > 0 and not self.frames[k - 1].ok:
            k -= 1
        return self.frames[k].index

    def _fill_gap(self, recovered: TrackedFrame) -> None:
        """Interpolate the poses of the lost frames before ``recovered`` between their good neighbours."""
        k = len(self.frames)
        while k > 0 and not self.frames[k - 1].ok:
            k -= 1
        if k == 0:
            return
        before = self.frames[k - 1]
        span = recovered.timestamp - before.timestamp
        for lost in self.frames[k:]:
            s = (lost.timestamp - before.timestamp) / span if span > 0 else 0.0
            lost.pose = interpolate_pose(before.pose, recovered.pose, float(np.clip(s, 0.0, 1.0)))

    def _fuse_at_known_pose(self, frame: Frame) -> TrackedFrame:
        pose = self.pose_source.pose_of(frame)
        ok = pose is not None
        if not ok:
            pose = self.frames[-1].pose if self.frames else np.eye(4)
        tracked = TrackedFrame(frame.index, frame.timestamp, pose, float("nan"), int((frame.depth > 0).sum()),
                               ok, 0.0)
        if ok:
            self._fuse(frame, tracked)
        self.frames.append(tracked)
        return tracked

    def run(self, frames: Iterable[Frame], progress: Callable[[TrackedFrame, Frame], None] | None = None) -> None:
        """Process every frame, calling ``progress`` after each."""
        for frame in frames:
            tracked = self.process(frame)
            if progress is not None:
                progress(tracked, frame)

    @property
    def poses(self) -> np.ndarray:
        """[N, 4, 4] camera-to-world poses of every processed frame."""
        return np.array([f.pose for f in self.frames])

    @property
    def timestamps(self) -> np.ndarray:
        """[N] input timestamps of every processed frame."""
        return np.array([f.timestamp for f in self.frames])

    def flagged(self) -> list[int]:
        """Indices of the frames the tracker flagged."""
        return [f.index for f in self.frames if not f.ok]

    def tracking_csv(self) -> str:
        """Per-frame tracking health as CSV text."""
        rows = ["frame,timestamp,fitness,valid_points,ok,track_ms,search_size,iterations,out_of_range"]
        rows += [f"{f.index},{f.timestamp:.6f},{f.fitness:.5f},{f.valid_points},{int(f.ok)},{f.track_ms:.2f},"
                 f"{f.search_size:.5f},{f.iterations},{self.out_of_range.get(f.index, 0)}" for f in self.frames]
        return "\n".join(rows) + "\n"
