"""The backend worker thread: bounded lead over the frontend, failures surface in the frontend."""

import time
from types import SimpleNamespace

import numpy as np
import pytest

from taichi_remix.slam import _Worker


class SlowBackend:
    """Stands in for OnlineMap: every 4th frame takes a while, and it records what it saw."""

    def __init__(self, fail_at: int | None = None):
        self.seen: list[int] = []
        self.fail_at = fail_at

    def on_frame(self, frame, pose, map_pose):
        if frame.index == self.fail_at:
            raise RuntimeError("mapping failed")
        if frame.index % 4 == 0:
            time.sleep(0.05)
        self.seen.append(frame.index)
        return {"total": float(frame.index)}


def _frame(i):
    return SimpleNamespace(index=i)


def test_the_frontend_never_leads_the_worker_by_more_than_the_bound():
    backend = SlowBackend()
    worker = _Worker(backend, max_lead=3)
    leads = []
    for i in range(40):
        worker.submit(_frame(i), np.eye(4), np.eye(4))
        with worker.cond:
            leads.append(i - worker.pending[0] + 1 if worker.pending else 0)
    worker.close()
    assert backend.seen == list(range(40))  # every frame, in order
    assert max(leads) <= 3 and max(leads) >= 2  # it did run ahead, within the bound
    assert not worker.thread.is_alive()


def test_a_worker_failure_is_raised_in_the_frontend():
    worker = _Worker(SlowBackend(fail_at=5), max_lead=2)
    with pytest.raises(RuntimeError, match="mapping failed"):
        for i in range(20):
            worker.submit(_frame(i), np.eye(4), np.eye(4))
        worker.close()
    worker.jobs.put(None)
    worker.thread.join(timeout=5)
    assert not worker.thread.is_alive()


def test_a_failing_frame_source_stops_the_worker_without_the_final_pass():
    from taichi_remix.slam import Reconstruction

    class Backend(SlowBackend):
        finished = False

        def finish(self):
            self.finished = True

    recon = Reconstruction.__new__(Reconstruction)  # only the worker bookkeeping matters here
    recon.backend, recon._worker, recon._finished, recon._t0 = Backend(), None, False, None
    recon._worker = _Worker(recon.backend, max_lead=2)

    def frames():
        yield from ()
        raise OSError("disk gone")

    with pytest.raises(OSError, match="disk gone"):
        recon.run(frames())
    assert recon._worker is None and not recon.backend.finished
