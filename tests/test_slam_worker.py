"""The mapping worker thread: bounded lead over the frontend, failures surface in the frontend."""

import time
from types import SimpleNamespace

import numpy as np
import pytest
from small_runs import SMALL_MAPPING, SMALL_SEARCH

from taichi_remix.profiling import PROFILE
from taichi_remix.mapping_thread import MappingThread


class SlowMapping:
    """Stands in for OnlineMap: every 4th frame takes a while, and it records what it saw."""

    def __init__(self, fail_at: int | None = None):
        self.seen: list[int] = []
        self.fail_at = fail_at

    def on_frame(self, frame, map_pose, keyframe, tracked=None):
        if frame.index == self.fail_at:
            raise RuntimeError("mapping failed")
        if frame.index % 4 == 0:
            time.sleep(0.05)
        self.seen.append(frame.index)
        return {"total": float(frame.index)}


def _frame(i):
    return SimpleNamespace(index=i)


def test_the_frontend_never_leads_the_worker_by_more_than_the_bound():
    mapping = SlowMapping()
    worker = MappingThread(mapping, max_lead=3)
    leads = []
    for i in range(40):
        worker.submit(_frame(i), np.eye(4), None)
        with worker.cond:
            leads.append(i - worker.pending[0] + 1 if worker.pending else 0)
    worker.close()
    assert mapping.seen == list(range(40))  # every frame, in order
    assert max(leads) <= 3 and max(leads) >= 2  # it did run ahead, within the bound
    assert not worker.thread.is_alive()


def test_a_worker_failure_is_raised_in_the_frontend():
    worker = MappingThread(SlowMapping(fail_at=5), max_lead=2)
    with pytest.raises(RuntimeError, match="mapping failed"):
        for i in range(20):
            worker.submit(_frame(i), np.eye(4), None)
        worker.close()
    worker.jobs.put(None)
    worker.thread.join(timeout=5)
    assert not worker.thread.is_alive()


def test_a_failing_frame_source_stops_the_worker_without_the_final_pass():
    from taichi_remix.slam import Reconstruction

    class FinishingMapping(SlowMapping):
        finished = False

        def finish(self):
            self.finished = True

    recon = Reconstruction.__new__(Reconstruction)  # only the worker bookkeeping matters here
    recon.online_map, recon._worker, recon._finished, recon._t0 = FinishingMapping(), None, False, None
    recon._worker = MappingThread(recon.online_map, max_lead=2)

    def frames():
        yield from ()
        raise OSError("disk gone")

    with pytest.raises(OSError, match="disk gone"):
        recon.run(frames())
    assert recon._worker is None and not recon.online_map.finished


def test_while_the_frontend_waits_mapping_may_use_every_thread_and_says_what_it_does():
    from taichi_remix.mapping.online import Activity

    class WarmingMapping:
        """The first frame's warm-up takes 1.2 s, in steps the frontend hears about."""

        frontend_idle = False
        activity = None

        def __init__(self):
            self.idle_seen: list[bool] = []

        def on_frame(self, frame, map_pose, keyframe, tracked=None):
            steps = 12 if frame.index == 0 else 0
            for k in range(steps):
                self.activity = Activity("warm-up", k, steps)
                self.idle_seen.append(self.frontend_idle)
                time.sleep(0.1)
            self.activity = None
            return None

    mapping = WarmingMapping()
    worker = MappingThread(mapping, max_lead=2)
    heard = []
    PROFILE.reset()
    for i in range(3):
        worker.submit(_frame(i), np.eye(4), None, on_mapping=heard.append)
        time.sleep(0.25)  # the frontend tracks a frame; the third submit then waits for the warm-up
    worker.close(heard.append)
    waited = PROFILE.seconds["waiting for mapping"]  # the profile shows the frontend's waits
    assert 1.2 - 0.5 - 0.1 <= waited <= 1.2 and PROFILE.calls["waiting for mapping"] >= 1
    said = [str(a) for a in heard if a is not None]
    assert said and all(s.startswith("warm-up ") and s.endswith("/12") for s in said)
    assert heard[-1] is None  # the wait ended
    assert any(mapping.idle_seen) and not mapping.idle_seen[0]  # all threads only once the frontend waited
    assert mapping.frontend_idle is False


def test_a_threaded_run_tracks_its_second_frame_after_the_warm_up(tmp_path, monkeypatch,
                                                                  taichi_release_backend):
    """The thread worker has the frontend wait for the first keyframe's warm-up, as an inline run does:
    running ahead, it grew the coarse grid beneath the warm-up (the quick start's colours 0.7-1.2 dB worse)."""
    import taichi_remix as tr
    from taichi_remix.mapping.mapper import Mapper
    from taichi_remix.synth import generate

    step = Mapper.step

    def slow_step(self, current_frame=None):  # a frontend running ahead would overtake the warm-up
        time.sleep(0.05)
        return step(self, current_frame)

    monkeypatch.setattr(Mapper, "step", slow_step)
    seq = tr.open_sequence(generate(tmp_path / "seq", frames=4, width=64, height=48))
    small = [item for item in SMALL_SEARCH + SMALL_MAPPING if item != "--set"]
    cfg = tr.load_config("lite", "synthetic_exact", [*small, "mapping.warmup_iterations=8", "system.worker=thread"])
    recon = tr.Reconstruction(cfg, poses="gt")
    assert recon.threaded
    steps_when_tracked = []
    track_and_fuse = recon.frontend.track_and_fuse

    def recording(frame):
        mapper = recon.online_map.mapper
        steps_when_tracked.append(0 if mapper is None else mapper.steps)
        return track_and_fuse(frame)

    recon.frontend.track_and_fuse = recording
    assert recon.run(seq).finished
    assert steps_when_tracked == [0, 8, 8, 8]  # no mapping call between the warm-up and the final pass
