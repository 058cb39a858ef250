"""The moving volume: bounded memory along a long trajectory, exact data in the kept overlap."""

import numpy as np
import pytest

from scenes import plane_depth
from taichi_remix.config import MovingVolumeConfig
from taichi_remix.geometry import Intrinsics, make_pose, so3_exp

pytestmark = pytest.mark.usefixtures("taichi_backend")

INTR = Intrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
LOOK_ALONG_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera z -> world +x


def corridor_depth(pose):
    """A corridor along x: walls y = +-1, floor z = 0, ceiling z = 2.5, seen up to 6 m."""
    depth = np.zeros((INTR.height, INTR.width), np.float32)
    for normal, offset in [([0, 1, 0], 1.0), ([0, 1, 0], -1.0), ([0, 0, 1], 0.0), ([0, 0, 1], 2.5)]:
        d = plane_depth(INTR, pose, normal, offset, max_depth=6.0)
        take = (d > 0) & ((depth == 0) | (d < depth))
        depth[take] = d[take]
    return depth


def corridor_pose(i, step):
    wobble = so3_exp(np.array([0.0, 0.08 * np.sin(i / 7), 0.0]))
    return make_pose(LOOK_ALONG_X @ wobble, [i * step, 0.3 * np.sin(i / 11), 1.2 + 0.1 * np.sin(i / 5)])


def fuse_corridor(frames, step, cfg):
    from taichi_remix.volume.moving import MovingVolume
    from taichi_remix.volume.sparse import SparseVolume

    rgb = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    moving = MovingVolume(cfg, corridor_pose(0, step)[:3, 3])
    static = SparseVolume(cfg.voxel_size, cfg.trunc_voxels * cfg.voxel_size, cfg.max_weight,
                          extent=(400.0, 400.0, 400.0), with_color=False)
    windows, blocks = [], []
    for i in range(frames):
        pose = corridor_pose(i, step)
        depth = corridor_depth(pose)
        moving.follow(pose[:3, 3])
        windows.append(moving.window_lo)
        moving.integrate(depth, rgb, INTR, pose)
        static.integrate(depth, rgb, INTR, pose)
        blocks.append(moving.memory().blocks)
    return moving, static, np.array(windows), np.array(blocks)


def test_memory_stays_bounded_along_a_long_trajectory():
    cfg = MovingVolumeConfig(size=(4.0, 4.0, 3.0), voxel_size=0.05, trunc_voxels=3, recentre_distance=0.5)
    moving, static, windows, blocks = fuse_corridor(300, 0.1, cfg)  # 30 m of corridor
    assert moving.moves >= 40
    window_blocks = int(np.prod(moving.window_blocks))
    assert blocks.max() <= window_blocks
    warm = blocks[: len(blocks) // 4].max()
    assert blocks[len(blocks) // 4:].max() <= 1.3 * warm  # no growth with trajectory length
    assert static.memory().blocks > 5 * blocks.max()  # what a static volume would have needed
    coords = moving.export_blocks().coords
    rel = coords - np.array(moving.window_lo)
    assert np.all((rel >= 0) & (rel < np.array(moving.window_blocks)))


def test_overlap_is_kept_exactly_across_moves():
    cfg = MovingVolumeConfig(size=(6.0, 6.0, 3.0), voxel_size=0.05, trunc_voxels=3, recentre_distance=0.3)
    moving, static, windows, _ = fuse_corridor(40, 0.05, cfg)  # 2 m: several moves, a 4 m overlap
    assert moving.moves >= 3
    lo = windows.max(axis=0)
    hi = windows.min(axis=0) + np.array(moving.window_blocks)
    assert hi[0] - lo[0] >= 8  # the window moved along x but kept most of itself
    a, b = moving.export_blocks(), static.export_blocks()
    inside = lambda c: np.all((c >= lo) & (c < hi), axis=1)  # noqa: E731
    rows = {tuple(c): i for i, c in enumerate(a.coords)}
    kept = np.flatnonzero(inside(b.coords))
    assert len(kept) > 100
    for j in kept:
        i = rows[tuple(b.coords[j])]
        np.testing.assert_array_equal(a.weight[i], b.weight[j])
        np.testing.assert_array_equal(a.tsdf[i], b.tsdf[j])


def test_nearest_codes_follow_the_tsdf_through_moves_and_a_checkpoint():
    import pickle

    import torch

    from taichi_remix.volume.layout import CODE_SCALE
    from taichi_remix.volume.query import nearest

    cfg = MovingVolumeConfig(size=(2.0, 2.0, 2.0), voxel_size=0.04, trunc_voxels=3.0, recentre_distance=0.3)
    moving, _, _, _ = fuse_corridor(40, 0.05, cfg)
    assert moving.moves > 0

    def check(volume):
        blocks = volume.export_blocks(raw=True)
        rng = np.random.default_rng(0)
        voxels = blocks.coords[rng.integers(len(blocks.coords), size=4000)] * 8 + rng.integers(8, size=(4000, 3))
        tsdf, valid = nearest(volume, torch.tensor(voxels * volume.voxel_size, dtype=torch.float32))
        row = {tuple(c): i for i, c in enumerate(blocks.coords)}
        ref = np.array([blocks.tsdf[(row[tuple(v // 8)], *(v % 8))] for v in voxels])
        observed = np.array([blocks.weight[(row[tuple(v // 8)], *(v % 8))] > 0 for v in voxels])
        assert observed.any() and not observed.all()
        np.testing.assert_array_equal(valid.numpy(), observed)
        np.testing.assert_allclose(tsdf.numpy()[observed], ref[observed], atol=0.5 / CODE_SCALE + 1e-6)

    check(moving)
    restored = pickle.loads(pickle.dumps(moving))
    check(restored)  # a restored volume rebuilds its codes
    def listed_as_allocated(volume):  # the block list (ray casts loop over it) holds each allocated block once
        listed = volume.listed_blocks()
        return np.array_equal(listed[np.lexsort(listed.T[::-1])], volume.export_blocks().coords)

    for volume in (moving, restored):  # the running block count follows allocations, moves and restores
        assert volume.allocated == volume.memory().blocks > 0
        assert listed_as_allocated(volume)
    depth, pose = corridor_depth(corridor_pose(41, 0.05)), corridor_pose(41, 0.05)
    for volume in (moving, restored):
        volume.integrate(depth, np.zeros((*depth.shape, 3), np.uint8), INTR, pose)
        assert volume.allocated == volume.memory().blocks
        assert listed_as_allocated(volume)
    moving.clear()
    assert len(moving.listed_blocks()) == 0


def test_codes_score_like_the_float_tsdf_and_clear_on_deintegration():
    from taichi_remix.geometry import backproject
    from taichi_remix.tracking.pst import build_template
    from taichi_remix.tracking.score import score_particles
    from taichi_remix.volume.layout import CODE_SCALE
    from taichi_remix.volume.sparse import SparseVolume

    rgb = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    plain, coded = (SparseVolume(0.04, 0.12, 40.0, extent=(50.0,) * 3, with_color=False, nearest_codes=c)
                    for c in (False, True))
    frames = [(corridor_depth(corridor_pose(i, 0.05)), corridor_pose(i, 0.05)) for i in range(6)]
    for depth, pose in frames:
        plain.integrate(depth, rgb, INTR, pose)
        coded.integrate(depth, rgb, INTR, pose)
    depth, pose = frames[3]
    points = backproject(depth, INTR)[::3]
    rows = build_template(256, 0)
    size = np.array([0.05, 0.05, 0.05, 0.02, 0.02, 0.02])
    for interpolate in (False, True):
        f_plain, c_plain, _ = score_particles(plain, points, pose, rows, size, interpolate)
        f_coded, c_coded, _ = score_particles(coded, points, pose, rows, size, interpolate)
        np.testing.assert_array_equal(c_coded, c_plain)
        seen = c_plain > 0
        assert seen.sum() > 200
        np.testing.assert_allclose(f_coded[seen], f_plain[seen], atol=0.5 / CODE_SCALE + 1e-5)
    for depth, pose in frames:
        coded.integrate(depth, rgb, INTR, pose, sign=-1)
    assert score_particles(coded, points, pose, rows[:1], size)[1][0] == 0  # nothing observed any more
