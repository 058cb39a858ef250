"""Decoders and the residual field: sizes, coarse base, amplification copy, network-only mode."""

import pytest
import torch
from taichi_remix.nn.decoder import ColorDecoder, ResidualField, SDFDecoder

from taichi_remix.config import ResidualConfig


BOUND_MIN = torch.tensor([-1.0, -1.0, -1.0])
BOUND_MAX = torch.tensor([2.0, 1.0, 1.5])


def _field() -> ResidualField:
    torch.manual_seed(0)
    field = ResidualField(BOUND_MIN, BOUND_MAX, hash_levels=4, hash_log2_table_size=10)
    with torch.no_grad():  # make the residual heads non-zero, as after some training
        for p in field.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return field


def _inputs(n: int = 64) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    points = BOUND_MIN + (BOUND_MAX - BOUND_MIN) * torch.rand(n, 3, generator=gen)
    return points, torch.rand(n, generator=gen) * 2 - 1, torch.rand(n, 3, generator=gen)


def test_layer_sizes_follow_the_paper():
    sdf, color = SDFDecoder(), ColorDecoder()
    assert [m.weight.shape for m in sdf.mlp if hasattr(m, "weight")] == [(32, 81), (16, 32)]
    assert [m.weight.shape for m in color.mlp if hasattr(m, "weight")] == [(32, 66), (3, 32)]


def test_untrained_field_is_its_coarse_base():
    field = ResidualField(BOUND_MIN, BOUND_MAX, hash_levels=4, hash_log2_table_size=10)
    points, tsdf, rgb = _inputs()
    out = field(points, tsdf, rgb)
    torch.testing.assert_close(out.tsdf, tsdf)
    torch.testing.assert_close(out.rgb, rgb)
    assert out.extras["geo_features"].shape == (64, 15)


def test_residual_is_added_to_the_amplification_copy():
    field = _field()
    points, tsdf, rgb = _inputs()
    plain = field(points, tsdf, rgb)
    torch.testing.assert_close(plain.tsdf, tsdf + plain.extras["tsdf_residual"])
    torch.testing.assert_close(plain.rgb, rgb + plain.extras["rgb_residual"])
    added = 2 * tsdf
    amplified = field(points, tsdf, rgb, coarse_tsdf_added=added)
    torch.testing.assert_close(amplified.tsdf, added + plain.extras["tsdf_residual"])
    torch.testing.assert_close(amplified.rgb, plain.rgb)


def test_network_only_mode():
    field = _field()
    points, _, _ = _inputs()
    out = field(points)
    torch.testing.assert_close(out.tsdf, out.extras["tsdf_residual"])
    torch.testing.assert_close(out.rgb, out.extras["rgb_residual"])
    zeros = field(points, torch.zeros(64), torch.zeros(64, 3))
    torch.testing.assert_close(out.tsdf, zeros.tsdf)


def test_gradients_reach_points_and_every_parameter():
    field = _field()
    points, tsdf, rgb = _inputs()
    points.requires_grad_()
    out = field(points, tsdf, rgb)
    (out.tsdf.sum() + out.rgb.sum()).backward()
    assert torch.isfinite(points.grad).all() and points.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in field.parameters())


def test_shapes_are_checked():
    field = _field()
    points, tsdf, rgb = _inputs()
    with pytest.raises(ValueError):
        field(points, tsdf[:-1], rgb)
    with pytest.raises(ValueError):
        field(points[:, :2], tsdf, rgb)


def test_from_config():
    cfg = ResidualConfig(hash_levels=8, hash_log2_table_size=12, oneblob_bins=8, geo_features=7)
    field = ResidualField.from_config(cfg, BOUND_MIN, BOUND_MAX)
    assert field.grid.table.shape == (8, 4096, 2)
    assert field.grid.cell_sizes[0] == pytest.approx(3.0 / 16) and field.grid.cell_sizes[-1] == pytest.approx(
        0.02
    )
    assert field.blob.out_dim == 24
    assert field.sdf.mlp[0].in_features == 16 + 24 + 1 and field.color.mlp[0].in_features == 24 + 7 + 3


def test_smoothness_lattice_placed_inside_the_box():
    field = _field()
    seen = []
    original = field.grid.smoothness_loss

    def spy(origin, size, spacing):
        seen.append(origin)
        return original(origin, size, spacing)

    field.grid.smoothness_loss = spy
    a = field.smoothness_loss(size=8, spacing=0.1, generator=torch.Generator().manual_seed(0))
    b = field.smoothness_loss(size=8, spacing=0.1, generator=torch.Generator().manual_seed(0))
    assert a.item() == b.item() > 0
    origin = seen[0]
    assert (origin >= BOUND_MIN + 0.05).all()
    assert (origin + 7 * 0.1 <= BOUND_MAX - 0.05 + 0.1).all()


def test_a_first_layer_by_parts_equals_the_concatenated_mlp_forward_and_backward():
    from taichi_remix.nn.decoder import _mlp, _mlp_of_parts

    torch.manual_seed(0)
    mlp = _mlp(7, 5, 3)
    moving = torch.randn(50, 4, requires_grad=True)  # gets a gradient; the other parts do not
    parts = [moving, torch.randn(50, 2), torch.randn(50, 1)]
    by_parts = _mlp_of_parts(mlp, parts)
    by_parts.square().sum().backward()
    grads = [moving.grad.clone()] + [p.grad.clone() for p in mlp.parameters()]
    moving.grad = None
    mlp.zero_grad()
    whole = mlp(torch.cat(parts, dim=1))
    whole.square().sum().backward()
    torch.testing.assert_close(by_parts, whole)
    for got, want in zip(grads, [moving.grad] + [p.grad for p in mlp.parameters()]):
        torch.testing.assert_close(got, want)
