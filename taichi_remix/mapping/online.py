"""The mapping schedule of a run: keyframes in, mapping then bundle adjustment, corrections out.

Every keyframe (a frame the frontend fused and the pose store made one) enters the keyframe database,
and each other fused frame is attached to the latest keyframe there (``mapping.attach_frames``: the
pixels it adds to that keyframe's view, :meth:`~.keyframes.KeyframeDatabase.attach`).
The first keyframe creates the mixed field and gets ``mapping.warmup_iterations`` mapping steps;
afterwards every frame whose index is a multiple of ``mapping.map_every`` gets ``mapping.iterations``
mapping steps, then ``ba.iterations`` BA steps. Between frames the mapping process may run background
steps over the keyframes (:meth:`OnlineMap.background_step`), and after the last frame the final pass runs
(:meth:`OnlineMap.finish`). After BA the corrected keyframe poses go back into the
pose store (the mapper's next rays use them) and, with ``ba.reintegrate``, the coarse grid
re-integrates every keyframe BA moved by more than :data:`REINTEGRATE_MOTION`.

Poses are the run's :class:`~taichi_remix.pose_store.PoseStore`'s: the frontend adds each keyframe there
(at its tracked pose carried by the latest correction) before handing it over; BA writes its corrected
poses back there, and the correction of the latest keyframe it adjusted carries the frames tracked next.
"""

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..backend import gpu_memory_used
from ..config import Config
from ..geometry import invert, so3_log
from ..pose_store import PoseStore
from ..profiling import section
from ..volume.coarse import CoarseGrid
from .ba import BundleAdjuster
from .field import MixedField
from .keyframes import KeyframeDatabase
from .mapper import Mapper

REINTEGRATE_MOTION = 1e-3
"""Metres (of translation, or of rotation at 1 m) a keyframe must move to be re-integrated."""

CSV_TERMS = ("total", "rgb", "depth", "sdf", "fs", "smooth")


@dataclass(frozen=True)
class Activity:
    """What the backend is doing: step ``done`` of ``total`` of a ``label`` (warm-up, mapping, BA, final pass)."""

    label: str
    done: int
    total: int

    def __str__(self) -> str:
        return f"{self.label} {self.done}/{self.total}"


def motion(a: np.ndarray, b: np.ndarray) -> float:
    """Translation plus rotation angle (radians, i.e. metres at 1 m) between two poses."""
    d = invert(a) @ b
    return float(np.linalg.norm(d[:3, 3]) + np.linalg.norm(so3_log(d[:3, :3])))


class OnlineMap:
    """Keyframe database, mixed field, mapper and bundle adjuster of a run, fed frame by frame.

    Args:
        cfg: the run's config.
        coarse: the run's coarse grid (it must hold a keyframe before that keyframe arrives here).
        poses: the run's keyframes and poses (a keyframe is added there before it arrives here).
        network_only: ablation: the network without the coarse base.
        threads: torch threads of mapping and BA steps (None: unchanged).
    """

    def __init__(self, cfg: Config, coarse: CoarseGrid, poses: PoseStore, network_only: bool = False,
                 threads: int | None = None):
        self.cfg = cfg
        self.coarse = coarse
        self.poses = poses
        self.network_only = network_only
        self.threads = threads
        self.keyframes = KeyframeDatabase(poses, cfg.mapping.keyframe_pixel_fraction, cfg.system.seed)
        self.field: MixedField | None = None
        self.mapper: Mapper | None = None
        self.ba: BundleAdjuster | None = None
        self.history: list[tuple[str, float, dict[str, float]]] = []
        """(``map`` or ``ba``, milliseconds, loss terms) of every step."""
        self.reintegrated = 0
        self.final_steps_done = 0
        self.finishing = False
        """Set once the final pass starts: no background step runs after it."""
        """Steps of the final pass run (fewer than ``mapping.final_iterations`` when it was stopped)."""
        self.busy_s = 0.0
        """Seconds spent in :meth:`on_frame`."""
        self.gpu_peak_bytes: int | None = None
        """The most memory in use on the GPU (every process on it: the frontend's Taichi pool, this map's
        tensors) seen after a step; None on the CPU."""
        self.activity: Activity | None = None
        """The step running now (None between frames), for progress lines."""
        self.frontend_idle = False
        """Set while the frontend waits for this backend: the next steps use every torch thread instead of
        ``threads`` (on 2 cores a warm-up at 1 thread left the other core idle for minutes)."""

    def on_frame(self, frame, map_pose: np.ndarray, keyframe: int | None = None,
                 tracked: np.ndarray | None = None) -> dict[str, float] | None:
        """Take in a fused frame at ``map_pose`` (its tracked pose carried by the correction it was fused
        with; a keyframe's corrected pose), and, when it is one, the id of its keyframe in the pose store;
        ``tracked``: its tracked pose (None: ``map_pose``, as with known poses), which places a frame
        attached to its keyframe as the final trajectory does (:meth:`PoseStore.refined`).
        Returns the last step's losses when steps ran."""
        t0 = time.perf_counter()
        try:
            return self._on_frame(frame, map_pose, keyframe, map_pose if tracked is None else tracked)
        finally:
            self.busy_s += time.perf_counter() - t0

    def _on_frame(self, frame, map_pose, keyframe, tracked):
        m = self.cfg.mapping
        if keyframe is not None:
            self.keyframes.add(frame.depth, frame.rgb, frame.intrinsics, keyframe)
        elif m.attach_frames and len(self.keyframes):
            latest = self.poses.keyframes[len(self.keyframes) - 1]
            with section("attach"):
                self.keyframes.attach(frame.depth, frame.rgb, frame.intrinsics,
                                      invert(latest.tracked) @ tracked, self.cfg.residual.trunc)
        if self.mapper is None:
            if not len(self.keyframes):
                return None
            with torch.random.fork_rng(devices=[]):  # seeded initial weights, the global generator untouched
                torch.manual_seed(self.cfg.system.seed)
                self.field = MixedField.from_config(self.cfg, self.coarse, map_pose[:3, 3],
                                                    network_only=self.network_only,
                                                    device=self.keyframes.device)
                self.mapper = Mapper(self.field, self.keyframes, m, self.cfg.system.seed, threads=self.threads)
                if self.cfg.ba.mode != "none" and self.field.network is not None:
                    self.ba = BundleAdjuster(self.field, self.keyframes, self.cfg, self.cfg.system.seed,
                                             self.threads)
            return self._map((frame, map_pose), m.warmup_iterations, 0, "warm-up")
        if m.map_every > 0 and frame.index % m.map_every == 0:
            return self._map((frame, map_pose), m.iterations, self.cfg.ba.iterations)
        return None

    def _threads(self) -> int | None:
        return None if self.frontend_idle else self.threads

    def _map(self, current, map_steps: int, ba_steps: int, label: str = "mapping") -> dict[str, float] | None:
        last = None
        try:
            for i in range(map_steps):
                self.activity = Activity(label, i, map_steps)
                self.mapper.threads = self._threads()
                with section(label):
                    last = self.mapper.step(current)
                self._record("map", self.mapper.step_ms[-1], last)
            if self.ba is not None and ba_steps and len(self.keyframes) >= 2:
                for i in range(ba_steps):
                    self.activity = Activity("BA", i, ba_steps)
                    self.ba.threads = self._threads()
                    terms = self.ba.step()
                    if terms:
                        self._record("ba", self.ba.step_ms[-1], terms)
                self.apply_corrections()
        finally:
            self.activity = None
        return last

    def _record(self, kind: str, ms: float, terms: dict[str, float]) -> None:
        """Add a step to :attr:`history` and sample the GPU's memory after it."""
        self.history.append((kind, ms, terms))
        used = gpu_memory_used()
        if used is not None:
            self.gpu_peak_bytes = max(used, self.gpu_peak_bytes or 0)

    def background_step(self) -> bool:
        """One mapping step on keyframe rays, on one torch thread, while nothing else is asked of mapping
        (``mapping.background_steps``: the mapping process runs them at idle CPU priority); each stands in
        for a step of the final pass (:attr:`final_steps`). False, with no step, before the warm-up made the
        mapper or once the final pass began."""
        if self.mapper is None or self.finishing:
            return False
        t0 = time.perf_counter()
        self.mapper.threads = 1
        try:
            with section("background"):
                last = self.mapper.step()
            self._record("background", self.mapper.step_ms[-1], last)
        finally:
            self.mapper.threads = self.threads
            self.busy_s += time.perf_counter() - t0
        return True

    @property
    def final_steps(self) -> int:
        """Steps of the final pass: ``mapping.final_iterations`` less the background steps run, at least
        ``mapping.final_min_iterations``."""
        m = self.cfg.mapping
        return max(min(m.final_min_iterations, m.final_iterations), m.final_iterations - self.steps("background"))

    def finish(self, on_step: Callable[[Activity], None] | None = None,
               should_stop: Callable[[], bool] | None = None) -> dict[str, float] | None:
        """After the last frame: :attr:`final_steps` steps on keyframe rays, with every torch thread (the
        frontend is done), calling ``on_step`` before each and ending early once ``should_stop`` says so.
        A schedule that maps rarely (lite) leaves most of the scene under-trained without them: on the
        300-frame 640x480 room the lite mesh was less accurate than the coarse grid's. Returns the last
        step's losses (None when none ran)."""
        self.finishing = True
        if self.mapper is None or self.final_steps <= 0:
            return None
        t0 = time.perf_counter()
        total = self.final_steps
        self.mapper.threads = None
        try:
            last = None
            for i in range(total):
                if should_stop is not None and should_stop():
                    break
                self.activity = Activity("final pass", i, total)
                if on_step is not None:
                    on_step(self.activity)
                with section("final pass"):
                    last = self.mapper.step()
                self._record("final", self.mapper.step_ms[-1], last)
                self.final_steps_done = i + 1
            if on_step is not None:
                on_step(Activity("final pass", total, total))
        finally:
            self.mapper.threads = self.threads
            self.activity = None
            self.busy_s += time.perf_counter() - t0
        return last

    def apply_corrections(self) -> None:
        """Write BA's poses into the pose store (and re-integrate the keyframes that moved in the coarse
        grid)."""
        moved = {kf: pose for kf, pose in enumerate(self.ba.corrected_poses())
                 if motion(self.poses.pose(kf), pose) > REINTEGRATE_MOTION}
        self.poses.correct(moved, len(self.keyframes))
        if self.cfg.ba.reintegrate and not self.network_only:
            for kf, pose in moved.items():
                with section("re-integration"):
                    self.coarse.reintegrate(self.poses.keyframes[kf].frame_index, pose)
                self.reintegrated += 1

    def csv(self) -> str:
        """Every mapping, BA, background and final step as CSV: step, kind (map, ba, background, final), ms,
        then the loss terms."""
        rows = ["step,kind,ms," + ",".join(CSV_TERMS)]
        for i, (kind, ms, terms) in enumerate(self.history):
            rows.append(f"{i},{kind},{ms:.2f}," + ",".join(f"{terms.get(n, float('nan')):.6g}" for n in CSV_TERMS))
        return "\n".join(rows) + "\n"

    def ms_per_step(self, kind: str = "map", last: int | None = None) -> float:
        """Median milliseconds of a ``map``, ``ba``, ``background`` or ``final`` step so far, or of the ``last`` few of them
        (nan before any)."""
        ms = [h[1] for h in self.history if h[0] == kind]
        if last:
            ms = ms[-last:]
        return float(np.median(ms)) if ms else float("nan")

    def steps(self, kind: str = "map") -> int:
        return sum(1 for h in self.history if h[0] == kind)
