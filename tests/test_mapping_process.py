"""The mapping process: frames in order within the lead bound, keyframes and BA's poses mirrored between the
two pose stores, failures and a dead child surface in the frontend, and a real run ends with the child's map."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from small_runs import SMALL_MAPPING, SMALL_SEARCH

from taichi_remix.errors import UserError
from taichi_remix.geometry import make_pose
from taichi_remix.mapping.online import Activity
from taichi_remix.mapping_process import MappingProcess, load_map
from taichi_remix.pose_store import PoseStore


class Coarse:
    """Records the keyframes integrated into it."""

    def __init__(self):
        self.integrated: list[tuple[int, np.ndarray]] = []

    def integrate(self, index, depth, rgb, intrinsics, pose):
        self.integrated.append((index, pose))


class StandInMap:
    """What the child needs of an OnlineMap. Every 4th frame takes 50 ms; frame 0 may warm up for
    ``warm_up`` steps of 0.1 s; ``fail_at`` raises there (a frame index, or ``finish``); ``correct_at``
    moves keyframe 0 there as BA would; ``background``: background steps of 10 ms (the scheduling
    policy each ran at, whether a job was running; none once the final pass started)."""

    def __init__(self, warm_up: int = 0, fail_at: int | str | None = None, correct_at: int | None = None,
                 corrected: np.ndarray | None = None, background: bool = False):
        self.cfg = SimpleNamespace(mapping=SimpleNamespace(background_steps=background))
        self.poses, self.coarse = PoseStore(5), Coarse()
        self.history, self.busy_s, self.activity, self.frontend_idle = [], 0.0, None, False
        self.warm_up, self.fail_at, self.correct_at, self.corrected = warm_up, fail_at, correct_at, corrected
        self.seen: list[int] = []
        self.idle_seen: list[bool] = []
        self.finished_steps = 0
        self.mapper, self.finishing, self.in_job = object(), False, False
        self.background: list[tuple[int, bool]] = []

    def background_step(self):
        if self.finishing:  # as OnlineMap.background_step: no step once the final pass began
            return False
        self.background.append((os.sched_getscheduler(0), self.in_job))
        self.history.append(("background", 10.0, {"total": -1.0}))
        time.sleep(0.01)
        return True

    def on_frame(self, frame, map_pose, keyframe, tracked=None):
        self.in_job = True
        try:
            return self._on_frame(frame)
        finally:
            self.in_job = False

    def _on_frame(self, frame):
        if frame.index == self.fail_at:
            raise UserError("the map broke", path="frame 5")
        steps = self.warm_up if frame.index == 0 else 0
        for k in range(steps):
            self.activity = Activity("warm-up", k, steps)
            self.idle_seen.append(bool(self.frontend_idle))
            time.sleep(0.1)
        self.activity = None
        if frame.index % 4 == 0:
            time.sleep(0.05)
        if frame.index == self.correct_at:
            self.poses.correct({0: self.corrected}, len(self.poses))
        self.seen.append(frame.index)
        self.history.append(("map", 1.0, {"total": float(frame.index)}))
        self.busy_s += 0.01
        return {"total": float(frame.index)}

    def finish(self, on_step, should_stop):
        self.finishing = True
        if self.fail_at == "finish":
            raise UserError("the final pass broke")
        for i in range(3):
            on_step(Activity("final pass", i, 3))
            self.finished_steps += 1
            time.sleep(0.05)


def _frame(i):
    return SimpleNamespace(index=i, depth=None, rgb=None, intrinsics=None)


def _worker(online_map, max_lead):
    return MappingProcess(online_map, PoseStore(5), max_lead)


def test_the_child_maps_every_frame_in_order_within_the_bound_and_its_map_comes_back(taichi_backend):
    worker = _worker(StandInMap(), max_lead=3)
    leads, losses = [], []
    for i in range(24):
        losses.append(worker.submit(_frame(i), np.eye(4), None, np.eye(4)))
        leads.append(i - worker.pending[0] + 1 if worker.pending else 0)
    heard = []
    final = load_map(worker.finish(heard.append))
    worker.close()
    assert final.seen == list(range(24)) and final.finished_steps == 3
    assert max(leads) <= 3 and max(leads) >= 2  # it ran ahead, within the bound
    assert len(worker.mirror.history) == 24 and worker.mirror.busy_s == pytest.approx(0.24)  # kept current
    assert [d["total"] for d in losses if d][-1] >= 20.0  # losses reach the frontend
    assert "final pass 2/3" in [str(a) for a in heard]
    assert not worker.process.is_alive()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="no idle CPU priority on this system")
def test_between_frames_the_child_runs_background_steps_at_idle_priority_and_never_beside_a_job(taichi_backend):
    worker = _worker(StandInMap(background=True), max_lead=30)
    for i in range(8):
        worker.submit(_frame(i), np.eye(4), None, np.eye(4))
        if i == 0:
            worker.drain()  # the child has started
        time.sleep(0.1)  # the frontend's frame: the child has nothing to do
    final = load_map(worker.finish())
    worker.close()
    assert final.seen == list(range(8)) and final.finished_steps == 3
    assert len(final.background) >= 20  # about 8 x 0.1 s of 10 ms steps
    assert all(policy == os.SCHED_IDLE for policy, _ in final.background)
    assert not any(in_job for _, in_job in final.background)
    kinds = [kind for kind, _, _ in worker.mirror.history]
    assert kinds.count("map") == 8 and kinds.count("background") >= 15  # reported with the frames


def test_without_background_steps_the_child_only_maps_the_frames(taichi_backend):
    worker = _worker(StandInMap(background=False), max_lead=30)
    for i in range(4):
        worker.submit(_frame(i), np.eye(4), None, np.eye(4))
        if i == 0:
            worker.drain()
        time.sleep(0.1)
    final = load_map(worker.finish())
    worker.close()
    assert final.seen == list(range(4)) and final.background == []


def test_keyframes_are_mirrored_in_the_child_and_bundle_adjustments_poses_come_back(taichi_backend):
    tracked, map_pose, corrected = make_pose(np.eye(3), [0.1, 0, 0]), make_pose(np.eye(3), [0.2, 0, 0]), \
        make_pose(np.eye(3), [0.3, 0, 0])
    parent_store = PoseStore(5)
    worker = MappingProcess(StandInMap(correct_at=7, corrected=corrected), parent_store, max_lead=30)
    for i in range(10):
        keyframe = parent_store.add(i, tracked, pose=map_pose) if i % 5 == 0 else None
        worker.submit(_frame(i), map_pose, keyframe, tracked)
    final = load_map(worker.finish())
    worker.close()
    assert [i for i, _ in final.coarse.integrated] == [0, 5]  # fused in the child's coarse grid too
    np.testing.assert_allclose(final.coarse.integrated[0][1], map_pose)
    np.testing.assert_allclose(final.poses.keyframes[1].tracked, tracked)
    np.testing.assert_allclose(parent_store.pose(0), corrected)  # BA's pose reached the frontend's store
    np.testing.assert_allclose(parent_store.pose(1), map_pose)
    np.testing.assert_allclose(parent_store.correction, final.poses.correction)


def test_a_failure_in_the_child_is_raised_in_the_frontend_as_it_was(taichi_backend):
    worker = _worker(StandInMap(fail_at=5), max_lead=2)
    with pytest.raises(UserError, match="frame 5: the map broke"):
        for i in range(20):
            worker.submit(_frame(i), np.eye(4), None, np.eye(4))
        worker.drain()
    with pytest.raises(UserError):  # and again when closed
        worker.close()
    assert not worker.process.is_alive()
    worker = _worker(StandInMap(fail_at="finish"), max_lead=2)
    worker.submit(_frame(0), np.eye(4), None, np.eye(4))
    with pytest.raises(UserError, match="the final pass broke"):  # a request's failure too
        worker.finish()
    worker._end()


def test_a_child_that_dies_is_reported_not_waited_for(taichi_backend):
    worker = _worker(StandInMap(warm_up=100), max_lead=2)
    worker.submit(_frame(0), np.eye(4), None, np.eye(4))
    time.sleep(1.0)
    os.kill(worker.process.pid, signal.SIGKILL)
    t0 = time.perf_counter()
    with pytest.raises(UserError, match="mapping process ended unexpectedly .killed by SIGKILL"):
        worker.drain()
    assert time.perf_counter() - t0 < 5.0
    worker._end()


def test_a_child_whose_parent_is_killed_exits(tmp_path):
    parent = subprocess.Popen([sys.executable, "-c", f"""
import sys, time
sys.path.insert(0, {str(Path(__file__).parent)!r})
import numpy as np
from test_mapping_process import StandInMap, _frame, _worker
from taichi_remix.backend import init_backend
init_backend("cpu", threads=1)
worker = _worker(StandInMap(warm_up=1000), max_lead=2)
worker.submit(_frame(0), np.eye(4), None, np.eye(4))
print(worker.process.pid, flush=True)
time.sleep(600)
"""], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _alive(child):
        time.sleep(0.1)
    assert not _alive(child)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie has exited
        return f.read().split(")")[-1].split()[0] != "Z"


def test_the_frontend_runs_ahead_through_the_warm_up_and_hears_what_mapping_does(taichi_backend):
    worker = _worker(StandInMap(warm_up=12), max_lead=10)
    t0 = time.perf_counter()
    for i in range(4):
        worker.submit(_frame(i), np.eye(4), None, np.eye(4))
    submitted = time.perf_counter() - t0
    while worker.activity is None:  # the child starts, then warms up while the frontend tracks
        time.sleep(0.05)
    time.sleep(0.3)
    heard = []
    worker.drain(heard.append)
    final = load_map(worker.finish())
    worker.close()
    assert submitted < 0.5  # a 1.2 s warm-up did not hold the frontend back
    said = [str(a) for a in heard if a is not None]
    assert said and all(s.startswith("warm-up ") and s.endswith("/12") for s in said)
    assert heard[-1] is None
    assert any(final.idle_seen) and not final.idle_seen[0]  # every thread only once the frontend waited


def test_a_run_with_the_mapping_process_checkpoints_and_ends_with_the_childs_map(tmp_path, taichi_release_backend):
    import taichi_remix as tr
    from taichi_remix.profiling import PROFILE
    from taichi_remix.slam import Reconstruction
    from taichi_remix.synth import generate

    seq = tr.open_sequence(generate(tmp_path / "seq", frames=12, width=64, height=48))
    small = [item for item in SMALL_SEARCH + SMALL_MAPPING if item != "--set"]
    cfg = tr.load_config("lite", "synthetic_exact", [*small, "system.checkpoint_every=1", "mapping.map_every=5"])
    assert cfg.system.worker == "process"
    recon = tr.Reconstruction(cfg, poses="gt")
    PROFILE.reset()
    checkpoint = tmp_path / "state.pt"
    assert recon.run(seq, checkpoint=checkpoint).finished
    online_map = recon.online_map
    assert online_map.field is not None and online_map.final_steps_done == 3
    assert recon.pose_store is online_map.poses is recon.frontend.pose_store and len(online_map.poses) == 3
    assert recon.frontend.fusion.coarse is online_map.coarse
    assert online_map.steps("map") == 6 + 2 * 2 and online_map.steps("final") == 3
    assert PROFILE.calls["final pass"] == 3 and PROFILE.calls["warm-up"] == 6  # the child's profile joined
    assert recon.mesh_source == "mixed" and len(recon.mesh().faces) > 100
    restored = Reconstruction.restore(checkpoint)  # written at frame 10, from the child's map
    assert restored.next_frame == 10 and len(restored.online_map.poses) == 2
    assert restored.online_map.steps("map") == 6 + 2 and restored.online_map.field is not None
    assert restored.pose_store is restored.online_map.poses


def test_a_run_stopped_by_a_failure_of_its_own_keeps_the_childs_map_for_its_checkpoint(tmp_path,
                                                                                      taichi_release_backend):
    import taichi_remix as tr
    from taichi_remix.synth import generate

    seq = tr.open_sequence(generate(tmp_path / "seq", frames=8, width=64, height=48))
    small = [item for item in SMALL_SEARCH + SMALL_MAPPING if item != "--set"]
    recon = tr.Reconstruction(tr.load_config("lite", "synthetic_exact", small), poses="gt")

    def frames():
        for i in range(6):
            yield seq[i]
        raise UserError("not a readable image", path="depth/6.png")  # the frontend's failure, not mapping's

    with pytest.raises(UserError, match="not a readable image"):
        recon.run(frames())
    assert recon._worker is None and recon.online_map.field is not None  # the child's trained map came back
    assert recon.online_map.steps("map") == 6 and recon.pose_store is recon.online_map.poses
    checkpoint = recon.checkpoint(tmp_path / "state.pt")  # written here now, with that map
    restored = tr.Reconstruction.restore(checkpoint)
    assert restored.next_frame == 6 and restored.online_map.steps("map") == 6
    assert restored.online_map.field is not None and len(restored.online_map.poses) == 2


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="no idle CPU priority on this system")
def test_background_steps_of_a_real_run_shorten_its_final_pass_down_to_the_floor(tmp_path, taichi_release_backend):
    import taichi_remix as tr
    from taichi_remix.synth import generate

    seq = tr.open_sequence(generate(tmp_path / "seq", frames=8, width=64, height=48))
    small = [item for item in SMALL_SEARCH + SMALL_MAPPING if item != "--set"]
    cfg = tr.load_config("lite", "synthetic_exact", [*small, "mapping.final_iterations=40",
                                                     "mapping.final_min_iterations=4"])
    recon = tr.Reconstruction(cfg, poses="gt")

    def slow_frontend(report):  # leaves the child idle
        if report.frame.index == 0:
            recon._worker.drain()  # the child has started and warmed up
        time.sleep(0.4)

    assert recon.run(seq, progress=slow_frontend).finished
    online_map = recon.online_map
    background = online_map.steps("background")
    assert background >= 5
    assert online_map.final_steps_done == online_map.steps("final") == max(4, 40 - background)
    kinds = [kind for kind, _, _ in online_map.history]
    assert "background" not in kinds[kinds.index("final"):]  # none once the final pass began
    assert all(np.isfinite(terms["total"]) for kind, _, terms in online_map.history if kind == "background")


def test_a_run_whose_mapping_process_dies_stops_with_one_line_and_keeps_its_last_checkpoint(tmp_path,
                                                                                           taichi_release_backend):
    import taichi_remix as tr

    from taichi_remix.synth import generate

    seq = tr.open_sequence(generate(tmp_path / "seq", frames=12, width=64, height=48))
    small = [item for item in SMALL_SEARCH + SMALL_MAPPING if item != "--set"]
    recon = tr.Reconstruction(tr.load_config("lite", "synthetic_exact", small), poses="gt")
    checkpoint = tmp_path / "state.pt"

    def frames():
        for i in range(len(seq)):
            if i == 6:
                recon.checkpoint(checkpoint)
                os.kill(recon._worker.process.pid, signal.SIGKILL)
            yield seq[i]

    with pytest.raises(UserError, match="mapping process ended unexpectedly"):
        recon.run(frames())
    saved = checkpoint.read_bytes()
    with pytest.raises(UserError, match="previous checkpoint is kept"):
        recon.checkpoint(checkpoint)
    assert checkpoint.read_bytes() == saved
    assert tr.Reconstruction.restore(checkpoint).next_frame == 6
