"""Mapping losses on hand-computed cases, and a small fit of the residual field to an analytic scene."""

import pytest
import torch
from taichi_remix.nn.decoder import ResidualField
from taichi_remix.nn.losses import depth_loss, free_space_loss, rgb_loss, total_loss, tsdf_loss
from taichi_remix.nn.render import composite, ray_points, render_weights, sample_depths


# three rays of five samples: ray 0 sees a surface at 1 m, ray 1 has no depth, ray 2 sees 2 m
Z = torch.tensor([[0.8, 0.95, 1.0, 1.08, 1.2], [0.5, 1.0, 1.5, 2.0, 2.5], [0.5, 1.0, 1.5, 2.5, 3.0]])
TSDF = torch.tensor([[0.6, 0.3, 0.1, -0.5, -1.0], [0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 0.8, 0.0, -1.0, -1.0]])
DEPTH = torch.tensor([1.0, 0.0, 2.0])
TRUNC = 0.1


def test_rgb_loss():
    pred = torch.tensor([[0.5, 0.5, 0.5], [1.0, 0.0, 0.0]])
    target = torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.0, 0.0]])
    assert rgb_loss(pred, target).item() == pytest.approx(1.25 / 6)


def test_depth_loss_skips_missing_depth():
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0], requires_grad=True)
    loss = depth_loss(pred, torch.tensor([1.5, 0.0, 2.0, float("nan")]))
    assert loss.item() == pytest.approx((0.25 + 1.0) / 2)
    loss.backward()
    assert torch.isfinite(pred.grad).all() and pred.grad[1] == 0 and pred.grad[3] == 0


def test_tsdf_loss_inside_the_band_in_metres():
    # ray 0: samples at 0.95, 1.0, 1.08 m are within 0.1 m of the surface; targets 0.5, 0, -0.8
    # truncation units, errors 0.02, -0.01, -0.03 m; rays 1 (no depth) and 2 (no band sample) are left out
    assert tsdf_loss(TSDF, Z, DEPTH, TRUNC).item() == pytest.approx((4e-4 + 1e-4 + 9e-4) / 3, rel=1e-5)


def test_free_space_loss_in_front_of_the_band():
    # ray 0: only 0.8 m is in front of 0.9 m; ray 2: 0.5, 1.0 and 1.5 m are in front of 1.9 m
    expected = ((0.6 - 1) ** 2 + ((1 - 1) ** 2 + (0.8 - 1) ** 2 + (0 - 1) ** 2) / 3) / 2
    assert free_space_loss(TSDF, Z, DEPTH, TRUNC).item() == pytest.approx(expected)


def test_losses_without_any_depth_are_zero_with_finite_gradients():
    tsdf = TSDF.clone().requires_grad_()
    missing = torch.zeros(3)
    loss = tsdf_loss(tsdf, Z, missing, TRUNC) + free_space_loss(tsdf, Z, missing, TRUNC)
    assert loss.item() == 0
    loss.backward()
    assert torch.isfinite(tsdf.grad).all()


def test_total_is_the_weighted_sum():
    rgb, target_rgb = torch.full((3, 3), 0.5), torch.zeros(3, 3)
    depth = torch.tensor([1.1, 0.7, 2.0])
    weights = {"w_rgb": 2.0, "w_depth": 3.0, "w_sdf": 5.0, "w_fs": 7.0, "w_smooth": 11.0}
    terms = total_loss(rgb, depth, TSDF, Z, target_rgb, DEPTH, TRUNC, torch.tensor(0.5), **weights)
    assert terms["rgb"].item() == pytest.approx(0.25)
    assert terms["depth"].item() == pytest.approx(0.01 / 2)
    expected = 2 * 0.25 + 3 * 0.005 + 5 * terms["sdf"].item() + 7 * terms["fs"].item() + 11 * 0.5
    assert terms["total"].item() == pytest.approx(expected)
    assert total_loss(rgb, depth, TSDF, Z, target_rgb, DEPTH, TRUNC)["smooth"].item() == 0


# --- fitting a residual field to an analytic scene: a sphere in front of a wall ---------------------
RADIUS, WALL, TR = 0.5, 1.0, 0.1
ORIGIN = torch.tensor([0.0, 0.0, -2.0])


def _sdf(p: torch.Tensor) -> torch.Tensor:
    return torch.minimum(p.norm(dim=-1) - RADIUS, WALL - p[..., 2])


def _colour(p: torch.Tensor) -> torch.Tensor:
    return torch.stack(
        [0.5 + 0.4 * torch.sin(6 * p[..., 0]), 0.5 + 0.4 * torch.cos(5 * p[..., 1]), 0.3 + 0 * p[..., 2]], -1
    )


def _rays(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Camera rays (unit z direction) towards the sphere and their true depth and colour."""
    directions = torch.cat([(torch.rand(n, 2, generator=gen) - 0.5) * 0.8, torch.ones(n, 1)], -1)
    t = torch.linspace(0.0, 4.0, 4001)
    pts = ray_points(ORIGIN.expand(n, 3), directions, t.expand(n, -1))
    first = (_sdf(pts) <= 0).to(torch.uint8).argmax(1)
    depth = t[first]
    hit = ORIGIN + directions * depth[:, None]
    return directions, depth, _colour(hit)


def _coarse(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A biased, wobbly coarse base: the surface 3 cm off, colours washed out."""
    tsdf = ((_sdf(p) + 0.03 + 0.02 * torch.sin(7 * p[..., 0])) / TR).clamp(-1, 1)
    return tsdf, 0.6 * _colour(p) + 0.2


def _step(field: ResidualField, gen: torch.Generator, n_rays: int = 256):
    directions, depth, colour = _rays(n_rays, gen)
    z = sample_depths(depth, 16, 8, 0.15, 0.5, 3.5, generator=gen)
    points = ray_points(ORIGIN.expand(n_rays, 3), directions, z)
    coarse_tsdf, coarse_rgb = _coarse(points)
    out = field(points.view(-1, 3), coarse_tsdf.view(-1), coarse_rgb.view(-1, 3))
    tsdf = out.tsdf.view(z.shape)
    rgb, rendered_depth = composite(render_weights(tsdf, z, TR), out.rgb.view(*z.shape, 3), z)
    return total_loss(
        rgb, rendered_depth, tsdf, z, colour, depth, TR, field.smoothness_loss(size=8, generator=gen)
    )


@pytest.fixture
def one_thread():
    """Small tensors: one thread is as fast, and does not stall on a CPU shared with other jobs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_fit_residual_field_to_analytic_scene(one_thread):
    torch.manual_seed(0)
    field = ResidualField(
        torch.tensor([-1.2, -1.2, -2.2]),
        torch.tensor([1.2, 1.2, 1.2]),
        hash_levels=8,
        hash_log2_table_size=12,
    )
    optimiser = torch.optim.Adam(field.parameters(), lr=0.01, betas=(0.9, 0.99))
    with torch.no_grad():
        start = _step(field, torch.Generator().manual_seed(123))
    gen = torch.Generator().manual_seed(0)
    for _ in range(50):
        optimiser.zero_grad()
        _step(field, gen)["total"].backward()
        optimiser.step()
    with torch.no_grad():
        end = _step(field, torch.Generator().manual_seed(123))
    assert end["total"].item() < 0.5 * start["total"].item()
    assert end["sdf"].item() < start["sdf"].item() and end["rgb"].item() < start["rgb"].item()

    # the trained field passes gradients to the sample points (BA moves them through the poses)
    points = (torch.rand(512, 3) * 2 - 1).requires_grad_()
    coarse_tsdf, coarse_rgb = _coarse(points.detach())
    out = field(points, coarse_tsdf, coarse_rgb)
    (out.tsdf.sum() + out.rgb.sum()).backward()
    assert torch.isfinite(points.grad).all() and (points.grad.abs().sum(1) > 0).all()


def test_a_step_queries_only_the_samples_its_losses_read_with_the_losses_and_gradients_of_all():
    """`render_rays` with the observed depth leaves out the samples behind the surface that no loss reads;
    losses and gradients (network and ray origins, as BA moves them) match querying every sample."""
    from taichi_remix.nn.mapper import render_rays

    torch.manual_seed(0)
    field = ResidualField(torch.tensor([-1.2, -1.2, -2.2]), torch.tensor([1.2, 1.2, 1.2]), hash_levels=8,
                          hash_log2_table_size=12)
    with torch.no_grad():  # residuals that respond to the hash features (a new field's start at zero)
        for mlp in (field.sdf.mlp, field.color.mlp):
            mlp[-1].weight.normal_(0.0, 0.3)
        field.grid.table.normal_(0.0, 0.1)
    gen = torch.Generator().manual_seed(1)
    directions, depth, colour = _rays(96, gen)
    depth[::16] = 0.0  # no depth: only the rendering reads these rays
    depth[1::16] -= 0.4  # observed well in front of the field's surface: its crossing lies past the band
    z = sample_depths(depth, 16, 8, 0.15, 0.5, 3.5, generator=gen)
    queried = []

    def mixed(p):
        queried.append(p.shape[0])
        out = field(p, *_coarse(p.detach()))
        return out.tsdf, out.rgb

    def run(observed):
        field.zero_grad()
        origins = ORIGIN.expand(len(depth), 3).clone().requires_grad_()
        color, rendered, tsdf = render_rays(mixed, origins, directions, z, TR, observed)
        terms = total_loss(color, rendered, tsdf, z, colour, depth, TR)
        terms["total"].backward()
        grads = [p.grad.clone() for p in field.parameters()] + [origins.grad]
        return {k: v.item() for k, v in terms.items()}, grads

    every, every_grads = run(None)
    assert queried == [z.numel()]
    queried.clear()
    pruned, pruned_grads = run(depth)
    print(f"{z.numel()} samples; queried: {queried} (band and free space, unsettled rays, behind the band)")
    assert len(queried) == 3 and queried[0] + queried[2] < 0.85 * z.numel()
    assert pruned == pytest.approx(every, rel=1e-5, abs=1e-9)
    for a, b in zip(pruned_grads, every_grads):
        assert b.abs().max() > 0
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
