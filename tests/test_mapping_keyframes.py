"""The keyframe ray database (pixel share, growth, world transform of sampled rays) and the pose store it
reads its poses from (corrections, final poses)."""

import numpy as np
import pytest
import torch

from taichi_remix.geometry import Intrinsics, make_pose, so3_exp
from taichi_remix.mapping.keyframes import (KeyframeDatabase, concat, depth_window, sample_frame,
                                           unseen_pixels)
from taichi_remix.pose_store import PoseStore


INTR = Intrinsics(100.0, 100.0, 39.5, 29.5, 80, 60)


def frame(seed):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 3.0, (60, 80)).astype(np.float32)
    depth[:10] = 0  # missing depth is never kept
    rgb = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    return depth, rgb


def test_keeps_the_share_of_valid_pixels_and_grows():
    poses = PoseStore(5)
    db = KeyframeDatabase(poses, 0.05, seed=0)
    for k in range(30):  # past the initial capacity: storage doubles
        depth, rgb = frame(k)
        db.add(depth, rgb, INTR, poses.add(5 * k, np.eye(4)))
    with pytest.raises(ValueError, match="keyframe 3 added after 30"):
        db.add(depth, rgb, INTR, 3)
    assert len(db) == 30 and db.size == 30 * round(0.05 * 50 * 80)
    dirs, d, _ = db.rays_of(3)
    assert dirs.shape == (200, 3) and bool((d > 0).all()) and bool((dirs[:, 2] == 1).all())
    assert db.frame_index[3] == 15


def test_sampled_rays_are_world_rays_that_hit_the_observed_points():
    store = PoseStore(1)
    db = KeyframeDatabase(store, 0.05, seed=1)
    poses = [make_pose(so3_exp(np.array([0.1 * k, -0.2, 0.3])), np.array([k, 2.0, -1.0])) for k in range(3)]
    frames = [frame(k) for k in range(3)]
    for k, ((depth, rgb), pose) in enumerate(zip(frames, poses)):
        db.add(depth, rgb, INTR, store.add(k, pose))
    batch = db.sample(500, torch.Generator().manual_seed(0))
    assert batch.origins.shape == (500, 3) and batch.directions.shape == (500, 3)
    assert batch.depth.shape == (500,) and batch.rgb.shape == (500, 3) and batch.keyframe.shape == (500,)
    assert set(batch.keyframe.tolist()) == {0, 1, 2}
    assert float(batch.rgb.min()) >= 0 and float(batch.rgb.max()) <= 1
    for k in range(3):
        m = batch.keyframe == k
        T = poses[k]
        np.testing.assert_allclose(batch.origins[m].numpy(), np.broadcast_to(T[:3, 3], (int(m.sum()), 3)), atol=1e-5)
        # back to the camera frame: direction (x, y, 1) of a pixel, the point at the stored depth
        p_world = (batch.origins[m] + batch.directions[m] * batch.depth[m, None]).double().numpy()
        p_cam = (p_world - T[:3, 3]) @ T[:3, :3]
        np.testing.assert_allclose(p_cam[:, 2], batch.depth[m].numpy(), rtol=1e-5)
        u = np.round(p_cam[:, 0] / p_cam[:, 2] * INTR.fx + INTR.cx).astype(int)
        v = np.round(p_cam[:, 1] / p_cam[:, 2] * INTR.fy + INTR.cy).astype(int)
        np.testing.assert_allclose(frames[k][0][v, u], batch.depth[m].numpy(), rtol=1e-6)
        np.testing.assert_allclose(frames[k][1][v, u] / 255.0, batch.rgb[m].numpy(), atol=1e-6)
    # bundle adjustment moves a keyframe: its rays follow
    store.correct({1: np.eye(4)}, 3)
    moved = db.sample(500, torch.Generator().manual_seed(0))
    m = moved.keyframe == 1
    assert torch.allclose(moved.origins[m], torch.zeros(int(m.sum()), 3))


def test_current_frame_rays_concatenate():
    depth, rgb = frame(7)
    poses = PoseStore(1)
    db = KeyframeDatabase(poses, 0.05)
    db.add(depth, rgb, INTR, poses.add(0, np.eye(4)))
    cur = sample_frame(depth, rgb, INTR, np.eye(4), 64, np.random.default_rng(0))
    both = concat(db.sample(128), cur)
    assert both.origins.shape == (192, 3) and bool((both.keyframe[128:] == -1).all())
    assert bool((both.depth > 0).all())


def test_the_pose_store_carries_later_keyframes_and_frames_by_the_latest_correction():
    rng = np.random.default_rng(3)
    pose = lambda: make_pose(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 1.0, 3))  # noqa: E731
    store = PoseStore(5)
    assert [i for i in range(12) if store.is_keyframe(i)] == [0, 5, 10]
    tracked = {i: pose() for i in (0, 3, 5, 7, 10, 12)}
    assert store.add(0, tracked[0]) == 0 and store.add(5, tracked[5]) == 1
    np.testing.assert_allclose(store.pose(1), tracked[5])  # no correction yet: as tracked
    corrected = pose()
    version = store.version
    store.correct({1: corrected}, seen=2)  # bundle adjustment moved keyframe 1, the latest it saw
    assert store.version > version
    correction = corrected @ np.linalg.inv(tracked[5])
    np.testing.assert_allclose(store.correction, correction, atol=1e-12)
    assert store.add(10, tracked[10]) == 2
    np.testing.assert_allclose(store.pose(2), correction @ tracked[10], atol=1e-12)  # joins the corrected map
    frames = [0, 3, 5, 7, 10, 12]
    final = store.refined(np.array(frames), np.stack([tracked[i] for i in frames]))
    expected = [tracked[0], tracked[3], corrected, correction @ tracked[7], correction @ tracked[10],
                correction @ tracked[12]]
    np.testing.assert_allclose(final, np.stack(expected), atol=1e-9)
    assert store.frame_indices() == [0, 5, 10]


def test_an_attached_frame_adds_what_its_keyframe_did_not_see_and_moves_with_it():
    store = PoseStore(5)
    db = KeyframeDatabase(store, 0.5, seed=2)
    wall = np.full((60, 80), 2.0, np.float32)
    rgb = np.full((60, 80, 3), 128, np.uint8)
    key_pose = make_pose(so3_exp(np.array([0.0, 0.3, 0.0])), np.array([1.0, 0.0, 0.5]))
    db.add(wall, rgb, INTR, store.add(0, key_pose))
    # the next frame: 4 cm to the right, and a box 30 cm in front of the wall in its left third
    relative = make_pose(np.eye(3), np.array([0.04, 0.0, 0.0]))
    depth = wall.copy()
    depth[20:40, 5:25] = 1.7
    seen = depth_window(wall, 2)
    unseen = unseen_pixels(depth, INTR, relative, seen, INTR, tolerance=0.05)
    box = np.zeros((60, 80), bool)
    box[20:40, 5:25] = True
    v, u = np.divmod(unseen, 80)
    # the box, and the right edge's columns that leave the keyframe's image (4 cm at 2 m: 2 pixels)
    assert box[v, u].sum() == box.sum()
    assert set(u[~box[v, u]].tolist()) == {78, 79}
    assert len(unseen_pixels(wall, INTR, np.eye(4), seen, INTR, 0.05)) == 0  # the keyframe adds nothing new
    # depth noise is not new: the keyframe read 2.04 and 1.96 m in alternate columns, the frame 1.93 m where
    # it read 2.04 (11 cm off that pixel, within the truncation of its neighbour's reading)
    even = np.arange(80) % 2 == 0
    noisy = np.broadcast_to(np.where(even, 2.04, 1.96), (60, 80)).astype(np.float32)
    frame_depth = np.broadcast_to(np.where(even, 1.93, 2.0), (60, 80)).astype(np.float32)
    assert len(unseen_pixels(frame_depth, INTR, np.eye(4), depth_window(noisy, 2), INTR, 0.05)) == 0
    assert len(unseen_pixels(frame_depth, INTR, np.eye(4), depth_window(noisy, 0), INTR, 0.05)) == 60 * 40
    kept = db.attach(depth, rgb, INTR, relative, tolerance=0.05)
    assert kept == round(0.5 * len(unseen)) and db.attached == 1 and len(db) == 1
    assert db.size == round(0.5 * 60 * 80) + kept
    dirs, _, _ = db.rays_of(0)
    assert dirs.shape[0] == round(0.5 * 60 * 80)  # the keyframe's own rays only

    def attached_points():
        batch = db.sample(4000, torch.Generator().manual_seed(0))
        p = (batch.origins + batch.directions * batch.depth[:, None]).double().numpy()
        mine = ~np.isclose(batch.origins.double().numpy(), store.pose(0)[:3, 3], atol=1e-6).all(1)
        return p[mine], batch.depth[mine].numpy()

    frame_pose = key_pose @ relative
    p, d = attached_points()
    assert len(p) > 100 and bool(np.all(np.isclose(d, 1.7) | np.isclose(d, 2.0)))
    cam = (p - frame_pose[:3, 3]) @ frame_pose[:3, :3]  # back in the attached frame's camera
    np.testing.assert_allclose(cam[:, 2], d, atol=1e-4)
    # bundle adjustment moves the keyframe: the attached rays move with it, rigidly
    moved = make_pose(so3_exp(np.array([0.1, 0.0, -0.2])), np.array([0.0, 1.0, 0.0]))
    store.correct({0: moved}, 1)
    p2, d2 = attached_points()
    cam2 = (p2 - (moved @ relative)[:3, 3]) @ (moved @ relative)[:3, :3]
    np.testing.assert_allclose(cam2[:, 2], d2, atol=1e-4)
    u2 = np.round(cam2[:, 0] / cam2[:, 2] * INTR.fx + INTR.cx).astype(int)
    v2 = np.round(cam2[:, 1] / cam2[:, 2] * INTR.fy + INTR.cy).astype(int)
    np.testing.assert_allclose(depth[v2, u2], d2, atol=1e-6)
