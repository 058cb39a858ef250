"""Hash grid and OneBlob encodings against slow references (values and gradients)."""

import itertools
import math

import pytest
import torch
from taichi_remix.nn.encoding import PRIMES, HashGrid, OneBlob, level_cell_sizes


def _slot(x: int, y: int, z: int, size: int) -> int:
    """instant-NGP's hash in uint32 arithmetic on Python ints (two's complement for negatives)."""
    return ((x * PRIMES[0]) ^ (y * PRIMES[1]) ^ (z * PRIMES[2])) % 2**32 % size


def reference_encode(points: torch.Tensor, table: torch.Tensor, cell_sizes: list[float]) -> torch.Tensor:
    """Per-level, per-corner loops; slots hashed point by point in Python."""
    outs = []
    for level, cell in enumerate(cell_sizes):
        scaled = points / cell
        lower = torch.floor(scaled).detach()
        frac = scaled - lower
        acc = 0
        for cx in (0, 1):
            for cy in (0, 1):
                for cz in (0, 1):
                    corner = lower.long() + torch.tensor([cx, cy, cz])
                    slots = torch.tensor([_slot(*c, table.shape[1]) for c in corner.tolist()])
                    w = 1
                    for axis, c in enumerate((cx, cy, cz)):
                        w = w * (frac[:, axis] if c else 1 - frac[:, axis])
                    acc = acc + w[:, None] * table[level, slots]
        outs.append(acc)
    return torch.cat(outs, -1)


def _grid(features: int = 2, levels: int = 4, log2_table_size: int = 8, **kw) -> HashGrid:
    grid = HashGrid(
        6.0, levels=levels, features=features, base_resolution=4, log2_table_size=log2_table_size, **kw
    )
    grid.double()
    with torch.no_grad():
        grid.table.uniform_(-1, 1)
    return grid


def _compare(grid: HashGrid, points: torch.Tensor) -> None:
    g = torch.randn(
        points.shape[0], grid.out_dim, dtype=torch.float64, generator=torch.Generator().manual_seed(1)
    )
    pts_fast = points.clone().requires_grad_()
    fast = grid(pts_fast)
    grad_pts_fast, grad_table_fast = torch.autograd.grad(fast, [pts_fast, grid.table], g)
    pts_ref = points.clone().requires_grad_()
    ref = reference_encode(pts_ref, grid.table, grid.cell_sizes)
    grad_pts_ref, grad_table_ref = torch.autograd.grad(ref, [pts_ref, grid.table], g)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grad_table_fast, grad_table_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grad_pts_fast, grad_pts_ref, rtol=1e-10, atol=1e-10)


def test_cell_sizes_geometric_from_bound_to_finest():
    sizes = level_cell_sizes(6.4, 16, 16, 0.02)
    assert len(sizes) == 16
    assert sizes[0] == pytest.approx(0.4) and sizes[-1] == pytest.approx(0.02)
    ratios = [b / a for a, b in itertools.pairwise(sizes)]
    assert max(ratios) == pytest.approx(min(ratios))
    assert level_cell_sizes(3.0, 1, 16, 0.02) == [3.0 / 16]
    with pytest.raises(ValueError):
        level_cell_sizes(0.0, 16, 16, 0.02)


def test_shapes_and_init():
    grid = HashGrid(6.0, log2_table_size=12)
    assert grid.table.shape == (16, 4096, 2) and grid.out_dim == 32
    assert grid.table.abs().max() <= 1e-4
    assert grid(torch.rand(5, 3)).shape == (5, 32)
    with pytest.raises(ValueError):
        grid(torch.rand(5, 2))


@pytest.mark.parametrize("features", [2, 1, 3])
def test_matches_reference_with_negative_coordinates(features):
    gen = torch.Generator().manual_seed(0)
    points = (torch.rand(300, 3, generator=gen, dtype=torch.float64) - 0.5) * 14  # beyond the 6 m bound too
    _compare(_grid(features), points)


def test_matches_reference_on_cell_boundaries():
    # cells of exactly 1, 0.5 and 0.25 m, so these coordinates lie on vertices, edges and faces
    grid = HashGrid(4.0, levels=3, base_resolution=4, finest_cell=0.25, log2_table_size=6).double()
    assert grid.cell_sizes == [1.0, 0.5, 0.25]
    with torch.no_grad():
        grid.table.uniform_(-1, 1)
    values = torch.tensor([-1.0, -0.5, -0.25, 0.0, 0.25, 0.75, 2.0], dtype=torch.float64)
    points = torch.cartesian_prod(values, values, values)
    _compare(grid, points)
    # the interpolation is continuous across cell faces
    eps = 1e-9
    offset = torch.tensor([eps, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(grid(points - offset), grid(points + offset), rtol=0, atol=1e-7)


def test_gradcheck():
    grid = _grid(levels=3, log2_table_size=5)
    points = (torch.rand(20, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) - 0.5) * 4
    points.requires_grad_()
    assert torch.autograd.gradcheck(lambda p, t: grid(p), (points, grid.table))


def test_gradient_only_where_asked():
    grid = _grid()
    points = torch.rand(10, 3, dtype=torch.float64)
    grid(points).sum().backward()
    assert grid.table.grad is not None and grid.table.grad.abs().sum() > 0
    grid.table.requires_grad_(False)
    points.requires_grad_()
    grid(points).sum().backward()
    assert points.grad is not None and torch.isfinite(points.grad).all()


def test_float32_points_match_float64():
    grid = _grid()
    points = (torch.rand(100, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) - 0.5) * 6
    grid32 = HashGrid(6.0, levels=4, base_resolution=4, log2_table_size=8)
    with torch.no_grad():
        grid32.table.copy_(grid.table)
    torch.testing.assert_close(grid32(points.float()).double(), grid(points), rtol=0, atol=1e-4)


def test_smoothness_zero_for_constant_features_and_matches_lattice_sum():
    grid = _grid(levels=2, log2_table_size=6)
    origin = torch.tensor([-0.3, 0.1, 0.7], dtype=torch.float64)
    with torch.no_grad():
        saved = grid.table.clone()
        grid.table.fill_(0.5)
    assert grid.smoothness_loss(origin, size=4, spacing=0.3).item() == pytest.approx(0, abs=1e-25)
    with torch.no_grad():
        grid.table.copy_(saved)
    loss = grid.smoothness_loss(origin, size=4, spacing=0.3)
    expected = 0.0
    for i in range(4):
        for j in range(4):
            for k in range(4):
                here = grid(origin[None] + 0.3 * torch.tensor([[i, j, k]], dtype=torch.float64))
                for step in ([1, 0, 0], [0, 1, 0], [0, 0, 1]):
                    nxt = torch.tensor([i, j, k]) + torch.tensor(step)
                    if (nxt < 4).all():
                        there = grid(origin[None] + 0.3 * nxt[None].double())
                        expected += (there - here).square().sum().item()
    assert loss.item() == pytest.approx(expected / 64, rel=1e-10)
    loss.backward()
    assert grid.table.grad.abs().sum() > 0


def test_oneblob_hand_computed():
    blob = OneBlob(torch.tensor([-1.0, 0.0, 0.0]), torch.tensor([1.0, 2.0, 4.0]), bins=4)
    assert blob.out_dim == 12
    point = torch.tensor([[0.0, 2.5, -1.0]])  # u = 0.5, 1.25 -> clamped to 1, -0.25 -> clamped to 0
    out = blob(point).view(3, 4)
    # centres 0.125, 0.375, 0.625, 0.875; sigma = 0.25: exp(-0.5 ((u - c) / 0.25)^2)
    expected_half = [
        math.exp(-0.5 * 1.5**2),
        math.exp(-0.5 * 0.5**2),
        math.exp(-0.5 * 0.5**2),
        math.exp(-0.5 * 1.5**2),
    ]
    expected_one = [math.exp(-0.5 * (4 * (1 - c)) ** 2) for c in (0.125, 0.375, 0.625, 0.875)]
    torch.testing.assert_close(out[0], torch.tensor(expected_half))
    torch.testing.assert_close(out[1], torch.tensor(expected_one))
    torch.testing.assert_close(out[2], torch.tensor(expected_one[::-1]))


def test_oneblob_differentiable_inside_the_box():
    blob = OneBlob(torch.zeros(3), torch.ones(3), bins=16)
    points = torch.tensor([[0.3, 0.52, 0.9]], requires_grad=True)
    out = blob(points)
    assert out.shape == (1, 48)
    (grad,) = torch.autograd.grad(out[0, 4] + out[0, 24] + out[0, 46], points)
    assert torch.isfinite(grad).all() and (grad != 0).all()
    with pytest.raises(ValueError):
        OneBlob(torch.ones(3), torch.zeros(3))


def test_oneblob_in_place_path_equals_the_differentiable_one():
    """Points that need no gradient (mapping) take the in-place path; it gives the same values bit for bit
    and leaves the points alone."""
    blob = OneBlob(torch.tensor([-3.0, -2.0, -1.0]), torch.tensor([3.0, 2.0, 5.0]), bins=16)
    points = torch.rand(500, 3, generator=torch.Generator().manual_seed(0)) * 8 - 4  # some outside the box
    before = points.clone()
    plain = blob(points)
    moving = points.clone().requires_grad_(True)
    graph = blob(moving)
    assert graph.requires_grad and not plain.requires_grad
    assert torch.equal(plain, graph.detach())
    assert torch.equal(points, before)


def test_oneblob_gradient_is_that_of_its_formula():
    """The fused backward equals autograd's through exp(-0.5 ((clamp(u, 0, 1) - c) * bins)^2), points
    outside the box included (zero there)."""
    lo, hi = torch.tensor([-3.0, -2.0, -1.0]), torch.tensor([3.0, 2.0, 5.0])
    blob = OneBlob(lo, hi, bins=16)
    points = torch.rand(400, 3, generator=torch.Generator().manual_seed(1)) * 8 - 4
    upstream = torch.randn(400, 48, generator=torch.Generator().manual_seed(2))
    fused = points.clone().requires_grad_(True)
    (blob(fused) * upstream).sum().backward()
    formula = points.clone().requires_grad_(True)
    u = ((formula - lo) / (hi - lo)).clamp(0, 1)
    ref = torch.exp(-0.5 * ((u[..., None] - blob.centres) * 16).square()).flatten(-2)
    (ref * upstream).sum().backward()
    assert (fused.grad == 0).any() and (fused.grad != 0).any()
    torch.testing.assert_close(fused.grad, formula.grad, rtol=1e-5, atol=1e-6)
