"""Tracking synthetic frames against a volume fused at the ground-truth poses of earlier frames."""

import numpy as np
import pytest

from taichi_remix.config_files import load_config
from taichi_remix.geometry import invert, so3_log
from taichi_remix.io.sequence import open_sequence
from taichi_remix.synth import generate

pytestmark = pytest.mark.usefixtures("taichi_backend")


def pose_error(a, b):
    delta = invert(a) @ b
    return float(np.linalg.norm(delta[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(delta[:3, :3]))))


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    return open_sequence(generate(tmp_path_factory.mktemp("seq") / "room", frames=12, width=160, height=120))


def test_tracking_recovers_the_next_pose_from_the_previous_one(sequence, tmp_path):
    from taichi_remix.tracking.tracker import Tracker
    from taichi_remix.volume.moving import MovingVolume

    cfg = load_config(config="synthetic", overrides=["tracking.pst_sizes=[1024, 512, 256]",
                                                      "tracking.templates_per_size=1",
                                                      "moving_volume.voxel_size=0.02"])
    volume = MovingVolume(cfg.moving_volume, sequence[0].gt_pose[:3, 3])
    tracker = Tracker(cfg.tracking, template_cache=tmp_path)
    frames = list(sequence)
    for f in frames[:6]:
        volume.integrate(f.depth, f.rgb, f.intrinsics, f.gt_pose)
    errors = []
    for prev, cur in zip(frames[5:], frames[6:]):
        start_t, start_r = pose_error(prev.gt_pose, cur.gt_pose)
        result = tracker.track(cur, volume, prev.gt_pose)
        t_err, r_err = pose_error(result.pose, cur.gt_pose)
        errors.append((start_t, start_r, t_err, r_err))
        assert result.ok and result.valid_points > 50
        volume.integrate(cur.depth, cur.rgb, cur.intrinsics, result.pose)
    errors = np.array(errors)
    print("start (cm, deg) -> tracked (cm, deg):", np.round(errors * [100, 1, 100, 1], 2).tolist())
    assert errors[:, 2].max() < 0.01 and errors[:, 3].max() < 0.5  # under 1 cm and half a degree
    assert errors[:, 2].mean() < 0.5 * errors[:, 0].mean()  # better than not moving at all


def test_the_search_stops_once_it_stops_gaining_without_losing_accuracy(sequence, tmp_path):
    from taichi_remix.tracking.tracker import Tracker
    from taichi_remix.volume.moving import MovingVolume

    frames = list(sequence)
    runs = {}
    for early in (False, True):
        cfg = load_config(config="synthetic", overrides=["tracking.pst_sizes=[1024, 512, 256]",
                                                          "tracking.templates_per_size=1",
                                                          "moving_volume.voxel_size=0.02",
                                                          f"tracking.early_stop={str(early).lower()}"])
        volume = MovingVolume(cfg.moving_volume, frames[0].gt_pose[:3, 3])
        for f in frames[:6]:
            volume.integrate(f.depth, f.rgb, f.intrinsics, f.gt_pose)
        tracker = Tracker(cfg.tracking, template_cache=tmp_path)
        rows = []
        for prev, cur in zip(frames[5:], frames[6:]):
            result = tracker.track(cur, volume, prev.gt_pose)
            rows.append((result.iterations, *pose_error(result.pose, cur.gt_pose)))
            volume.integrate(cur.depth, cur.rgb, cur.intrinsics, result.pose)
        runs[early] = np.array(rows)
    print("iterations, cm, deg (all iterations / early stop):", np.round(runs[False] * [1, 100, 1], 2).tolist(),
          np.round(runs[True] * [1, 100, 1], 2).tolist())
    assert (runs[False][:, 0] == cfg.tracking.iterations).all()
    assert runs[True][:, 0].mean() < 0.6 * cfg.tracking.iterations
    assert runs[True][:, 1].max() < 0.01 and runs[True][:, 2].max() < 0.5
    assert runs[True][:, 1].mean() < runs[False][:, 1].mean() + 0.001  # within a millimetre of the full search


def _one_frame_map(tmp_path, overrides: list[str] = ()):
    """One 320x240 room frame fused into a moving volume and the coarse grid at its true pose, and a
    tracker with small templates: (frame, volume, coarse grid, tracker)."""
    from taichi_remix.tracking.tracker import Tracker
    from taichi_remix.volume.coarse import CoarseGrid
    from taichi_remix.volume.moving import MovingVolume

    frame = open_sequence(generate(tmp_path / "room", frames=1, width=320, height=240))[0]
    cfg = load_config(config="synthetic", overrides=["tracking.pst_sizes=[3072, 1024, 512]", *overrides])
    volume = MovingVolume(cfg.moving_volume, frame.gt_pose[:3, 3])
    volume.integrate(frame.depth, frame.rgb, frame.intrinsics, frame.gt_pose)
    coarse = CoarseGrid(cfg.coarse)
    coarse.integrate(0, frame.depth, frame.rgb, frame.intrinsics, frame.gt_pose)
    return frame, volume, coarse, Tracker(cfg.tracking, template_cache=tmp_path)


def test_a_5cm_5deg_offset_is_recovered_within_5mm_and_half_a_degree(tmp_path):
    from taichi_remix.geometry import so3_exp

    frame, volume, coarse, tracker = _one_frame_map(tmp_path)
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(4):
        shift, axis = rng.normal(size=3), rng.normal(size=3)
        start = frame.gt_pose.copy()  # rotate about the camera centre, then shift it
        start[:3, :3] = so3_exp(axis * np.radians(5) / np.linalg.norm(axis)) @ start[:3, :3]
        start[:3, 3] += 0.05 * shift / np.linalg.norm(shift)
        assert pose_error(start, frame.gt_pose)[0] == pytest.approx(0.05)
        result = tracker.track(frame, volume, start, coarse=coarse.volume)
        assert result.ok
        errors.append(pose_error(result.pose, frame.gt_pose))
    errors = np.array(errors)
    print("recovered (mm, deg):", np.round(errors * [1000, 1], 2).tolist())
    assert errors[:, 0].max() < 0.005 and errors[:, 1].max() < 0.5


@pytest.mark.parametrize("settled_level", [0.1, 0.0])
def test_a_bad_start_whose_result_settles_at_the_noise_floor_skips_the_coarse_stage(tmp_path, monkeypatch,
                                                                                    settled_level):
    """Fast motion leaves the start above the coarse stage's level while the fine search finds the surface
    (the noise-free deep hall: 51 of 120 frames, the coarse stage finding the same poses); with
    ``settled_level`` 0 every bad start searches the coarse grid too."""
    from taichi_remix.tracking.points import FramePoints
    from taichi_remix.tracking.tracker import Check, Tracker

    frame, volume, coarse, tracker = _one_frame_map(tmp_path, [f"tracking.settled_level={settled_level}"])
    cfg = tracker.cfg
    assert tracker.track(frame, volume, frame.gt_pose, coarse=coarse.volume).ok  # the noise floor
    start = frame.gt_pose.copy()
    start[:3, 3] += start[:3, :3] @ np.array([0.0, 0.0, 0.02])  # 2 cm along the view
    points = FramePoints(frame.depth, frame.intrinsics, tracker.point_filter)
    check = Check(points.sample(cfg.check_stride, 0), tracker.point_filter)
    assert check.fitness(volume, start)[0] > tracker.threshold(cfg.coarse_stage_level)  # a bad start
    coarse_searches = []
    search = Tracker._search

    def spy(self, *args, interpolate=False, **kwargs):
        coarse_searches.extend([1] if interpolate else [])
        return search(self, *args, interpolate=interpolate, **kwargs)

    monkeypatch.setattr(Tracker, "_search", spy)
    result = tracker.track(frame, volume, start, coarse=coarse.volume)
    assert result.ok and pose_error(result.pose, frame.gt_pose)[0] < 0.002
    assert result.fitness <= tracker.threshold(0.1)
    assert bool(coarse_searches) == (settled_level == 0)


def test_a_frame_without_depth_is_flagged(sequence, tmp_path):
    from taichi_remix.io.frame import Frame
    from taichi_remix.tracking.tracker import Tracker
    from taichi_remix.volume.moving import MovingVolume

    cfg = load_config(config="synthetic", overrides=["tracking.pst_sizes=[256]", "tracking.pixel_strides=[8]",
                                                      "tracking.templates_per_size=1"])
    f0 = sequence[0]
    volume = MovingVolume(cfg.moving_volume, f0.gt_pose[:3, 3])
    volume.integrate(f0.depth, f0.rgb, f0.intrinsics, f0.gt_pose)
    blank = Frame(1, f0.timestamp, f0.rgb, np.zeros_like(f0.depth), f0.intrinsics, None)
    result = Tracker(cfg.tracking, template_cache=tmp_path).track(blank, volume, f0.gt_pose)
    assert not result.ok and result.valid_points == 0
    np.testing.assert_allclose(result.pose, f0.gt_pose)


def test_a_tracked_frame_is_turned_to_grey_once_and_remembered_as_from_scratch(sequence, tmp_path, monkeypatch):
    from taichi_remix.tracking import photometric, tracker as tracker_module
    from taichi_remix.tracking.tracker import Tracker
    from taichi_remix.volume.moving import MovingVolume

    cfg = load_config(config="synthetic", overrides=["tracking.pst_sizes=[1024, 512, 256]",
                                                      "tracking.templates_per_size=1",
                                                      "moving_volume.voxel_size=0.02"])
    assert cfg.tracking.photometric_weight > 0
    frames = list(sequence)
    volume = MovingVolume(cfg.moving_volume, frames[0].gt_pose[:3, 3])
    volume.integrate(frames[0].depth, frames[0].rgb, frames[0].intrinsics, frames[0].gt_pose)
    tracker = Tracker(cfg.tracking, template_cache=tmp_path)
    tracker.remember(frames[0], frames[0].gt_pose)
    calls = []
    real_grey = photometric.grey

    def counted(rgb, *args):
        calls.append(rgb)
        return real_grey(rgb, *args)

    monkeypatch.setattr(tracker_module, "grey", counted)
    monkeypatch.setattr(photometric, "grey", counted)
    result = tracker.track(frames[1], volume, frames[0].gt_pose)
    tracker.remember(frames[1], result.pose)
    assert len(calls) == 1  # track() read it; remember() took that image
    tracker.remember(frames[2], frames[2].gt_pose)  # a frame track() did not read: computed afresh
    assert len(calls) == 2
    monkeypatch.undo()
    reused = Tracker(cfg.tracking, template_cache=tmp_path)
    reused.remember(frames[0], frames[0].gt_pose)
    reused.track(frames[1], volume, frames[0].gt_pose)
    reused.remember(frames[1], result.pose)
    scratch = photometric.PhotometricReference(frames[1].rgb, frames[1].depth, frames[1].intrinsics, result.pose)
    assert np.array_equal(reused.reference.channels, scratch.channels)
    assert scratch.channels.dtype == np.float32 and scratch.channels.shape == (120, 160, 3)


def test_the_gpu_schedule_launches_a_fixed_set_reads_the_search_once_and_finds_the_same_pose(tmp_path,
                                                                                             monkeypatch):
    """On a GPU an iteration is one launch and the search never reads its state before the end (launches
    after convergence do nothing); run that way on the CPU it must find the same pose."""
    from taichi_remix.tracking import search as search_module

    frame, volume, _, tracker = _one_frame_map(tmp_path)
    start = frame.gt_pose.copy()
    start[:3, 3] += start[:3, :3] @ np.array([0.01, -0.005, 0.008])
    expected = tracker.track(frame, volume, start)
    assert expected.iterations < tracker.cfg.iterations  # converged early: later launches must do nothing

    launches, reads = [], []
    for name in ("_reference", "_score_chunk", "_advance", "_iteration"):
        kernel = getattr(search_module, name)
        counted = (lambda *a, _k=kernel, _n=name: (launches.append(_n), _k(*a))[1])
        monkeypatch.setattr(search_module, name, counted)
    read = search_module.Search.read
    monkeypatch.setattr(search_module.Search, "read", lambda self: (reads.append(1), read(self))[1])
    tracker.buffers.in_place = False
    result = tracker.track(frame, volume, start)
    np.testing.assert_allclose(result.pose, expected.pose, atol=1e-12)
    np.testing.assert_allclose(result.search_size, expected.search_size, atol=1e-12)
    assert result.iterations == expected.iterations
    assert len(reads) == 1  # one search (the fine one), read once at its end
    assert launches == ["_iteration"] * tracker.cfg.iterations  # one launch an iteration


def test_a_checkpointed_tracker_holds_no_device_buffers_and_tracks_the_same_after_loading(tmp_path):
    """The search's buffers are rebuilt on the loading run's device; a tracker saved before the search ran
    on the device (its templates in the file, no cache folder) loads too."""
    from taichi_remix.checkpoint_file import packed, unpacked
    from taichi_remix.tracking.tracker import Tracker

    frame, volume, _, tracker = _one_frame_map(tmp_path)
    start = frame.gt_pose.copy()
    start[:3, 3] += start[:3, :3] @ np.array([0.01, -0.005, 0.008])
    saved = packed(tracker)
    assert "buffers" not in tracker.__getstate__()
    loaded = unpacked(saved, tmp_path / "state.pt")
    assert loaded.buffers is not tracker.buffers
    again = loaded.track(frame, volume, start).pose
    np.testing.assert_allclose(again, tracker.track(frame, volume, start).pose, atol=1e-12)
    earlier = {k: v for k, v in tracker.__getstate__().items() if k != "template_cache"}
    earlier["templates"] = {n: [t.cpu().numpy() for t in ts] for n, ts in tracker.buffers.templates.items()}
    old = Tracker.__new__(Tracker)
    old.__setstate__(earlier)
    assert not hasattr(old, "templates") and set(old.buffers.templates) == set(tracker.cfg.pst_sizes)
