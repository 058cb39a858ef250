"""The online loop of a run: the frontend tracks and fuses every frame, mapping learns the mixed
map and adjusts the keyframe poses beside it.

Frontend (the calling thread): :class:`~taichi_remix.pipeline.ExplicitPipeline` (tracking against the
moving volume, fine and coarse fusion; or fusion at ground-truth poses). Backend:
:class:`~taichi_remix.mapping.online.OnlineMap` (keyframes, mapping, BA, re-integration), run either inline
after each frame (``system.deterministic``: one thread, reproducible), or beside the frontend
(``system.worker``) in a child process (:class:`~taichi_remix.mapping_process.MappingProcess`, the default:
it holds its own copy of the map, coarse grid included) or in a worker thread fed through a queue. The
frontend never runs more than ``system.max_lead_frames`` frames ahead of the oldest frame the worker has
not finished. With the thread worker it also waits for the warm-up on the first keyframe, as an inline
run does: while it ran up to 30 frames ahead instead (the coarse grid the residual is learned over, shared
with the frontend, growing beneath the warm-up), the quick start's rendered colours came out 0.7-1.2 dB
worse (PSNR 25.5-25.9 against 26.7 dB with ``max_lead_frames`` 1 or inline). The process's coarse grid
takes each keyframe only when mapping reaches it, so the frontend tracks on through the warm-up.

Threads and Taichi (the thread worker): Taichi 1.7.4 is not thread-safe and holds the GIL while a kernel runs, so every
Taichi call runs under :data:`~taichi_remix.backend.TAICHI_LOCK` (the frontend holds it for a whole
frame and hands it over to a waiting worker between search iterations and before fusion; the coarse
grid, which both threads use, takes it in its own methods and queries, and the hash grid's kernels take
it too). The two threads overlap where torch computes without the GIL; :attr:`Reconstruction.overlap`
measures how much.

Poses: the run's :class:`~taichi_remix.pose_store.PoseStore` holds every keyframe's tracked and
corrected pose. The frontend adds keyframes there and carries new frames by its correction; mapping
takes keyframes from it and writes bundle adjustment's poses back.

Checkpoints: :meth:`Reconstruction.checkpoint` pickles the whole run at a frame boundary (volumes as their
blocks, networks, optimisers, keyframes, random generators, poses, the next frame's index): the frontend
as it is then, and the map once mapping has taken in every frame before. The two are stored apart, so that
the mapping process writes the file itself with the frontend's part it is sent and its own map, after the
frames before it, while the frontend tracks on (it pays only its own pickling: 0.6 s on the 300-frame
640x480 room, where taking the child's map into this process and writing the whole cost 4-6 s); a run
stopped early takes the child's map first. :meth:`Reconstruction.restore` rebuilds it in a new process
(reading only the types a checkpoint holds: :mod:`.checkpoint_file`), and the run continues
from :attr:`Reconstruction.next_frame` as if it had never stopped (when deterministic: to float
rounding; torch's CPU kernels are not always bitwise reproducible across processes).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from . import __version__
from .backend import TAICHI_LOCK, current_backend, init_backend
from .checkpoint_file import load_checkpoint, packed, save_checkpoint, unpacked
from .config import Config
from .errors import UserError
from .io.frame import Frame, Sequence
from .io.read_ahead import read_ahead
from .mapping_process import MappingProcess, load_map
from .mapping_thread import MappingThread
from .pipeline import ExplicitPipeline, TrackedFrame
from .pose_source import PoseSource
from .pose_store import PoseStore
from .profiling import section
from .result import RunResult
from .volume.mesh import Mesh, extract_mesh

if TYPE_CHECKING:
    from .mapping.online import Activity, OnlineMap


@dataclass(frozen=True)
class Progress:
    """What the loop reports after each frame."""

    tracked: TrackedFrame
    frame: Frame
    losses: dict[str, float] | None
    """The last mapping step's losses, when mapping ran since the previous report."""


class Reconstruction:
    """One run's frontend and (optional) mapping.

    Taichi is initialised first (:func:`~taichi_remix.backend.init_backend` with its defaults) unless it is
    already.

    Args:
        cfg: the run's config.
        poses: where the poses come from: ``"tracked"`` (the default), ``"gt"`` (the sequence's ground
            truth, ``fuse --poses gt``), an [N, 4, 4] array of camera-to-world poses by frame index, or a
            :class:`~taichi_remix.pose_source.PoseSource`.
        residual: learn the mixed field (and run BA, unless ``ba.mode`` is none); None follows
            ``residual.enabled``.
        threaded: run mapping in a worker thread; None follows ``not system.deterministic``.
    """

    _map_lost = False
    """Set when the mapping process failed: the map it held is gone, and no checkpoint is written over the last."""

    def __init__(self, cfg: Config, poses: PoseSource | str | np.ndarray = "tracked", residual: bool | None = None,
                 threaded: bool | None = None):
        if current_backend() is None:
            init_backend()
        self.cfg = cfg
        self.residual = cfg.residual.enabled if residual is None else bool(residual)
        self.pose_store = PoseStore(cfg.mapping.keyframe_every)
        """The run's keyframes and their tracked and corrected poses (the frontend adds, BA corrects)."""
        self.frontend = ExplicitPipeline.from_config(cfg, PoseSource.of(poses), fine=not self.residual,
                                                     pose_store=self.pose_store)
        self.threaded = (not cfg.system.deterministic) if threaded is None else bool(threaded)
        self.online_map = None
        if self.residual:
            from .mapping.online import OnlineMap

            threads = cfg.system.mapping_threads or (1 if self.threaded else None)
            self.online_map = OnlineMap(cfg, self.frontend.fusion.coarse, self.pose_store, threads=threads)
        self._worker: MappingThread | None = None
        self.frontend_s = 0.0
        """Seconds the frontend spent on frames."""
        self.wall_s = 0.0
        """Seconds from the first frame to the end of :meth:`finish`."""
        self._t0: float | None = None
        self._finished = False
        self.on_mapping: Callable[[Activity | None], None] | None = None
        """The ``on_mapping`` of the :meth:`run` in progress."""
        self.owner: dict[str, str] = {}
        """What the run folder writing this reconstruction recorded about it (its run id, the sequence's
        fingerprint), saved in every checkpoint with the package version: a resume checks them."""

    def process(self, frame: Frame) -> Progress:
        """Track (or place) and fuse one frame, then hand it to mapping."""
        frame = self.frontend.in_range(frame)  # mapping maps what the frontend fuses
        if self._t0 is None:
            self._t0 = time.perf_counter()
        t0 = time.perf_counter()
        correction = self.pose_store.correction  # the one BA's worker may replace meanwhile
        if self.online_map is not None and self.threaded and self._worker is None:
            self._worker = self._start_worker()  # before this frame is fused: the worker's copy starts here
        with TAICHI_LOCK:
            tracked = self.frontend.track_and_fuse(frame)
        self.frontend_s += time.perf_counter() - t0
        losses = None
        if self.online_map is not None and tracked.ok:
            keyframe = tracked.keyframe
            map_pose = correction @ tracked.pose if keyframe is None else self.pose_store.pose(keyframe)
            if self.threaded:
                warm_up = isinstance(self._worker, MappingThread) and self.online_map.mapper is None
                losses = self._worker.submit(frame, map_pose, keyframe, tracked.pose, self.on_mapping)
                if warm_up:  # this frame may have started it: the frontend waits for it (see the module note)
                    self._worker.drain(self.on_mapping)
            else:
                losses = self.online_map.on_frame(frame, map_pose, keyframe, tracked=tracked.pose)
        return Progress(tracked, frame, losses)

    def _start_worker(self) -> "MappingThread | MappingProcess":
        lead = self.cfg.system.max_lead_frames
        if self.cfg.system.worker == "thread":
            return MappingThread(self.online_map, lead)
        return MappingProcess(self.online_map, self.pose_store, lead)

    def _adopt(self, online_map: OnlineMap | bytes) -> None:
        """Take a map (a mapping process's, pickled: :meth:`MappingProcess.state`, :meth:`MappingProcess.finish`;
        or a checkpoint's) as the run's: its pose store and coarse grid replace the frontend's. The old ones
        are let go first, so that the map's coarse grid takes their Taichi fields (new fields would compile
        the grid's kernels again: about 2 s)."""
        self.online_map = self.frontend.fusion.coarse = None
        if isinstance(self._worker, MappingProcess):
            self._worker.mirror = None
        if isinstance(online_map, bytes):
            online_map = load_map(online_map)
        self.online_map = online_map
        self.pose_store = self.frontend.pose_store = online_map.poses
        self.frontend.fusion.coarse = online_map.coarse
        if isinstance(self._worker, MappingProcess):
            self._worker.mirror, self._worker.pose_store = online_map, online_map.poses

    def run(self, frames: Iterable[Frame], progress: Callable[[Progress], None] | None = None,
            checkpoint: str | os.PathLike | None = None, should_stop: Callable[[], bool] | None = None,
            on_mapping: Callable[[Activity | None], None] | None = None) -> RunResult:
        """Process every frame (a :class:`~taichi_remix.io.frame.Sequence`, whose frames a thread reads a few
        ahead, or any iterable of frames; calling ``progress`` after each), then :meth:`finish`.

        Args:
            checkpoint: write :meth:`checkpoint` there every ``system.checkpoint_every`` keyframes
                (``checkpoint_every * mapping.keyframe_every`` frames) or ``system.checkpoint_seconds``,
                whichever comes first, and when stopped early.
            should_stop: asked after each frame; True stops the run there (after a checkpoint), without
                the final mapping pass; asked again before each final-pass step, True ends that pass
                there (:attr:`~taichi_remix.mapping.online.OnlineMap.final_steps_done` says how far it got).
            on_mapping: told what mapping is doing (:attr:`OnlineMap.activity`) every
                :data:`~taichi_remix.mapping_thread.WAIT_REPORT_S` while the frontend waits for it, and before each final-pass step.

        Returns:
            The run's :class:`~taichi_remix.result.RunResult` (``finished`` False when ``should_stop``
            stopped it). On an error the worker is stopped without the final mapping pass and the error
            propagates.
        """
        every = self.cfg.system.checkpoint_every * self.cfg.mapping.keyframe_every if checkpoint else 0
        seconds = self.cfg.system.checkpoint_seconds if checkpoint else 0.0
        last = time.perf_counter()
        self.on_mapping = on_mapping
        if isinstance(frames, Sequence):  # its frames are decoded in a thread, a few ahead
            self.pose_source.check(frames)
            frames = (frame_at() for frame_at in read_ahead(frames.__getitem__, range(len(frames))))
        try:
            for frame in frames:
                report = self.process(frame)
                if progress is not None:
                    progress(report)
                if should_stop is not None and should_stop():
                    if checkpoint is not None:
                        self.checkpoint(checkpoint)
                    self.stop()
                    return self.result(finished=False)
                if (every > 0 and self.next_frame % every == 0) or \
                        (seconds > 0 and time.perf_counter() - last >= seconds):
                    self.checkpoint(checkpoint, wait=False)
                    last = time.perf_counter()
        except BaseException:
            self.stop()
            raise
        finally:
            self.on_mapping = None
        self.finish(on_mapping, should_stop)
        return self.result()

    def result(self, finished: bool = True) -> RunResult:
        """What the run has produced so far (:meth:`run` returns it)."""
        busy = self.online_map.busy_s if self.online_map is not None else 0.0
        return RunResult(finished, self.timestamps, self.poses, self.frontend_poses, list(self.frontend.frames),
                         self.wall_s, self.frontend_s, busy, self)

    @property
    def pose_source(self) -> PoseSource:
        """Where the run's poses come from (the frontend's)."""
        return self.frontend.pose_source

    @property
    def mesh_source(self) -> str:
        """What :meth:`mesh` meshes: ``mixed`` (the residual ran), ``fine`` (the fine TSDF volume, residual
        off) or ``coarse`` (the residual never started: no keyframe was mapped)."""
        if self.online_map is not None and self.online_map.field is not None:
            return "mixed"
        return "fine" if self.frontend.fusion.fine is not None else "coarse"

    def mesh(self) -> Mesh:
        """The run's mesh (``mesh.ply``), from :attr:`mesh_source`: the mixed field trimmed to what the
        keyframes support, the fine TSDF volume, or the coarse grid."""
        source = self.mesh_source
        with section("mesh"), TAICHI_LOCK:
            if source == "mixed":
                from .mapping.mesh import mixed_mesh

                return mixed_mesh(self.online_map.field)
            return extract_mesh(self.frontend.fusion.fine if source == "fine" else self.frontend.fusion.coarse.volume)

    def coarse_mesh(self) -> Mesh:
        """The coarse grid's mesh (``mesh_coarse.ply``)."""
        with TAICHI_LOCK:
            return extract_mesh(self.frontend.fusion.coarse.volume)

    @property
    def next_frame(self) -> int:
        """Index of the first frame not processed yet (where a restored run continues)."""
        return len(self.frontend.frames)

    def checkpoint(self, path: str | os.PathLike, wait: bool = True) -> Path:
        """Write the whole run state to ``path`` atomically: the frontend as it is now and the map once
        mapping has taken in every frame submitted before (:mod:`.checkpoint_file`).

        With the mapping process the child writes the file, with this process's frontend bytes and its own
        map (which never crosses here); ``wait`` False returns at once, and a failure to write surfaces at
        a later frame.

        Raises:
            UserError: less free space than the previous checkpoint took (checked first), or the write
                failed (one line; the previous checkpoint stays).
        """
        if self._map_lost:
            raise UserError("the mapping process failed, so this run holds no current map to save: the previous "
                            "checkpoint is kept", path=path)
        if isinstance(self._worker, MappingThread):
            self._worker.drain(self.on_mapping)
        with section("checkpoint"):
            content = {"version": CHECKPOINT_VERSION, "package": __version__, "frontend": self._frontend_state()}
            if isinstance(self._worker, MappingProcess):
                self._worker.checkpoint(Path(path), content, wait, self.on_mapping)
                return Path(path)
            with TAICHI_LOCK:
                content["map"] = packed(self.online_map) if self.online_map is not None else None
            return save_checkpoint(Path(path), content)

    def _frontend_state(self) -> torch.Tensor:
        """This run without its map (the online map, pose store and coarse grid it holds), as
        :func:`~taichi_remix.checkpoint_file.packed` writes it; without a map, all of it."""
        if self.online_map is None:
            with TAICHI_LOCK:
                return packed(self)
        parts = self.online_map, self.pose_store, self.frontend.pose_store, self.frontend.fusion.coarse
        self.online_map = self.pose_store = self.frontend.pose_store = self.frontend.fusion.coarse = None
        try:
            with TAICHI_LOCK:
                return packed(self)
        finally:
            self.online_map, self.pose_store, self.frontend.pose_store, self.frontend.fusion.coarse = parts

    @classmethod
    def restore(cls, path: str | os.PathLike) -> "Reconstruction":
        """The run saved by :meth:`checkpoint` (Taichi must be initialised; the volumes are rebuilt).

        The file is read without running code it names (:func:`~taichi_remix.checkpoint_file.load_checkpoint`).

        Raises:
            UserError: written by another version of taichi-remix (or in another format), or naming code
                no checkpoint holds.
            ValueError: not a taichi-remix checkpoint.
        """
        with TAICHI_LOCK:
            state = load_checkpoint(path, device="cpu")  # the parts' tensors go to the run's device
        if not isinstance(state, dict) or not isinstance(state.get("version"), int):
            raise ValueError("not a taichi-remix checkpoint")
        if state["version"] != CHECKPOINT_VERSION:
            when = "an earlier" if state["version"] < CHECKPOINT_VERSION else "a later"
            raise UserError(f"a checkpoint of {when} taichi-remix (format {state['version']}, this one "
                            f"reads {CHECKPOINT_VERSION}): a run continues with the version that started it",
                            path=path)
        if state.get("package") != __version__:
            raise UserError(f"written by taichi-remix {state.get('package')}, this is {__version__}: a run "
                            "continues with the version that started it", path=path)
        with TAICHI_LOCK:
            recon = unpacked(state["frontend"], path)
            online_map = unpacked(state["map"], path) if state["map"] is not None else None
        if online_map is not None:
            recon._adopt(online_map)
        return recon

    def __getstate__(self) -> dict:
        state = dict(vars(self))
        state["_worker"] = None
        state["on_mapping"] = None
        state["_t0"] = None
        state["_elapsed"] = time.perf_counter() - self._t0 if self._t0 is not None else 0.0
        return state

    def __setstate__(self, state: dict) -> None:
        elapsed = state.pop("_elapsed")
        vars(self).update(state)
        if elapsed:
            self._t0 = time.perf_counter() - elapsed  # wall time counts the earlier sessions too

    def stop(self) -> None:
        """Stop the worker after the frames it holds, without raising its failure or mapping further (a
        mapping process's map becomes the run's first)."""
        worker = self._worker
        if isinstance(worker, MappingProcess):
            adopted = False
            if worker.error is None:
                with contextlib.suppress(BaseException):  # it failed now, or a second Ctrl-C came
                    self._adopt(worker.state())
                    adopted = True
            if not adopted:
                self._map_lost = True  # this process's copy of the map is not the map: checkpoints would lose it
        self._worker = None
        if worker is not None:
            with contextlib.suppress(BaseException):
                worker.close()

    def finish(self, on_mapping: Callable[[Activity | None], None] | None = None,
               should_stop: Callable[[], bool] | None = None) -> None:
        """Wait for mapping to take in every submitted frame (re-raising a worker failure), then run
        its final mapping steps (:meth:`~taichi_remix.mapping.online.OnlineMap.finish`); ``on_mapping``
        and ``should_stop`` as in :meth:`run`."""
        if isinstance(self._worker, MappingProcess) and not self._finished:
            self._finished = True  # the final pass runs in the process
            try:
                self._adopt(self._worker.finish(on_mapping, should_stop))
            except BaseException:
                self.stop()
                raise
            worker, self._worker = self._worker, None
            worker.close()
        if self._worker is not None:
            worker, self._worker = self._worker, None
            worker.close(on_mapping)
        if self.online_map is not None and not self._finished:
            self._finished = True
            self.online_map.finish(on_mapping, should_stop)
        if self._t0 is not None:
            self.wall_s = time.perf_counter() - self._t0

    @property
    def timestamps(self) -> np.ndarray:
        return self.frontend.timestamps

    @property
    def frontend_poses(self) -> np.ndarray:
        """[N, 4, 4] the poses as tracked (``traj_frontend.txt``)."""
        return self.frontend.poses

    @property
    def poses(self) -> np.ndarray:
        """[N, 4, 4] final poses: frontend poses carried by BA's keyframe corrections (``traj.txt``)."""
        indices = np.array([f.index for f in self.frontend.frames])
        return self.pose_store.refined(indices, self.frontend_poses)

    @property
    def overlap(self) -> float:
        """Share of the shorter of frontend and mapping time that ran at the same time as the other
        (0: strictly one after the other, 1: fully hidden); nan without mapping."""
        if self.online_map is None or not self.wall_s:
            return float("nan")
        shorter = min(self.frontend_s, self.online_map.busy_s)
        if shorter <= 0:
            return float("nan")
        return float(np.clip((self.frontend_s + self.online_map.busy_s - self.wall_s) / shorter, 0.0, 1.0))


CHECKPOINT_VERSION = 14
"""Format of :meth:`Reconstruction.checkpoint` (14: the keyframe database's rays by view, with the frames
attached to keyframes; 13: the mapper's and BA's generators as their states)."""
