"""Which pixels a frame is tracked by: the depth cut-off, depth edges, grazing surfaces."""

import numpy as np

from scenes import SMALL, plane_depth
from taichi_remix.geometry import make_pose, so3_exp
from taichi_remix.tracking.points import FramePoints, PointFilter, trackable


def test_every_valid_pixel_is_kept_without_filters():
    depth = plane_depth(SMALL, np.eye(4), [0, 0, 1], 2.0)
    depth[:5] = 0.0
    np.testing.assert_array_equal(trackable(depth, SMALL, PointFilter()), depth > 0)


def test_the_depth_cut_off_drops_far_pixels():
    depth = plane_depth(SMALL, np.eye(4), [0, 0, 1], 2.0)
    depth[:, : SMALL.width // 2] = 30.0  # a RealSense-like outlier field at 30 m
    mask = trackable(depth, SMALL, PointFilter(max_depth=5.0))
    assert not mask[:, : SMALL.width // 2].any() and mask[:, SMALL.width // 2:].all()


def test_pixels_on_a_depth_edge_are_dropped():
    depth = plane_depth(SMALL, np.eye(4), [0, 0, 1], 3.0)
    depth[:, : SMALL.width // 2] = 1.0  # a step from 1 m to 3 m in the middle column
    mask = trackable(depth, SMALL, PointFilter(edge_jump=0.05, normal_step=2))
    step = max(1, round(2 * SMALL.width / 640))
    edge = slice(SMALL.width // 2 - step, SMALL.width // 2 + step)
    assert not mask[:, edge].any()
    # Border pixels lack neighbours and count as edges too.
    assert mask[step:-step, step: SMALL.width // 2 - step].all()
    assert mask[step:-step, SMALL.width // 2 + step: -step].all()


def test_a_grazing_floor_is_dropped_and_a_facing_wall_kept():
    # Camera 1.4 m above a floor, looking 10 degrees down: the floor is seen at grazing angles.
    pose = make_pose(so3_exp(np.array([np.radians(-100.0), 0.0, 0.0])), np.array([0.0, 0.0, 1.4]))
    floor = plane_depth(SMALL, pose, [0, 0, 1], 0.0)
    wall = plane_depth(SMALL, np.eye(4), [0, 0, 1], 2.0)
    f = PointFilter(min_normal_cos=0.3)
    rays = np.linalg.norm(np.stack(np.meshgrid((np.arange(SMALL.width) - SMALL.cx) / SMALL.fx,
                                               (np.arange(SMALL.height) - SMALL.cy) / SMALL.fy), -1), axis=-1)
    assert (floor > 0).sum() > 1000
    kept = trackable(floor, SMALL, f)
    # Kept floor pixels see the floor at more than acos(0.3) from grazing; far rows are dropped.
    cos = 1.4 / (floor * np.sqrt(1 + rays**2) + 1e-12)  # |n . ray| = height / range for a horizontal floor
    interior = (floor > 0) & np.pad(np.ones((SMALL.height - 8, SMALL.width - 8), bool), 4)
    assert not (kept & interior & (cos < 0.25)).any()
    assert (kept & interior & (cos > 0.35)).sum() > 0.9 * (interior & (cos > 0.35)).sum()
    assert trackable(wall, SMALL, f)[4:-4, 4:-4].all()


def test_samples_are_the_points_of_the_trackable_pixels():
    depth = plane_depth(SMALL, np.eye(4), [0, 0, 1], 2.0)
    depth[::3] = 0.0
    points = FramePoints(depth, SMALL, PointFilter()).sample(8, 1)
    assert len(points) > 0
    np.testing.assert_allclose(points[:, 2], 2.0, atol=1e-5)
    step = max(1, round(8 * SMALL.width / 640))
    o = 1 % step
    assert len(points) == int((depth[o::step, o::step] > 0).sum())
