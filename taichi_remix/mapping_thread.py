"""Mapping in a worker thread beside the frontend (``system.worker: thread``): frames in through a queue,
the frontend held back to a bounded lead. It shares the frontend's Taichi runtime (under
:data:`~taichi_remix.backend.TAICHI_LOCK`), coarse grid and pose store; see :mod:`taichi_remix.slam`.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from .profiling import section

if TYPE_CHECKING:
    from .io.frame import Frame
    from .mapping.online import Activity

WAIT_REPORT_S = 0.5
"""Seconds between reports of what mapping does while the frontend waits for it."""


class MappingThread:
    """The mapping in a thread: frames in through a queue, the frontend held back to a bounded lead.

    While the frontend waits for it, mapping may use every torch thread (``mapping.frontend_idle``).
    """

    def __init__(self, online_map, max_lead: int):
        self.online_map = online_map
        self.max_lead = max(1, int(max_lead))
        self.jobs: queue.Queue = queue.Queue()
        self.pending: list[int] = []
        """Indices of submitted frames the worker has not finished, oldest first."""
        self.cond = threading.Condition()
        self.error: BaseException | None = None
        self.last: dict[str, float] | None = None
        self.thread = threading.Thread(target=self._loop, name="taichi-remix-mapping", daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            frame, map_pose, keyframe, tracked_pose = job
            try:
                if self.error is None:
                    losses = self.online_map.on_frame(frame, map_pose, keyframe, tracked=tracked_pose)
                    if losses is not None:
                        self.last = losses
            except BaseException as e:  # handed to the frontend thread, which re-raises it
                self.error = e
            with self.cond:
                self.pending.remove(frame.index)
                self.cond.notify_all()

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def _wait(self, ready: Callable[[], bool], on_mapping: Callable[[Activity | None], None] | None) -> None:
        """Block (holding ``cond``) until ``ready()``, telling ``on_mapping`` what mapping does meanwhile."""
        if ready():
            return
        self.online_map.frontend_idle = True
        try:
            with section("waiting for mapping"):
                while not self.cond.wait_for(ready, timeout=WAIT_REPORT_S):
                    if on_mapping is not None:
                        on_mapping(self.online_map.activity)
        finally:
            self.online_map.frontend_idle = False
            if on_mapping is not None:
                on_mapping(None)

    def submit(self, frame: Frame, map_pose: np.ndarray, keyframe: int | None, tracked_pose: np.ndarray | None = None,
               on_mapping: Callable[[Activity | None], None] | None = None) -> dict[str, float] | None:
        """Queue a frame (:meth:`OnlineMap.on_frame`'s arguments and its tracked pose); block while the
        oldest unfinished frame is ``max_lead`` frames behind it. Returns the losses the worker reported
        since the last call."""
        self._raise()
        with self.cond:
            self.pending.append(frame.index)
            self.jobs.put((frame, map_pose, keyframe, tracked_pose))
            self._wait(lambda: not self.pending or frame.index - self.pending[0] < self.max_lead
                       or self.error is not None, on_mapping)
        self._raise()
        losses, self.last = self.last, None
        return losses

    def drain(self, on_mapping: Callable[[Activity | None], None] | None = None) -> None:
        """Wait until the worker has finished every submitted frame (re-raising its failure)."""
        with self.cond:
            self._wait(lambda: not self.pending or self.error is not None, on_mapping)
        self._raise()

    def close(self, on_mapping: Callable[[Activity | None], None] | None = None) -> None:
        """Drain the queue (re-raising a worker failure) and stop the thread."""
        try:
            self.drain(on_mapping)
        finally:
            self.jobs.put(None)
            self.thread.join()
