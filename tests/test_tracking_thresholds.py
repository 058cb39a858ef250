"""Flag and coarse-stage thresholds that follow the noise floor; far depth; a volume that is full."""

import numpy as np
import pytest

from scenes import SMALL, colour_image, plane_depth
from taichi_remix.config_files import load_config
from taichi_remix.io.frame import Frame

pytestmark = pytest.mark.usefixtures("taichi_backend")


def test_thresholds_follow_the_running_noise_floor(tmp_path):
    from taichi_remix.tracking.tracker import Tracker

    cfg = load_config(overrides=["tracking.pst_sizes=[16, 8, 4]", "tracking.templates_per_size=1",
                                 "tracking.noise_floor_frames=5"])
    tracker = Tracker(cfg.tracking, template_cache=tmp_path)
    assert tracker.threshold(0.5) == pytest.approx(0.65)  # no frame tracked yet: the assumed floor 0.3
    for fit in (0.9, 0.56, 0.55, 0.57, 0.56, 0.58):  # a deep noisy room; the oldest value has left
        tracker.record_fitness(fit)
    assert len(tracker.recent_fitness) == 5
    assert tracker.noise_floor() == pytest.approx(0.56)
    assert tracker.threshold(0.5) == pytest.approx(0.78)  # halfway from the floor to a misfit
    for _ in range(5):
        tracker.record_fitness(0.04)  # clean depth: about the old fixed 0.5
    assert tracker.threshold(0.5) == pytest.approx(0.52)


def test_a_noisy_frame_at_its_true_pose_is_not_flagged(tmp_path):
    from taichi_remix.tracking.tracker import Tracker
    from taichi_remix.volume.moving import MovingVolume

    cfg = load_config(overrides=["tracking.pst_sizes=[64, 32, 16]", "tracking.templates_per_size=1"])
    rng = np.random.default_rng(0)
    pose = np.eye(4)
    wall = plane_depth(SMALL, pose, [0, 0, 1], 3.3)
    volume = MovingVolume(cfg.moving_volume, np.array([0.0, 0.0, 2.0]))  # the window reaches the wall
    tracker = Tracker(cfg.tracking, template_cache=tmp_path)
    fits = []
    for k in range(12):  # Kinect v1 noise at 3.3 m is 1.7 cm, over half the 3 cm truncation
        depth = (wall + rng.normal(0, 0.0012 + 0.0019 * (3.3 - 0.4) ** 2, wall.shape)).astype(np.float32)
        frame = Frame(k, float(k), colour_image(SMALL, k), depth, SMALL)
        if k:
            result = tracker.track(frame, volume, pose)
            fits.append(result.fitness)
            assert result.ok, f"frame {k} flagged at fitness {result.fitness:.2f}"
        volume.integrate(depth, frame.rgb, SMALL, pose)
    assert max(fits) > 0.45  # noise alone scores near the old fixed threshold of 0.5


def test_depth_outside_the_sensor_range_is_missing_and_counted():
    depth = np.full((4, 5), 2.0, np.float32)
    depth[0, :2] = 35.0
    depth[1, 0] = 0.05  # nearer than any sensor measures
    frame = Frame(0, 0.0, np.zeros((4, 5, 3), np.uint8), depth, SMALL)
    cut, dropped = frame.within_range(0.1, 10.0)
    assert dropped == 3 and cut.depth.dtype == np.float32
    assert (cut.depth[0, :2] == 0).all() and cut.depth[1, 0] == 0 and (cut.depth > 0).sum() == depth.size - 3
    assert frame.within_range(0.0, 10.0)[1] == 2 and frame.within_range(0.1, 0.0)[1] == 1  # each bound alone
    for no_cut in ((0.0, 0.0), (0.01, 40.0)):
        same, n = frame.within_range(*no_cut)
        assert same is frame and n == 0
    assert (frame.depth[0, :2] == 35.0).all()  # the input is not changed


def test_a_full_volume_stops_with_a_message_instead_of_crashing():
    from taichi_remix.volume.sparse import SparseVolume, VolumeFull

    vol = SparseVolume(0.02, 0.06, extent=(20.0,) * 3, with_color=True)
    assert vol.capacity == int(0.5 * (2 << 30) / (512 * 24))
    depth = plane_depth(SMALL, np.eye(4), [0, 0, 1], 1.0)
    vol.capacity = 3
    with pytest.raises(VolumeFull, match="Taichi crashes past 2 GiB"):
        vol.integrate(depth, colour_image(SMALL), SMALL, np.eye(4))
