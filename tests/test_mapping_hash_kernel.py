"""The Taichi hash-grid kernels against the PyTorch reference (nn.encoding.hash_interp): features,
gradients to the table and to the points, on the configurations a run uses."""

import pytest
import torch

from taichi_remix.nn.encoding import HashGrid, hash_interp

pytestmark = pytest.mark.usefixtures("taichi_backend")


def _lookup(interp, grid: HashGrid, points: torch.Tensor, grad_out: torch.Tensor):
    grid.table.grad = None
    points = points.clone().requires_grad_(True)
    out = interp(points, grid.table, tuple(1.0 / c for c in grid.cell_sizes))
    out.backward(grad_out)
    return out.detach(), grid.table.grad.clone(), points.grad.clone()


@pytest.mark.parametrize("levels,features,log2_size", [(16, 2, 12), (4, 4, 8), (1, 1, 6)])
def test_kernels_match_the_reference_forward_and_backward(levels, features, log2_size):
    from taichi_remix.mapping.hash_kernel import taichi_hash_interp

    gen = torch.Generator().manual_seed(0)
    grid = HashGrid(8.0, levels, features, 4, 0.03, log2_size)
    with torch.no_grad():
        grid.table.uniform_(-1, 1, generator=gen)
    # negative coordinates and points exactly on cell faces exercise the floor and the hash's sign handling
    points = torch.cat([torch.rand(3000, 3, generator=gen) * 8 - 4, torch.tensor([[0.0, 0.0, 0.0], [-0.03, 0.06, -2.0]])])
    grad_out = torch.randn(points.shape[0], levels * features, generator=gen)
    ref = _lookup(hash_interp, grid, points, grad_out)
    got = _lookup(taichi_hash_interp, grid, points, grad_out)
    for name, a, b in zip(("features", "table gradient", "point gradient"), ref, got):
        scale = float(a.abs().max())
        assert scale > 0, name
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * scale), (name, float((a - b).abs().max()), scale)


def test_table_only_backward_leaves_points_without_gradient():
    from taichi_remix.mapping.hash_kernel import taichi_hash_interp

    grid = HashGrid(4.0, 2, 2, 4, 0.05, 8)
    points = torch.rand(100, 3)
    out = taichi_hash_interp(points, grid.table, tuple(1.0 / c for c in grid.cell_sizes))
    out.square().sum().backward()
    assert points.grad is None
    assert grid.table.grad is not None and float(grid.table.grad.abs().sum()) > 0


def test_the_run_config_selects_the_kernel():
    from taichi_remix.config_files import load_config
    from taichi_remix.mapping.field import MixedField
    from taichi_remix.mapping.hash_kernel import taichi_hash_interp

    cfg = load_config()
    field = MixedField.from_config(cfg, None, torch.zeros(3).numpy(), network_only=True)
    assert field.network.grid.interp is taichi_hash_interp
    cfg = load_config(overrides=["residual.hash_kernel=torch"])
    field = MixedField.from_config(cfg, None, torch.zeros(3).numpy(), network_only=True)
    assert field.network.grid.interp is hash_interp
