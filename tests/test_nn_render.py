"""Ray sampling, rendering weights and compositing on hand-computed cases."""

import math

import pytest
import torch
from taichi_remix.nn.render import composite, ray_points, render_weights, sample_depths, valid_depth


def _bell(s: float, trunc: float) -> float:
    x = s / trunc
    return 1 / (1 + math.exp(-x)) * 1 / (1 + math.exp(x))


def _normalised(values: list[float]) -> list[float]:
    return [v / sum(values) for v in values]


def test_valid_depth():
    depth = torch.tensor([1.0, 0.0, -1.0, float("nan"), float("inf")])
    assert valid_depth(depth).tolist() == [True, False, False, False, False]


def test_sample_depths_bin_centres():
    z = sample_depths(torch.tensor([2.0, 0.0]), 4, 2, 0.2, 0.5, 4.5, perturb=False)
    # surface bins of 0.1 m around 2.0 m; uniform bins of 2 m over [0.5, 4.5]
    torch.testing.assert_close(z[0], torch.tensor([1.5, 1.85, 1.95, 2.05, 2.15, 3.5]))
    # no depth: the surface samples spread over [near, far] too
    torch.testing.assert_close(z[1], torch.tensor([1.0, 1.5, 2.0, 3.0, 3.5, 4.0]))


def test_sample_depths_stratified_and_sorted():
    depth = torch.tensor([1.0, 3.0, 0.0, 5.9])
    n_surface, n_uniform, range_d, near, far = 48, 11, 0.15, 0.1, 6.0
    z = sample_depths(
        depth, n_surface, n_uniform, range_d, near, far, generator=torch.Generator().manual_seed(0)
    )
    assert z.shape == (4, 59)
    assert (z[:, 1:] >= z[:, :-1]).all()
    for ray, d in enumerate(depth.tolist()):
        lo, hi = (d - range_d, d + range_d) if d > 0 else (near, far)
        edges = torch.linspace(lo, hi, n_surface + 1)
        counts = ((z[ray, :, None] >= edges[:-1]) & (z[ray, :, None] < edges[1:])).sum(0)
        assert (counts >= 1).all()
        edges = torch.linspace(near, far, n_uniform + 1)
        counts = ((z[ray, :, None] >= edges[:-1]) & (z[ray, :, None] < edges[1:])).sum(0)
        assert (counts >= 1).all()
    again = sample_depths(
        depth, n_surface, n_uniform, range_d, near, far, generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(z, again)


def test_ray_points():
    origins = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    directions = torch.tensor([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
    points = ray_points(origins, directions, torch.tensor([[1.0, 2.0], [2.0, 4.0]]))
    torch.testing.assert_close(points[1, 1], torch.tensor([3.0, 2.0, 7.0]))
    assert points.shape == (2, 2, 3)


def test_weights_cut_after_first_crossing():
    trunc = 0.15
    z = torch.tensor([[1.0, 1.1, 1.2, 1.3, 1.4, 1.5]]).repeat(4, 1)
    tsdf = torch.tensor(
        [
            [0.5, 0.2, -0.2, -0.5, 0.3, -0.4],  # crosses down, up, down: only the first surface counts
            [0.9, 0.7, 0.5, 0.4, 0.3, 0.35],  # never crosses: every sample counts
            [-0.3, 0.2, -0.1, -0.3, -0.6, -0.9],  # starts inside; the first downward crossing is at 1.1 m
            [0.4, 0.0, -0.4, 0.3, -0.3, 0.5],  # a sample exactly on the surface ends the first crossing
        ]
    )
    w = render_weights(tsdf, z, trunc)
    torch.testing.assert_close(w.sum(1), torch.ones(4))
    # ray 0: last sample in front of the crossing at 1.1 m, kept below 1.1 + 0.15 m: samples 0..2
    expected = _normalised([_bell(s, trunc) for s in (0.5, 0.2, -0.2)]) + [0.0] * 3
    torch.testing.assert_close(w[0], torch.tensor(expected))
    expected = _normalised([_bell(s, trunc) for s in tsdf[1].tolist()])
    torch.testing.assert_close(w[1], torch.tensor(expected))
    expected = _normalised([_bell(s, trunc) for s in (-0.3, 0.2, -0.1)]) + [0.0] * 3
    torch.testing.assert_close(w[2], torch.tensor(expected))
    expected = _normalised([_bell(s, trunc) for s in (0.4, 0.0)]) + [0.0] * 4
    torch.testing.assert_close(w[3], torch.tensor(expected))


def test_weights_normalised_even_when_all_underflow():
    tsdf = torch.ones(1, 3, requires_grad=True)
    w = render_weights(tsdf, torch.tensor([[1.0, 2.0, 3.0]]), trunc=0.001)
    torch.testing.assert_close(w, torch.full((1, 3), 1 / 3))
    (grad,) = torch.autograd.grad(w[0, 0], tsdf)
    assert torch.isfinite(grad).all()


def test_composite_hand_computed():
    weights = torch.tensor([[0.25, 0.75, 0.0]])
    rgb = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.2], [9.0, 9.0, 9.0]]])
    z = torch.tensor([[1.0, 2.0, 3.0]])
    color, depth = composite(weights, rgb, z)
    torch.testing.assert_close(color, torch.tensor([[0.25, 0.75, 0.15]]))
    assert depth.item() == pytest.approx(1.75)


def test_rendered_depth_of_a_planar_surface_is_unbiased():
    # tsdf of a wall at 2 m seen head-on, densely sampled: the rendered depth lands on the wall
    trunc = 0.05
    z = sample_depths(torch.tensor([2.0]), 48, 11, 0.15, 0.1, 6.0, perturb=False)
    tsdf = ((2.0 - z) / trunc).clamp(-1, 1)
    _, depth = composite(render_weights(tsdf, z, trunc), torch.zeros(1, z.shape[1], 3), z)
    assert depth.item() == pytest.approx(2.0, abs=2e-3)
