"""Trilinear queries (values, validity, gradients through torch) and nearest-voxel lookups."""

import numpy as np
import pytest
import torch

from scenes import SMALL, colour_image, plane_depth, sphere_depth
from taichi_remix.geometry import se3_exp

pytestmark = pytest.mark.usefixtures("taichi_backend")


@pytest.fixture(scope="module")
def volume():
    from taichi_remix.volume.sparse import SparseVolume

    vol = SparseVolume(0.02, 0.08, extent=(20.0, 20.0, 20.0), with_color=True)
    for k in range(4):
        pose = se3_exp(np.array([0.02 * k, 0.01 * k, 0.0, 0.0, 0.03 * k, 0.0]))
        depth = sphere_depth(SMALL, pose, [0.0, 0.0, 1.0], 0.25)
        depth[depth == 0] = plane_depth(SMALL, pose, [0, 0, 1], 1.5)[depth == 0]
        vol.integrate(depth, colour_image(SMALL, k), SMALL, pose)
    return vol


def reference_trilinear(blocks, voxel, points, partial=False):
    """NumPy trilinear interpolation over exported blocks: (valid, tsdf, rgb); with ``partial``, invalid
    points with observed corners of enough weight get the interpolant renormalised over those. Colour is
    renormalised over the voxels with a colour weight."""
    from taichi_remix.volume.query import PARTIAL_MIN_WEIGHT

    lookup = {tuple(c): i for i, c in enumerate(blocks.coords)}

    def voxel_value(idx):
        b = tuple(np.floor_divide(idx, 8))
        if b not in lookup:
            return None
        i, j, k = np.mod(idx, 8)
        row = lookup[b]
        if blocks.weight[row, i, j, k] <= 0:
            return None
        return blocks.tsdf[row, i, j, k], blocks.color[row, i, j, k], blocks.color_weight[row, i, j, k] > 0

    out = []
    for p in points:
        g = p / voxel
        base = np.floor(g).astype(int)
        f = g - base
        tsdf, rgb, ok, wsum, csum = 0.0, np.zeros(3), True, 0.0, 0.0
        for c in range(8):
            off = np.array([(c >> 2) & 1, (c >> 1) & 1, c & 1])
            value = voxel_value(base + off)
            if value is None:
                ok = False
                continue
            w = np.prod(np.where(off, f, 1 - f))
            tsdf += w * value[0]
            wsum += w
            if value[2]:  # colour is interpolated over the voxels that observed one
                rgb += w * value[1]
                csum += w
        if csum >= PARTIAL_MIN_WEIGHT:
            rgb = rgb / csum
        if ok:
            out.append((True, tsdf, rgb))
        elif partial and wsum >= PARTIAL_MIN_WEIGHT:
            out.append((False, tsdf / wsum, rgb))
        else:
            out.append((False, 1.0, np.zeros(3)))
    return out


def sample_points(n=400, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.25, 0.25, n), rng.uniform(0.7, 1.6, n)], 1)


def test_trilinear_values_match_numpy(volume):
    from taichi_remix.volume.query import query

    pts = sample_points()
    tsdf, rgb, valid = query(volume, torch.tensor(pts, dtype=torch.float64))
    ref = reference_trilinear(volume.export_blocks(), volume.voxel_size, pts)
    ref_valid = np.array([r[0] for r in ref])
    assert 0.2 < ref_valid.mean() < 1.0  # both valid and invalid points are exercised
    np.testing.assert_array_equal(valid.numpy(), ref_valid)
    np.testing.assert_allclose(tsdf.numpy(), [r[1] for r in ref], atol=1e-6)
    np.testing.assert_allclose(rgb.numpy(), np.array([r[2] for r in ref]), atol=1e-6)
    # float32 points give the same values to float32 precision
    t32, _, v32 = query(volume, torch.tensor(pts, dtype=torch.float32))
    np.testing.assert_array_equal(v32.numpy(), ref_valid)
    np.testing.assert_allclose(t32.numpy(), tsdf.numpy(), atol=1e-4)


def test_the_value_only_trilinear_read_matches_numpy(volume):
    import taichi as ti

    from taichi_remix.volume.query import trilinear_value

    @ti.kernel
    def read(vol: ti.template(), points: ti.types.ndarray(), tsdf: ti.types.ndarray(), valid: ti.types.ndarray()):
        for i in range(points.shape[0]):
            ok, value = trilinear_value(vol, ti.Vector([points[i, 0], points[i, 1], points[i, 2]], dt=ti.f32))
            valid[i] = ok
            tsdf[i] = value

    pts = sample_points(seed=3)
    tsdf, valid = np.zeros(len(pts), np.float32), np.zeros(len(pts), np.int32)
    read(volume, pts.astype(np.float32), tsdf, valid)
    ref = reference_trilinear(volume.export_blocks(), volume.voxel_size, pts.astype(np.float32).astype(np.float64))
    ref_valid = np.array([r[0] for r in ref])
    assert 0.2 < ref_valid.mean() < 1.0
    np.testing.assert_array_equal(valid.astype(bool), ref_valid)
    np.testing.assert_allclose(tsdf, [r[1] for r in ref], atol=1e-5)  # 1 where not valid, as query says


def test_a_query_without_gradients_gives_the_same_values_to_float_rounding(volume):
    from taichi_remix.volume.query import query, query_with_gradients

    pts = torch.tensor(sample_points(seed=4), dtype=torch.float32)
    full, lean = query_with_gradients(volume, pts), query_with_gradients(volume, pts, gradients=False)
    assert lean[1] is None and lean[3] is None  # no gradient, no colour Jacobian
    torch.testing.assert_close(full[4], lean[4], rtol=0, atol=0)  # validity exactly
    for a, b in ((full[0], lean[0]), (full[2], lean[2])):  # the compiler may fuse multiply-adds otherwise
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    tsdf, _, _ = query(volume, pts)  # points without grad take the lean kernel
    torch.testing.assert_close(tsdf, lean[0], rtol=0, atol=0)
    assert not tsdf.requires_grad


def test_gradients_flow_to_points_gradcheck(volume):
    from taichi_remix.volume.query import query

    pts = sample_points(200, seed=1)
    _, _, valid = query(volume, torch.tensor(pts, dtype=torch.float64))
    # Keep points away from voxel faces, where the trilinear interpolant is not differentiable.
    frac = np.modf(pts / volume.voxel_size)[0] % 1.0
    smooth = np.all((frac > 0.05) & (frac < 0.95), axis=1) & valid.numpy()
    p = torch.tensor(pts[smooth][:40], dtype=torch.float64, requires_grad=True)
    assert len(p) >= 20
    assert torch.autograd.gradcheck(lambda q: query(volume, q)[0], (p,), eps=1e-7, atol=1e-5)
    assert torch.autograd.gradcheck(lambda q: query(volume, q)[1], (p,), eps=1e-7, atol=1e-5)


def test_partial_queries_renormalise_over_the_observed_corners(volume):
    from taichi_remix.volume.query import query

    pts = sample_points(3000, seed=2)
    tsdf, rgb, valid = query(volume, torch.tensor(pts, dtype=torch.float64), partial=True)
    ref = reference_trilinear(volume.export_blocks(), volume.voxel_size, pts, partial=True)
    np.testing.assert_array_equal(valid.numpy(), [r[0] for r in ref])  # validity still means all 8
    np.testing.assert_allclose(tsdf.numpy(), [r[1] for r in ref], atol=1e-6)
    np.testing.assert_allclose(rgb.numpy(), np.array([r[2] for r in ref]), atol=1e-6)
    partly = ~valid.numpy() & (np.abs(tsdf.numpy() - 1.0) > 1e-3)
    assert partly.sum() > 20  # points read from some corners are exercised
    frac = np.modf(pts / volume.voxel_size)[0] % 1.0
    smooth = np.all((frac > 0.05) & (frac < 0.95), axis=1) & partly
    p = torch.tensor(pts[smooth][:30], dtype=torch.float64, requires_grad=True)
    assert len(p) >= 10
    assert torch.autograd.gradcheck(lambda q: query(volume, q, partial=True)[0], (p,), eps=1e-7, atol=1e-5)
    assert torch.autograd.gradcheck(lambda q: query(volume, q, partial=True)[1], (p,), eps=1e-7, atol=1e-5)


def test_gradient_of_the_plane_tsdf_points_along_its_normal(volume):
    from taichi_remix.volume.query import query

    pts = torch.tensor([[0.45, 0.2, 1.5], [0.45, -0.15, 1.49]], dtype=torch.float32, requires_grad=True)
    tsdf, _, valid = query(volume, pts)
    assert valid.all()
    tsdf.sum().backward()
    g = pts.grad.numpy()
    # TSDF falls by 1/trunc per metre along +z behind the plane z = 1.5 (the camera looks along +z).
    np.testing.assert_allclose(g[:, 2], -1.0 / volume.trunc, rtol=0.05)
    assert np.all(np.abs(g[:, :2]) < 0.1 / volume.trunc)


def test_nearest_lookup_matches_rounding(volume):
    from taichi_remix.volume.query import nearest

    pts = sample_points(300, seed=2)
    tsdf, valid = nearest(volume, torch.tensor(pts, dtype=torch.float32))
    blocks = volume.export_blocks()
    lookup = {tuple(c): i for i, c in enumerate(blocks.coords)}
    for p, t, v in zip(pts, tsdf.numpy(), valid.numpy()):
        idx = np.round(p / volume.voxel_size).astype(int)
        row = lookup.get(tuple(np.floor_divide(idx, 8)))
        i, j, k = np.mod(idx, 8)
        expect_valid = row is not None and blocks.weight[row, i, j, k] > 0
        assert v == expect_valid
        if v:
            assert t == pytest.approx(blocks.tsdf[row, i, j, k], abs=1e-6)


def test_bad_point_tensors_are_rejected(volume):
    from taichi_remix.volume.query import query

    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        query(volume, torch.zeros(5, 2))
    with pytest.raises(ValueError, match="float32 or float64"):
        query(volume, torch.zeros(5, 3, dtype=torch.int32))
    tsdf, rgb, valid = query(volume, torch.zeros(0, 3))
    assert tsdf.shape == (0,) and rgb.shape == (0, 3) and valid.shape == (0,)
