"""The backend schedule of a run: keyframes in, mapping then bundle adjustment, corrections out.

Every ``mapping.keyframe_every``-th fused frame enters the keyframe database. The first keyframe
creates the mixed field and gets ``mapping.warmup_iterations`` mapping steps; afterwards every frame
whose index is a multiple of ``mapping.map_every`` gets ``mapping.iterations`` mapping steps, then
``ba.iterations`` BA steps. After BA the corrected keyframe poses go back into the database (the
mapper's next rays use them) and, with ``ba.refuse``, the coarse grid re-fuses every keyframe BA moved
by more than :data:`REFUSE_MOTION`.

Poses: the frontend (tracker) pose of a frame stays as tracked. A keyframe enters the database at its
frontend pose carried by the latest keyframe's correction (:attr:`OnlineMap.correction`), so that it
joins the corrected map, not the drifted one; a non-keyframe keeps its pose relative to its keyframe
(:meth:`OnlineMap.refined`).
"""

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..backend import TAICHI_LOCK
from ..config import Config
from ..geometry import invert, so3_log
from ..io.atomic import atomic_path
from ..profiling import section
from ..volume.coarse import CoarseGrid
from .ba import BundleAdjuster
from .field import MixedField
from .keyframes import KeyframeDatabase
from .mapper import Mapper

REFUSE_MOTION = 1e-3
"""Metres (of translation, or of rotation at 1 m) a keyframe must move to be re-fused."""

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
        network_only: ablation: the network without the coarse base.
        threads: torch threads of mapping and BA steps (None: unchanged).
    """

    def __init__(self, cfg: Config, coarse: CoarseGrid, network_only: bool = False, threads: int | None = None):
        self.cfg = cfg
        self.coarse = coarse
        self.network_only = network_only
        self.threads = threads
        self.keyframes = KeyframeDatabase(cfg.mapping.keyframe_pixel_fraction, cfg.system.seed)
        self.frontend: list[np.ndarray] = []
        """Frontend pose of each keyframe."""
        self.field: MixedField | None = None
        self.mapper: Mapper | None = None
        self.ba: BundleAdjuster | None = None
        self.correction = np.eye(4)
        """Corrected @ inverse(frontend) pose of the latest keyframe (carries new frames into the map)."""
        self.history: list[tuple[str, float, dict[str, float]]] = []
        """(``map`` or ``ba``, milliseconds, loss terms) of every step."""
        self.refused = 0
        self.final_steps_done = 0
        """Steps of the final pass run (fewer than ``mapping.final_iterations`` when it was stopped)."""
        self.busy_s = 0.0
        """Seconds spent in :meth:`on_frame`."""
        self.activity: Activity | None = None
        """The step running now (None between frames), for progress lines."""
        self.frontend_idle = False
        """Set while the frontend waits for this backend: the next steps use every torch thread instead of
        ``threads`` (on 2 cores a warm-up at 1 thread left the other core idle for minutes)."""

    def on_frame(self, frame, frontend_pose: np.ndarray, map_pose: np.ndarray) -> dict[str, float] | None:
        """Take in a fused frame: its frontend pose, and ``map_pose`` (the pose it was fused into the
        coarse grid at: ``correction @ frontend_pose``). Returns the last step's losses when steps ran."""
        t0 = time.perf_counter()
        try:
            return self._on_frame(frame, frontend_pose, map_pose)
        finally:
            self.busy_s += time.perf_counter() - t0

    def _on_frame(self, frame, frontend_pose, map_pose):
        m = self.cfg.mapping
        if self.cfg.mapping.is_keyframe(frame.index):
            self.keyframes.add(frame.depth, frame.rgb, frame.intrinsics, map_pose, frame.index)
            self.frontend.append(np.array(frontend_pose, dtype=np.float64))
        if self.mapper is None:
            if not len(self.keyframes):
                return None
            with torch.random.fork_rng(devices=[]):  # seeded initial weights, the global generator untouched
                torch.manual_seed(self.cfg.system.seed)
                self.field = MixedField.from_config(self.cfg, self.coarse, map_pose[:3, 3],
                                                    network_only=self.network_only)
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
                self.history.append(("map", self.mapper.step_ms[-1], last))
            if self.ba is not None and ba_steps and len(self.keyframes) >= 2:
                for i in range(ba_steps):
                    self.activity = Activity("BA", i, ba_steps)
                    self.ba.threads = self._threads()
                    terms = self.ba.step()
                    if terms:
                        self.history.append(("ba", self.ba.step_ms[-1], terms))
                self.apply_corrections()
        finally:
            self.activity = None
        return last

    def finish(self, on_step: Callable[[Activity], None] | None = None,
               should_stop: Callable[[], bool] | None = None) -> dict[str, float] | None:
        """After the last frame: ``mapping.final_iterations`` steps on keyframe rays, with every torch
        thread (the frontend is done), calling ``on_step`` before each and ending early once
        ``should_stop`` says so. A schedule that maps rarely (lite) leaves most of the scene under-trained
        without them: on the 300-frame 640x480 room the lite mesh was less accurate than the coarse
        grid's. Returns the last step's losses (None when none ran)."""
        if self.mapper is None or self.cfg.mapping.final_iterations <= 0:
            return None
        t0 = time.perf_counter()
        total = self.cfg.mapping.final_iterations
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
                self.history.append(("final", self.mapper.step_ms[-1], last))
                self.final_steps_done = i + 1
            if on_step is not None:
                on_step(Activity("final pass", total, total))
        finally:
            self.mapper.threads = self.threads
            self.activity = None
            self.busy_s += time.perf_counter() - t0
        return last

    def apply_corrections(self) -> None:
        """Write BA's poses into the database (and re-fuse the keyframes that moved into the coarse grid)."""
        poses = self.ba.corrected_poses()
        for kf, pose in enumerate(poses):
            if motion(self.keyframes.pose(kf), pose) <= REFUSE_MOTION:
                continue
            self.keyframes.set_pose(kf, pose)
            if self.cfg.ba.refuse and not self.network_only:
                with section("re-fusion"), TAICHI_LOCK:
                    self.coarse.refuse(self.keyframes.frame_index[kf], pose)
                self.refused += 1
        last = len(self.keyframes) - 1
        self.correction = self.keyframes.pose(last) @ invert(self.frontend[last])

    def refined(self, frame_indices: np.ndarray, frontend: np.ndarray) -> np.ndarray:
        """Final poses [N, 4, 4] of frames with frontend poses [N, 4, 4]: each is kept relative to the
        latest keyframe at or before it, at that keyframe's corrected pose (frames before the first
        keyframe keep their frontend pose)."""
        kf_frames = np.array(self.keyframes.frame_index, dtype=np.int64)
        out = np.array(frontend, dtype=np.float64, copy=True)
        if not len(kf_frames):
            return out
        slot = np.searchsorted(kf_frames, np.asarray(frame_indices), side="right") - 1
        for i, k in enumerate(slot):
            if k >= 0:
                out[i] = self.keyframes.pose(k) @ invert(self.frontend[k]) @ frontend[i]
        return out

    def csv(self) -> str:
        """Every mapping, BA and final step as CSV: step, kind (map, ba, final), ms, then the loss terms."""
        rows = ["step,kind,ms," + ",".join(CSV_TERMS)]
        for i, (kind, ms, terms) in enumerate(self.history):
            rows.append(f"{i},{kind},{ms:.2f}," + ",".join(f"{terms.get(n, float('nan')):.6g}" for n in CSV_TERMS))
        return "\n".join(rows) + "\n"

    def ms_per_step(self, kind: str = "map") -> float:
        """Median milliseconds of a ``map``, ``ba`` or ``final`` step so far (nan before any)."""
        ms = [h[1] for h in self.history if h[0] == kind]
        return float(np.median(ms)) if ms else float("nan")

    def steps(self, kind: str = "map") -> int:
        return sum(1 for h in self.history if h[0] == kind)

    def save(self, path: str | os.PathLike) -> Path:
        """torch.save network, optimiser and pose-model state atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {"mapper": self.mapper.state_dict() if self.mapper else None,
                 "ba": self.ba.state_dict() if self.ba else None}
        with atomic_path(path) as tmp:
            torch.save(state, tmp)
        return path
