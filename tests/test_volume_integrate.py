"""Integration and de-integration against a NumPy reference; the voxel alignment convention."""

import numpy as np
import pytest
import torch

from scenes import SMALL, colour_image, plane_depth, sphere_depth
from taichi_remix.geometry import make_pose, se3_exp, so3_exp

pytestmark = pytest.mark.usefixtures("taichi_backend")


def make_volume(voxel=0.02, trunc=0.06, max_weight=np.inf, color=True):
    from taichi_remix.volume.sparse import SparseVolume

    return SparseVolume(voxel, trunc, max_weight, extent=(20.0, 20.0, 20.0), with_color=color)


def reference_update(blocks, frames, touched, voxel, trunc, max_weight):
    """NumPy projective TSDF fusion of ``frames`` into the voxels of ``blocks``, each frame updating the
    blocks it touched (the rule of the Taichi kernels: bilinear depth on smooth surfaces, else the
    nearest pixel)."""
    from taichi_remix.volume.sparse import BEHIND_BAND

    idx = (blocks.coords[:, None, None, None, :] * 8
           + np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1)[None])
    x = idx.reshape(-1, 3) * voxel
    tsdf, weight = np.ones(len(x)), np.zeros(len(x))
    color, cweight = np.zeros((len(x), 3)), np.zeros(len(x))
    # Voxels within float32 rounding of a decision (pixel rounding, band edges) may go either way.
    ambiguous = np.zeros(len(x), bool)
    block_row = {tuple(c): i for i, c in enumerate(blocks.coords)}
    for (depth, rgb, intr, pose), frame_blocks in zip(frames, touched):
        in_frame = np.zeros(blocks.coords.shape[0], bool)
        in_frame[[block_row[tuple(c)] for c in frame_blocks]] = True
        p = (x - pose[:3, 3]) @ pose[:3, :3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(intr.fx * p[:, 0] / z + intr.cx)
            v = np.round(intr.fy * p[:, 1] / z + intr.cy)
        inside = (z > 1e-6) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        candidate = np.repeat(in_frame, 512) & (z > 1e-6)
        with np.errstate(invalid="ignore", divide="ignore"):
            for c in (intr.fx * p[:, 0] / z + intr.cx, intr.fy * p[:, 1] / z + intr.cy):
                ambiguous |= candidate & (np.abs(np.abs(c - np.floor(c)) - 0.5) < 1e-4)
        ui, vi = u[inside].astype(int), v[inside].astype(int)
        d = np.zeros(len(x))
        d[inside] = depth[vi, ui]
        # Bilinear depth where the four pixels around the projection are valid and within a truncation.
        with np.errstate(invalid="ignore", divide="ignore"):
            uf, vf = intr.fx * p[:, 0] / z + intr.cx, intr.fy * p[:, 1] / z + intr.cy
        u0, v0 = np.floor(np.where(inside, uf, 0)).astype(int), np.floor(np.where(inside, vf, 0)).astype(int)
        quad = inside & (u0 >= 0) & (u0 + 1 < intr.width) & (v0 >= 0) & (v0 + 1 < intr.height)
        q0, r0 = u0[quad], v0[quad]
        four = np.stack([depth[r0, q0], depth[r0, q0 + 1], depth[r0 + 1, q0], depth[r0 + 1, q0 + 1]])
        spread = four.max(0) - four.min(0)
        smooth = (four.min(0) > 0) & (spread < trunc)
        ambiguous[np.flatnonzero(quad)[np.abs(spread - trunc) < 1e-5]] = True
        a, b = uf[quad] - q0, vf[quad] - r0
        bilinear = (1 - b) * ((1 - a) * four[0] + a * four[1]) + b * ((1 - a) * four[2] + a * four[3])
        d[np.flatnonzero(quad)[smooth]] = bilinear[smooth]
        sdf = d - z
        upd = inside & (d > 0) & (sdf >= -BEHIND_BAND * trunc) & np.repeat(in_frame, 512)
        ambiguous |= inside & (d > 0) & ((np.abs(sdf + BEHIND_BAND * trunc) < 1e-5)
                                         | (np.abs(np.abs(sdf) - trunc) < 1e-5))
        obs = np.clip(sdf / trunc, -1.0, 1.0)
        tsdf[upd] = (tsdf[upd] * weight[upd] + obs[upd]) / (weight[upd] + 1)
        weight[upd] = np.minimum(weight[upd] + 1, max_weight)
        band = upd & (np.abs(sdf) < trunc)
        c = np.zeros((len(x), 3))
        c[inside] = rgb[vi, ui] / 255.0
        color[band] = (color[band] * cweight[band, None] + c[band]) / (cweight[band, None] + 1)
        cweight[band] = np.minimum(cweight[band] + 1, max_weight)
    shape = blocks.tsdf.shape
    return tsdf.reshape(shape), weight.reshape(shape), color.reshape(shape + (3,)), ambiguous.reshape(shape)


def test_integration_matches_numpy_reference():
    vol = make_volume(max_weight=3.0)
    frames, touched = [], []
    for k in range(1, 6):
        pose = se3_exp(np.array([0.03 * k, -0.02 * k, 0.01 * k, 0.02 * k, -0.03 * k, 0.01 * k]))
        depth = sphere_depth(SMALL, pose, [0.05, 0.0, 1.0], 0.3)
        depth[depth == 0] = plane_depth(SMALL, pose, [0, 0, 1], 1.6)[depth == 0]
        frames.append((depth, colour_image(SMALL, k), SMALL, pose))
        vol.integrate(*frames[-1])
        touched.append(vol.last_touched())
    blocks = vol.export_blocks()
    tsdf, weight, color, ambiguous = reference_update(blocks, frames, touched, vol.voxel_size, vol.trunc, 3.0)
    assert ambiguous.mean() < 0.01
    sure = ~ambiguous
    assert (weight[sure] > 0).sum() > 20_000
    np.testing.assert_array_equal(blocks.weight[sure], weight[sure])
    np.testing.assert_allclose(blocks.tsdf[sure], tsdf[sure], atol=1e-5)
    np.testing.assert_allclose(blocks.color[sure], color[sure], atol=1e-5)
    assert vol.memory().blocks == len(blocks.coords)
    assert vol.memory().bytes == len(blocks.coords) * 512 * 24


def test_every_voxel_near_the_surface_is_allocated():
    vol = make_volume()
    pose = np.eye(4)
    depth = plane_depth(SMALL, pose, [0, 0, 1], 1.0)
    vol.integrate(depth, colour_image(SMALL), SMALL, pose)
    blocks = vol.export_blocks()
    have = {tuple(c) for c in blocks.coords}
    pts = np.stack(np.meshgrid(np.linspace(-0.4, 0.4, 30), np.linspace(-0.3, 0.3, 20), [0.95, 1.0, 1.05]),
                   -1).reshape(-1, 3)
    need = {tuple(c) for c in np.floor(np.floor(pts / vol.voxel_size) / 8).astype(int)}
    assert need <= have


def test_voxel_alignment_convention_integration_and_query_agree():
    from taichi_remix.volume.query import query

    vol = make_volume(voxel=0.02, trunc=0.1)
    pose = np.eye(4)
    depth = plane_depth(SMALL, pose, [0, 0, 1], 1.0)  # the plane z = 1 m
    vol.integrate(depth, colour_image(SMALL), SMALL, pose)
    # Voxel k sits at z = k * voxel: its TSDF is (1 - k * voxel) / trunc ...
    z = np.array([0.96, 0.98, 1.0, 1.01, 1.03, 1.05])
    pts = torch.tensor(np.stack([np.zeros_like(z), np.zeros_like(z), z], 1), dtype=torch.float64)
    tsdf, _, valid = query(vol, pts)
    assert valid.all()
    # ... so the trilinear query between voxel centres is linear in z with its zero exactly at 1 m.
    np.testing.assert_allclose(tsdf.numpy(), (1.0 - z) / 0.1, atol=1e-5)


def test_deintegration_restores_the_volume():
    vol = make_volume()
    pose_a = se3_exp(np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0]))
    pose_b = se3_exp(np.array([0.1, 0.0, 0.05, 0.0, 0.1, 0.0]))
    a = (plane_depth(SMALL, pose_a, [0, 0, 1], 1.2), colour_image(SMALL, 1), SMALL, pose_a)
    b = (plane_depth(SMALL, pose_b, [0.2, 0, 1], 1.3), colour_image(SMALL, 2), SMALL, pose_b)
    vol.integrate(*a)
    before = vol.export_blocks()
    vol.integrate(*b)
    vol.integrate(*b, sign=-1)
    after = vol.export_blocks()
    np.testing.assert_array_equal(after.coords[: len(before.coords)].shape, before.coords.shape)
    lookup = {tuple(c): i for i, c in enumerate(after.coords)}
    rows = [lookup[tuple(c)] for c in before.coords]
    np.testing.assert_array_equal(after.weight[rows], before.weight)
    np.testing.assert_allclose(after.tsdf[rows], before.tsdf, atol=1e-5)
    np.testing.assert_allclose(after.color[rows], before.color, atol=1e-5)
    extra = np.setdiff1d(np.arange(len(after.coords)), rows)
    assert np.all(after.weight[extra] == 0)  # blocks only b touched are empty again


def test_coarse_grid_reintegrate_equals_fusing_at_the_corrected_pose():
    from taichi_remix.config import CoarseGridConfig
    from taichi_remix.volume.coarse import CoarseGrid

    cfg = CoarseGridConfig(voxel_size=0.1, trunc=0.3, keyframe_depth_downsample=2)
    wrong = make_pose(so3_exp(np.array([0.0, 0.1, 0.0])), [0.05, 0.0, 0.0])
    right = np.eye(4)
    depth = sphere_depth(SMALL, right, [0, 0, 2.0], 0.8)
    depth[depth == 0] = plane_depth(SMALL, right, [0, 0, 1], 3.0)[depth == 0]
    rgb = colour_image(SMALL, 3)
    other = se3_exp(np.array([0.2, 0.0, 0.0, 0.0, -0.1, 0.0]))
    other_depth = plane_depth(SMALL, other, [0, 0, 1], 3.0)
    moved, truth = CoarseGrid(cfg), CoarseGrid(cfg)
    moved.integrate(0, other_depth, rgb, SMALL, other)
    moved.integrate(1, depth, rgb, SMALL, wrong)
    moved.reintegrate(1, right)
    truth.integrate(0, other_depth, rgb, SMALL, other)
    truth.integrate(1, depth, rgb, SMALL, right)
    a, b = moved.volume.export_blocks(), truth.volume.export_blocks()
    rows = {tuple(c): i for i, c in enumerate(a.coords)}
    idx = [rows[tuple(c)] for c in b.coords]
    np.testing.assert_array_equal(a.weight[idx], b.weight)
    observed = b.weight > 0
    np.testing.assert_allclose(a.tsdf[idx][observed], b.tsdf[observed], atol=1e-5)
    assert moved.stored_bytes() == 2 * (24 * 32 * 4 + 24 * 32 * 3 + 24 * 32 * 2 * 2)  # depth, colour, depth range


def test_bad_frame_shapes_are_rejected():
    vol = make_volume()
    with pytest.raises(ValueError, match="depth"):
        vol.integrate(np.zeros((10, 10), np.float32), colour_image(SMALL), SMALL, np.eye(4))
    with pytest.raises(ValueError, match="rgb"):
        vol.integrate(np.zeros((48, 64), np.float32), np.zeros((48, 64), np.uint8), SMALL, np.eye(4))
