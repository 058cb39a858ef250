"""Input encodings of the residual field: a multiresolution hash grid and the OneBlob encoding."""

from collections.abc import Callable

import torch
from torch import Tensor

PRIMES = (1, 2654435761, 805459861)
"""Spatial-hash primes of instant-NGP, one per axis."""


def level_cell_sizes(bound_size: float, levels: int, base_resolution: int, finest_cell: float) -> list[float]:
    """Cell edge in metres of each level, coarsest first.

    The coarsest level has ``base_resolution`` cells along ``bound_size``; the finest has cells of
    ``finest_cell``; the levels between grow geometrically.
    """
    if bound_size <= 0 or finest_cell <= 0 or levels < 1 or base_resolution < 1:
        raise ValueError("bound_size, finest_cell, levels and base_resolution must be positive")
    coarse = bound_size / base_resolution
    if levels == 1:
        return [coarse]
    return [coarse * (finest_cell / coarse) ** (level / (levels - 1)) for level in range(levels)]


def _rows(table: Tensor) -> Tensor:
    """A level table [T, F] as one gatherable element per entry: complex [T] when F == 2, else as is."""
    return torch.view_as_complex(table) if table.shape[-1] == 2 else table


def _features(rows: Tensor) -> Tensor:
    """Undo `_rows` on gathered or reduced values: [..., F] reals."""
    return torch.view_as_real(rows) if rows.is_complex() else rows


def _corners(points_t: Tensor, inv_cell: float, mask: int) -> tuple[Tensor, Tensor]:
    """Table slots of the 8 cell corners around each point and the per-axis interpolation weights.

    Args:
        points_t: [3, N] world coordinates in metres.
        inv_cell: 1 / cell edge of the level.
        mask: table size - 1 (the table size is a power of two).

    Returns:
        idx: [8, N] int64 slots, corner c = 4 * cz + 2 * cy + cx.
        axis_weights: [3, 2, N] weights of the lower and upper corner along x, y, z.
    """
    scaled = points_t * inv_cell
    lower = torch.floor(scaled)
    frac = scaled - lower
    cell = lower.long()
    x = cell[0] * PRIMES[0]
    y = cell[1] * PRIMES[1]
    z = cell[2] * PRIMES[2]
    xs = torch.stack([x, x + PRIMES[0]])
    ys = torch.stack([y, y + PRIMES[1]])
    zs = torch.stack([z, z + PRIMES[2]])
    # The low T bits of the int64 products equal those of instant-NGP's uint32 arithmetic.
    idx = (zs[:, None, None] ^ ys[None, :, None] ^ xs[None, None, :]).view(8, -1).bitwise_and_(mask)
    return idx, torch.stack([1 - frac, frac], 1)


def _corner_weights(axis_weights: Tensor) -> Tensor:
    """Trilinear weights [8, N] from per-axis weights [3, 2, N], in the corner order of `_corners`."""
    wx, wy, wz = axis_weights
    return (wz[:, None, None] * wy[None, :, None] * wx[None, None, :]).view(8, -1)


def _frac_grad(dots: Tensor, axis_weights: Tensor) -> Tensor:
    """Gradient [3, N] of the interpolated value w.r.t. the cell fractions, from the per-corner
    products <feature_c, grad_out> [8, N]."""
    d = dots.view(2, 2, 2, -1)
    wx, wy, wz = axis_weights
    gx = ((d[:, :, 1] - d[:, :, 0]) * (wz[:, None] * wy[None])).sum((0, 1))
    gy = ((d[:, 1] - d[:, 0]) * (wz[:, None] * wx[None])).sum((0, 1))
    gz = ((d[1] - d[0]) * (wy[:, None] * wx[None])).sum((0, 1))
    return torch.stack([gx, gy, gz])


def _expand(weights: Tensor, like: Tensor) -> Tensor:
    """Weights [8, N] broadcastable against gathered rows [8, N, ...]."""
    return weights.view(weights.shape + (1,) * (like.dim() - weights.dim()))


class _HashInterp(torch.autograd.Function):
    """Hash-grid lookup with trilinear interpolation and a hand-written backward.

    Levels are processed one at a time: each level's table and temporaries stay small enough for the
    caches, which measured faster on CPU than one gather over all levels at once. The backward
    recomputes the corner slots instead of keeping 8 indices per point and level.
    """

    @staticmethod
    def forward(ctx, points: Tensor, table: Tensor, inv_cells: tuple[float, ...]) -> Tensor:
        ctx.save_for_backward(points, table)
        ctx.inv_cells = inv_cells
        mask = table.shape[1] - 1
        points_t = points.t().contiguous()
        out = points.new_empty(points.shape[0], table.shape[0], table.shape[2])
        for level, inv_cell in enumerate(inv_cells):
            idx, axis_weights = _corners(points_t, inv_cell, mask)
            rows = _rows(table[level])
            gathered = rows.index_select(0, idx.view(-1)).view(8, -1, *rows.shape[1:])
            weights = _corner_weights(axis_weights)
            out[:, level] = _features((gathered * _expand(weights, gathered)).sum(0))
        return out.view(points.shape[0], -1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, Tensor | None, None]:
        points, table = ctx.saved_tensors
        need_points, need_table = ctx.needs_input_grad[:2]
        mask = table.shape[1] - 1
        points_t = points.t().contiguous()
        grad_levels = grad_out.reshape(points.shape[0], table.shape[0], table.shape[2]).transpose(0, 1)
        grad_levels = grad_levels.contiguous()
        grad_table = torch.zeros_like(table) if need_table else None
        grad_points = torch.zeros_like(points_t) if need_points else None
        for level, inv_cell in enumerate(ctx.inv_cells):
            idx, axis_weights = _corners(points_t, inv_cell, mask)
            grad = _rows(grad_levels[level])
            if need_table:
                src = _expand(_corner_weights(axis_weights), grad[None]) * grad[None]
                _rows(grad_table[level]).index_add_(0, idx.view(-1), src.view(-1, *grad.shape[1:]))
            if need_points:
                rows = _rows(table[level])
                gathered = rows.index_select(0, idx.view(-1)).view(8, -1, *rows.shape[1:])
                if gathered.is_complex():
                    dots = (gathered * grad.conj()).real
                else:
                    dots = (gathered * grad).sum(-1)
                grad_points += _frac_grad(dots, axis_weights) * inv_cell
        return (grad_points.t() if need_points else None), grad_table, None


def hash_interp(points: Tensor, table: Tensor, inv_cells: tuple[float, ...]) -> Tensor:
    """Features [N, L * F] of points [N, 3] from level tables [L, T, F] with cell edges ``1 / inv_cells``
    (the reference implementation; the engine has a faster Taichi one with the same signature)."""
    return _HashInterp.apply(points, table, inv_cells)


class HashGrid(torch.nn.Module):
    """Multiresolution hash encoding (instant-NGP) over unbounded world coordinates.

    A point's cell on level ``l`` is ``floor(x / cell_l)`` straight from its world coordinates in metres
    (any sign, no bounding box); the 8 corners of the cell are hashed into the level's table of
    ``2**log2_table_size`` entries (``(x * 1) ^ (y * 2654435761) ^ (z * 805459861)`` modulo the table
    size) and their features interpolated trilinearly. Every level is hashed, the coarse ones too:
    without a bounded domain there is no dense index, and coarse levels touch few vertices, so they
    rarely collide. Features start uniform in [-1e-4, 1e-4].

    Args:
        bound_size: extent in metres along which the coarsest level has ``base_resolution`` cells.
        levels: resolution levels L.
        features: features per level F.
        base_resolution: cells of the coarsest level along ``bound_size``.
        finest_cell: cell edge in metres of the finest level.
        log2_table_size: log2 of the table entries per level.
        interp: the lookup, ``(points, table, inv_cells) -> features`` (default `hash_interp`).
    """

    def __init__(
        self,
        bound_size: float,
        levels: int = 16,
        features: int = 2,
        base_resolution: int = 16,
        finest_cell: float = 0.02,
        log2_table_size: int = 16,
        interp: Callable[[Tensor, Tensor, tuple[float, ...]], Tensor] = hash_interp,
    ) -> None:
        super().__init__()
        self.interp = interp
        if not 1 <= log2_table_size <= 30:
            raise ValueError(f"log2_table_size must be in [1, 30], got {log2_table_size}")
        self.cell_sizes = level_cell_sizes(bound_size, levels, base_resolution, finest_cell)
        self.table = torch.nn.Parameter(
            torch.empty(levels, 2**log2_table_size, features).uniform_(-1e-4, 1e-4)
        )

    @property
    def out_dim(self) -> int:
        """Features per point, L * F."""
        return self.table.shape[0] * self.table.shape[2]

    def forward(self, points: Tensor) -> Tensor:
        """Encode points.

        Args:
            points: [N, 3] world coordinates in metres.

        Returns:
            [N, L * F] features, level-major (level 0 = coarsest).
        """
        if points.dim() != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be [N, 3], got {list(points.shape)}")
        points = points.to(self.table.dtype)
        return self.interp(points, self.table, tuple(1.0 / c for c in self.cell_sizes))

    def smoothness_loss(self, origin: Tensor, size: int = 32, spacing: float = 0.1) -> Tensor:
        """Hash smoothness L_smo: squared feature differences between lattice neighbours.

        The features are read on the lattice ``origin + spacing * (i, j, k)``, ``0 <= i, j, k < size``;
        the loss is the sum over the three axes of the squared differences of adjacent lattice points
        (all L * F features), divided by ``size**3``, as in the authors' code.

        Args:
            origin: [3] lattice corner in metres.
            size: lattice points per axis.
            spacing: lattice spacing in metres.
        """
        steps = torch.arange(size, device=self.table.device, dtype=self.table.dtype) * spacing
        lattice = torch.stack(torch.meshgrid(steps, steps, steps, indexing="ij"), -1)
        points = (lattice + origin.to(self.table.dtype)).view(-1, 3)
        feats = self(points).view(size, size, size, -1)
        tv_x = (feats[1:] - feats[:-1]).square().sum()
        tv_y = (feats[:, 1:] - feats[:, :-1]).square().sum()
        tv_z = (feats[:, :, 1:] - feats[:, :, :-1]).square().sum()
        return (tv_x + tv_y + tv_z) / size**3


class OneBlob(torch.nn.Module):
    """OneBlob encoding (Mueller et al. 2019) of points normalised to a bounding box.

    Each coordinate is mapped to ``u in [0, 1]`` by the box (and clamped), then encoded by a Gaussian
    kernel with ``sigma = 1 / bins`` centred at ``u`` and evaluated at the bin centres
    ``(j + 0.5) / bins``: ``exp(-(u - c_j)**2 / (2 sigma**2))`` (peak 1, no wrap-around; tiny-cuda-nn
    integrates a quartic kernel over each bin instead, a bump of the same width).

    Args:
        bound_min: [3] box corner in metres.
        bound_max: [3] opposite corner in metres.
        bins: bins per coordinate.
    """

    def __init__(self, bound_min: Tensor, bound_max: Tensor, bins: int = 16) -> None:
        super().__init__()
        bound_min = torch.as_tensor(bound_min, dtype=torch.float32)
        bound_max = torch.as_tensor(bound_max, dtype=torch.float32)
        if bound_min.shape != (3,) or bound_max.shape != (3,) or not bool((bound_max > bound_min).all()):
            raise ValueError("bound_min and bound_max must be [3] with bound_max > bound_min")
        self.bins = bins
        self.register_buffer("bound_min", bound_min)
        self.register_buffer("bound_max", bound_max)
        self.register_buffer("centres", (torch.arange(bins, dtype=torch.float32) + 0.5) / bins)

    @property
    def out_dim(self) -> int:
        """Features per point, 3 * bins."""
        return 3 * self.bins

    def forward(self, points: Tensor) -> Tensor:
        """Encode points.

        Args:
            points: [N, 3] world coordinates in metres.

        Returns:
            [N, 3 * bins], the x bins first, then y, then z.
        """
        u = ((points - self.bound_min) / (self.bound_max - self.bound_min)).clamp(0, 1)
        return _Blob.apply(u, self.centres, self.bins).flatten(-2)


class _Blob(torch.autograd.Function):
    """``exp(-0.5 z**2)`` [N, 3, bins] with ``z = (u - centres) * bins``, for u [N, 3]: computed in place,
    with a fused backward (bundle adjustment moves the points). On a mapping step's 65k points fresh
    [N, 3, bins] temporaries cost 4x the arithmetic (7.2 -> 1.5 ms on 2 threads); autograd's graph of the
    same expression spent 19 ms of a 145 ms full BA step on its products."""

    @staticmethod
    def forward(ctx, u: Tensor, centres: Tensor, bins: int) -> Tensor:  # type: ignore[override]
        out = (u[..., None] - centres).mul_(bins).square_().mul_(-0.5).exp_()
        ctx.save_for_backward(u, centres, out)
        ctx.bins = bins
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        u, centres, out = ctx.saved_tensors
        z = (u[..., None] - centres).mul_(ctx.bins)
        return (grad * out).mul_(z).sum(-1).mul_(-ctx.bins), None, None
