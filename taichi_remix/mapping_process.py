"""Mapping in a process of its own beside the frontend (``system.worker: process``, the default).

Taichi holds the GIL for every kernel launch and torch retakes it for every op, so a mapping thread beside
the tracker ran its steps 5-24 times slower than alone (``bench/mapping_step.py --beside-frontend``) and
the frontend waited for the warm-up instead of tracking beside it. A child process has its own
interpreter and Taichi runtime: it holds a copy of the :class:`~taichi_remix.mapping.online.OnlineMap`
(its own coarse grid and pose store), and only frames, poses and results cross between the two.

What the child mirrors: for every keyframe it is sent, the parent's pose store entry (tracked and
corrected pose) and the coarse grid's integration at that corrected pose, which the frontend made in
its own copy before sending it. What comes back: every mapping call's losses and steps (the parent's
copy of the map keeps :attr:`~taichi_remix.mapping.online.OnlineMap.history` and ``busy_s`` current),
bundle adjustment's corrected poses (into the parent's pose store, from which new keyframes take their
correction), what mapping is doing (progress lines), the engine's warnings, and a failure. A checkpoint
is written by the child (the frontend's part is sent with the request, the map is the child's). After the
final pass, or when the run stops early, the child's whole map comes back pickled, and the parent's run
takes it in place of its own map, pose store and coarse grid (:meth:`Reconstruction._adopt`): the
re-integrated coarse grid, the trained field and BA's poses are then the parent's.

The child's coarse grid is fused at each keyframe only when the child takes that keyframe, after the
mapping calls before it, as in a run without a worker; the thread worker shares the frontend's coarse grid
and so has the frontend wait for the warm-up instead (see :mod:`taichi_remix.slam`).

Background steps (``mapping.background_steps``): lite maps every 100 frames, so after its warm-up the
child waited for frames most of the run, and the final pass (100 steps, 12 s on the 300-frame 640x480
room) ran with the frontend done. Whenever its job queue is empty the child now runs mapping steps over the
keyframes in a thread of its own at Linux's idle priority (SCHED_IDLE: it gets a core only while the
frontend leaves one free, and gives it back the moment a frontend thread wakes), each under the lock its
jobs take, so that a job waits at most for one step. Each stands in for a final-pass step, down to
``mapping.final_min_iterations`` (:attr:`~taichi_remix.mapping.online.OnlineMap.final_steps`). On that room
(lite, alternating runs): 190-260 background steps, a final pass of 25 steps, 3.99 and 4.13 frames/s
against 3.74 and 3.55 without, the frontend's tracking and fusion as fast, the mesh and the rendered
colours as good or better (F1 0.987 against 0.985, PSNR 26.4 against 24.3 dB in ``bench/online.py``).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import multiprocessing
import os
import pickle
import queue
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .backend import TAICHI_LOCK, current_backend, init_backend
from .checkpoint_file import packed, save_checkpoint
from .errors import LOG, UserError
from .mapping_thread import WAIT_REPORT_S
from .profiling import PROFILE, section

if TYPE_CHECKING:
    from .io.frame import Frame
    from .mapping.online import Activity, OnlineMap
    from .pose_store import PoseStore

CLOSE_S = 30.0
"""Seconds the parent waits for the child to exit once told to, before terminating it."""


class MappingProcess:
    """An :class:`~taichi_remix.mapping.online.OnlineMap` run by a child process, fed frame by frame; the
    frontend runs at most ``max_lead`` frames ahead of the oldest frame the child has not finished.

    Args:
        online_map: the run's map as it stands now (the child starts from a copy; this one is kept current
            with the child's steps and losses, :attr:`mirror`).
        pose_store: the parent's pose store, which bundle adjustment's corrections are written into.
        max_lead: the lead bound in frames.
    """

    def __init__(self, online_map: OnlineMap, pose_store: PoseStore, max_lead: int):
        self.mirror = online_map
        self.pose_store = pose_store
        self.max_lead = max(1, int(max_lead))
        self.pending: collections.deque[int] = collections.deque()
        """Indices of submitted frames the child has not finished, oldest first."""
        self.error: BaseException | None = None
        self.last: dict[str, float] | None = None
        self._reply: Any = None
        self._checkpoints = [0, 0]
        """Checkpoints asked of the child, and written by it."""
        ctx = multiprocessing.get_context("spawn")  # forking a process that runs Taichi and torch threads is unsafe
        self.jobs = ctx.Queue()
        self.results = ctx.Queue()
        self.idle = ctx.Value("b", 0, lock=False)
        """Set while the frontend waits: the child's steps then use every torch thread."""
        self.stop = ctx.Value("b", 0, lock=False)
        """Set when the final pass should end early."""
        backend = current_backend()
        with TAICHI_LOCK:
            state = _dumps(online_map)
        self.jobs.put(state)
        self.process = ctx.Process(target=_serve, name="taichi-remix-mapping", daemon=True,
                                   args=(self.jobs, self.results, self.idle, self.stop,
                                         (backend.arch, backend.threads, backend.debug), os.getpid()))
        with _main_module_hidden():
            self.process.start()

    # ----- the parent's side --------------------------------------------------------------------------
    def _take(self, message: tuple) -> None:
        kind = message[0]
        if kind == "done":
            _, index, losses, steps, busy_s, corrected = message
            if self.pending and self.pending[0] == index:
                self.pending.popleft()
            self.mirror.history.extend(steps)
            self.mirror.busy_s = busy_s
            if losses is not None:
                self.last = losses
            if corrected is not None:
                self.pose_store.mirror(*corrected)
        elif kind == "activity":
            self.mirror.activity = message[1]
        elif kind == "log":
            LOG.log(message[1], message[2])
        elif kind == "checkpointed":
            self._checkpoints[1] += 1
        elif kind == "error":
            self.error = message[1]
            self.pending.clear()
        else:  # a reply: "state" or "finished"
            self._reply = message

    def _collect(self, timeout: float | None) -> None:
        """Take every message the child sent, waiting up to ``timeout`` seconds for the first (None: don't)."""
        try:
            self._take(self.results.get(timeout=timeout) if timeout else self.results.get_nowait())
            while True:
                self._take(self.results.get_nowait())
        except queue.Empty:
            pass
        if self.error is None and not self.process.is_alive() and self.results.empty():
            self.error = UserError(f"the mapping process ended unexpectedly ({_how(self.process.exitcode)}); "
                                   "the run stops here and its last checkpoint is kept")
            self.pending.clear()

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def _wait(self, ready: Callable[[], bool], on_mapping: Callable[[Activity | None], None] | None,
              should_stop: Callable[[], bool] | None = None, timed: bool = True) -> None:
        """Take the child's messages until ``ready()`` (or a failure), telling ``on_mapping`` what mapping does
        meanwhile; the child uses every thread while the frontend waits (``timed``: a profile section,
        ``waiting for mapping``)."""
        self._collect(None)
        if ready() or self.error is not None:
            return
        self.idle.value = 1
        try:
            with section("waiting for mapping") if timed else contextlib.nullcontext():
                while not ready() and self.error is None:
                    self._collect(WAIT_REPORT_S)
                    if should_stop is not None and should_stop():
                        self.stop.value = 1
                    if on_mapping is not None:
                        on_mapping(self.mirror.activity)
        finally:
            self.idle.value = 0
            if on_mapping is not None:
                on_mapping(None)

    @property
    def activity(self) -> Activity | None:
        """What mapping does, as the child last reported it (taking the messages it sent meanwhile)."""
        self._collect(None)
        return self.mirror.activity

    def submit(self, frame: Frame, map_pose: np.ndarray, keyframe: int | None, tracked_pose: np.ndarray,
               on_mapping: Callable[[Activity | None], None] | None = None) -> dict[str, float] | None:
        """Send a fused frame (:meth:`OnlineMap.on_frame`'s arguments, and the keyframe's tracked pose); block
        while the oldest unfinished frame is ``max_lead`` frames behind it. Returns the losses the child
        reported since the last call."""
        self._raise()
        self.pending.append(frame.index)
        self.jobs.put(("frame", frame, map_pose, keyframe, tracked_pose))
        self._wait(lambda: not self.pending or frame.index - self.pending[0] < self.max_lead, on_mapping)
        self._raise()
        losses, self.last = self.last, None
        return losses

    def drain(self, on_mapping: Callable[[Activity | None], None] | None = None) -> None:
        """Wait until the child has finished every submitted frame (re-raising its failure)."""
        self._wait(lambda: not self.pending, on_mapping)
        self._raise()

    def _ask(self, request: tuple, on_mapping, should_stop=None) -> tuple:
        self.drain(on_mapping)
        self._reply = None
        self.jobs.put(request)
        self._wait(lambda: self._reply is not None, on_mapping, should_stop, timed=False)  # the child's own work
        self._raise()
        reply, self._reply = self._reply, None
        return reply

    def checkpoint(self, path: Path, content: dict[str, Any], wait: bool = True,
                   on_mapping: Callable[[Activity | None], None] | None = None) -> None:
        """Have the child write a checkpoint at ``path`` once it has finished every frame submitted before:
        ``content`` (the frontend's part) with its map as ``content["map"]``
        (:func:`~taichi_remix.checkpoint_file.save_checkpoint`); ``wait``: return once it is written
        (re-raising the child's failure), else at once (a failure is raised at a later call)."""
        self._raise()
        self._checkpoints[0] += 1
        self.jobs.put(("checkpoint", path, content))
        if wait:
            self._wait(lambda: self._checkpoints[1] >= self._checkpoints[0], on_mapping, timed=False)
            self._raise()

    def state(self, on_mapping: Callable[[Activity | None], None] | None = None) -> bytes:
        """The child's map once it has finished every submitted frame, pickled (:func:`load_map` reads it)."""
        return self._ask(("state",), on_mapping)[1]

    def finish(self, on_mapping: Callable[[Activity | None], None] | None = None,
               should_stop: Callable[[], bool] | None = None) -> bytes:
        """Drain, run the final pass in the child (:meth:`OnlineMap.finish`; ``should_stop`` asked while it
        runs) and return the child's map as :meth:`state` does; the child's profile joins this process's."""
        _, state, seconds, calls = self._ask(("finish",), on_mapping, should_stop)
        for name, s in seconds.items():
            PROFILE.add(name, s, calls[name])
        return state

    def close(self, on_mapping: Callable[[Activity | None], None] | None = None) -> None:
        """Drain (re-raising the child's failure), then stop the child and wait for it to exit."""
        try:
            self.drain(on_mapping)
        finally:
            self._end()

    def _end(self) -> None:
        if self.process.is_alive():
            self.jobs.put(None)
            self.process.join(CLOSE_S)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(CLOSE_S)
        self.jobs.cancel_join_thread()  # frames the child never read must not hold this process at exit
        self.jobs.close()
        self.results.close()


@contextlib.contextmanager
def _main_module_hidden():
    """Start a spawned child without the caller's ``__main__``: spawn runs the main script again in the child
    (as ``__mp_main__``), and a script that starts a run at its top level, without an
    ``if __name__ == "__main__"`` guard, would start it again there. The child needs nothing from it."""
    main = sys.modules["__main__"]
    saved = {name: vars(main)[name] for name in ("__file__", "__spec__") if name in vars(main)}
    for name in saved:
        setattr(main, name, None) if name == "__spec__" else delattr(main, name)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(main, name, value)


def _how(exitcode: int | None) -> str:
    if exitcode == -signal.SIGKILL:
        return "killed by SIGKILL, as the out-of-memory killer does"
    if exitcode is not None and exitcode < 0:
        return f"ended by signal {-exitcode}, {signal.strsignal(-exitcode)}"
    return f"exit code {exitcode}"


def _dumps(online_map: OnlineMap, dumps: Callable[[Any], Any] = lambda obj: pickle.dumps(
        obj, protocol=pickle.HIGHEST_PROTOCOL)) -> Any:
    idle, online_map.frontend_idle = online_map.frontend_idle, False  # the child's view of a shared byte
    try:
        return dumps(online_map)
    finally:
        online_map.frontend_idle = idle


def load_map(state: bytes) -> OnlineMap:
    """The map of :meth:`MappingProcess.state` (its volumes are rebuilt in this process)."""
    with section("receiving the map"), TAICHI_LOCK:
        return pickle.loads(state)


# ----- the child's side ---------------------------------------------------------------------------------
class _Flag:
    """True while a shared byte is set (the child's view of the frontend waiting)."""

    def __init__(self, value):
        self.value = value

    def __bool__(self) -> bool:
        return bool(self.value.value)


class _Forward(logging.Handler):
    """Sends the child's engine messages to the parent, which logs them."""

    def __init__(self, results):
        super().__init__()
        self.results = results

    def emit(self, record: logging.LogRecord) -> None:
        self.results.put(("log", record.levelno, record.getMessage()))


def _picklable(error: BaseException) -> BaseException:
    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:  # noqa: BLE001 - any failure to round-trip: send its text instead
        return RuntimeError(f"mapping process: {''.join(traceback.format_exception_only(error)).strip()}")


def _watch_parent(parent: int) -> None:
    """End this process once its parent is gone (killed: nothing else would tell the child, whose job queue
    never closes)."""
    while os.getppid() == parent:
        time.sleep(WAIT_REPORT_S)
    os._exit(1)


def _report(online_map: OnlineMap, results, stopped: threading.Event) -> None:
    """Send what mapping does whenever it changes (polled every :data:`WAIT_REPORT_S` / 2)."""
    last = None
    while not stopped.wait(WAIT_REPORT_S / 2):
        activity = online_map.activity
        if activity != last:
            results.put(("activity", activity))
            last = activity


def _map_frame(online_map: OnlineMap, frame: Frame, map_pose: np.ndarray, keyframe: int | None,
               tracked_pose: np.ndarray) -> tuple[dict[str, float] | None, tuple | None]:
    """One frame into the child's map: a keyframe first as the frontend took it into its copy (the pose
    store entry, the coarse grid). Returns the losses and, when bundle adjustment moved keyframes, every
    keyframe's corrected pose and the correction."""
    poses = online_map.poses
    if keyframe is not None:
        poses.add(frame.index, tracked_pose, pose=map_pose)
        online_map.coarse.integrate(frame.index, frame.depth, frame.rgb, frame.intrinsics, map_pose)
    version = poses.version
    losses = online_map.on_frame(frame, map_pose, keyframe, tracked=tracked_pose)
    corrected = ([kf.pose for kf in poses.keyframes], poses.correction) if poses.version != version else None
    return losses, corrected


def _background(online_map: OnlineMap, busy: threading.Lock, waiting: threading.Event,
                stopped: threading.Event) -> None:
    """Background steps (:meth:`OnlineMap.background_step`) while the child waits for a job (``waiting``), each
    under ``busy``, the lock the child's jobs take; at idle CPU priority, so that they run only on cycles the
    frontend leaves (Linux's SCHED_IDLE: a frontend thread that wakes takes its core back at once; the map's
    Taichi kernels run on Taichi's threads, at normal priority)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # this thread only
    except (AttributeError, OSError):  # no idle priority here: steps would slow the frontend down
        return
    while not stopped.is_set():
        if not waiting.wait(WAIT_REPORT_S):
            continue
        with busy:
            ran = waiting.is_set() and not stopped.is_set() and online_map.background_step()
        if not ran:
            stopped.wait(0.05)


def _serve(jobs, results, idle, stop, backend: tuple, parent: int) -> None:
    """The child's loop: the map's state first, then frames, requests, and None to end (``parent``: the
    parent's pid); background steps beside it (``mapping.background_steps``)."""
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what a Ctrl-C stops
    LOG.handlers, LOG.propagate = [_Forward(results)], False
    LOG.setLevel(logging.INFO)  # the parent's handlers choose what to print
    init_backend(*backend)
    PROFILE.reset()
    online_map = pickle.loads(jobs.get())
    online_map.frontend_idle = _Flag(idle)
    stopped = threading.Event()
    threading.Thread(target=_report, args=(online_map, results, stopped), daemon=True).start()
    busy, waiting = threading.Lock(), threading.Event()
    background = threading.Thread(target=_background, args=(online_map, busy, waiting, stopped), daemon=True)
    if online_map.cfg.mapping.background_steps:
        background.start()
    failed = False
    sent = len(online_map.history)
    try:
        while True:
            try:
                job = jobs.get_nowait()  # a job waiting goes first: a background step starts only on an empty queue
            except queue.Empty:
                waiting.set()
                job = jobs.get()
                waiting.clear()
            if job is None:
                break
            if failed:  # the parent raises the failure and asks for nothing more
                continue
            with busy:
                try:
                    if job[0] == "frame":
                        losses, corrected = _map_frame(online_map, *job[1:])
                        results.put(("done", job[1].index, losses, online_map.history[sent:], online_map.busy_s,
                                     corrected))
                        sent = len(online_map.history)
                    elif job[0] == "state":
                        results.put(("state", _dumps(online_map)))
                    elif job[0] == "checkpoint":
                        with section("writing the checkpoint"):
                            save_checkpoint(job[1], {**job[2], "map": _dumps(online_map, packed)})
                        results.put(("checkpointed",))
                    elif job[0] == "finish":
                        online_map.finish(lambda a: results.put(("activity", a)), lambda: bool(stop.value))
                        results.put(("finished", _dumps(online_map), dict(PROFILE.seconds), dict(PROFILE.calls)))
                except BaseException as e:  # noqa: BLE001 - handed to the parent, which raises it
                    failed = True
                    stopped.set()  # no more background steps either
                    results.put(("error", _picklable(e)))
    finally:
        stopped.set()
        if background.is_alive():
            background.join()  # its step ends first: a thread killed inside torch or Taichi aborts the process
