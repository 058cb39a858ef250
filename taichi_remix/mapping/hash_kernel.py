"""The hash-grid lookup of :class:`~nn.encoding.HashGrid` as Taichi kernels (forward and backward).

Same arithmetic as the PyTorch reference (``nn.encoding.hash_interp``, which the tests compare it
with): cell ``floor(x / cell_l)`` in float32, the instant-NGP hash (whose low bits equal the
reference's int64 products), trilinear weights of the 8 corners. One kernel launch covers every point
and level, where the reference runs a dozen torch operations per level: on 2 CPU threads a mapping
step's lookups (120k points x 16 levels, forward and backward) took about 230 ms in PyTorch and 50-70
ms here. The forward runs one thread per point; the backward to the table one thread per level
(no atomics, and a ray's consecutive samples, which share cells, are summed before they are written);
the backward to the points (bundle adjustment) one thread per point. Level loops are not unrolled:
unrolled, the kernels took 20-55 s to compile.

Tensors go to the kernels as ndarray arguments (no copies). Every launch runs under
:data:`~taichi_remix.backend.TAICHI_LOCK`, as all Taichi work beside the tracking thread must.
"""

import functools

import taichi as ti
import torch
from torch import Tensor

from ..backend import TAICHI_LOCK
from ..nn.encoding import PRIMES
from ..profiling import section



@ti.func
def _slot(c: ti.template(), cell, mask):
    """Table slot of corner ``c`` (4 cz + 2 cy + cx) of the cell with lower corner ``cell`` (i32 x3).

    The products are taken in 64 bits (a 32-bit coordinate times a 32-bit prime cannot overflow there, so
    debug mode's overflow checks stay quiet); their low bits are those of the uint32 hash."""
    x = ti.cast(ti.cast(cell[0] + (c & 1), ti.u32), ti.u64)
    y = ti.cast(ti.cast(cell[1] + ((c >> 1) & 1), ti.u32), ti.u64) * ti.u64(PRIMES[1])
    z = ti.cast(ti.cast(cell[2] + ((c >> 2) & 1), ti.u32), ti.u64) * ti.u64(PRIMES[2])
    return ti.cast((x ^ y ^ z) & ti.cast(mask, ti.u64), ti.i32)


@ti.func
def _cell(points: ti.types.ndarray(), i, inv_cell):
    """Lower cell corner (i32 x3) and the fractions (f32 x3) of point ``i`` on a level."""
    g = ti.Vector([points[i, 0] * inv_cell, points[i, 1] * inv_cell, points[i, 2] * inv_cell])
    lower = ti.floor(g)
    return ti.cast(lower, ti.i32), g - lower


@ti.func
def _corner_weight(c: ti.template(), f):
    wx = f[0] if c & 1 else 1.0 - f[0]
    wy = f[1] if (c >> 1) & 1 else 1.0 - f[1]
    wz = f[2] if (c >> 2) & 1 else 1.0 - f[2]
    return wx * wy * wz


@functools.cache
def _kernels(levels: int, features: int):
    """(forward, backward to the table, backward to the points) for tables [levels, T, features].

    Tables, features and their gradients are read as arrays of ``features``-vectors (a table [L, T, F] as
    [L, T] vectors, features [N, L * F] as [N, L]): a corner's features are one load or store, not F.
    On a lite step's 65k points the forward and both backwards took a fifth less time (74-88 against 60-71
    ms: medians of 25 alternating rounds in one process, two runs), with bit-identical features and
    gradients."""
    vec = ti.types.vector(features, ti.f32)
    tables = ti.types.ndarray(dtype=vec, ndim=2)

    @ti.func
    def _row(acc: ti.template(), c: ti.template()):
        """Row ``c`` of the [8, features] accumulator as a vector."""
        return vec([acc[c, k] for k in ti.static(range(features))])

    @ti.kernel
    def forward(points: ti.types.ndarray(), table: tables, inv_cells: ti.types.ndarray(), out: tables):
        mask = ti.cast(table.shape[1] - 1, ti.u32)
        for i in range(points.shape[0]):  # a point's row of features at once
            for level in range(levels):  # not unrolled: 16 unrolled levels took 20 s to compile
                cell, f = _cell(points, i, inv_cells[level])
                acc = vec(0.0)
                for c in ti.static(range(8)):
                    acc += _corner_weight(c, f) * table[level, _slot(c, cell, mask)]
                out[i, level] = acc

    @ti.kernel
    def backward_table(points: ti.types.ndarray(), grad_out: tables, inv_cells: ti.types.ndarray(),
                       grad_table: tables):
        # One thread per level table, so no atomics; the samples of a ray come one after another and
        # mostly share their cell on all but the finest levels, so the gradients of a run of points in one
        # cell are summed in registers and written once (half the time of a write per point).
        mask = ti.cast(grad_table.shape[1] - 1, ti.u32)
        ti.loop_config(block_dim=1)
        for level in range(levels):
            inv = inv_cells[level]
            run = ti.Vector([0, 0, 0])
            acc = ti.Matrix.zero(ti.f32, 8, features)
            started = 0
            for i in range(points.shape[0]):
                cell, f = _cell(points, i, inv)
                if started and (cell != run).any():
                    for c in ti.static(range(8)):
                        s = _slot(c, run, mask)
                        grad_table[level, s] = grad_table[level, s] + _row(acc, c)  # not +=: an atomic
                    acc = ti.Matrix.zero(ti.f32, 8, features)
                run = cell
                started = 1
                g = grad_out[i, level]
                for c in ti.static(range(8)):
                    w = _corner_weight(c, f)
                    for k in ti.static(range(features)):
                        acc[c, k] += w * g[k]
            if started:
                for c in ti.static(range(8)):
                    s = _slot(c, run, mask)
                    grad_table[level, s] = grad_table[level, s] + _row(acc, c)

    @ti.kernel
    def backward_points(points: ti.types.ndarray(), table: tables, grad_out: tables,
                        inv_cells: ti.types.ndarray(), grad_points: ti.types.ndarray()):
        mask = ti.cast(table.shape[1] - 1, ti.u32)
        for i in range(points.shape[0]):
            g = ti.Vector.zero(ti.f32, 3)
            for level in range(levels):
                cell, f = _cell(points, i, inv_cells[level])
                grad = grad_out[i, level]
                for c in ti.static(range(8)):
                    dot = table[level, _slot(c, cell, mask)].dot(grad)
                    for a in ti.static(range(3)):  # d weight / d fraction along axis a
                        d = 1.0
                        for b in ti.static(range(3)):
                            if ti.static(b == a):
                                d *= 1.0 if (c >> b) & 1 else -1.0
                            else:
                                d *= f[b] if (c >> b) & 1 else 1.0 - f[b]
                        g[a] += d * dot * inv_cells[level]
            for a in ti.static(range(3)):
                grad_points[i, a] = g[a]

    return forward, backward_table, backward_points


class TaichiHashInterp(torch.autograd.Function):
    """``TaichiHashInterp.apply(points [N, 3], table [L, T, F], inv_cells)`` -> features [N, L * F]."""

    @staticmethod
    def forward(ctx, points: Tensor, table: Tensor, inv_cells: tuple[float, ...]) -> Tensor:  # type: ignore[override]
        points = points.detach().float().contiguous()
        inv = torch.tensor(inv_cells, dtype=torch.float32, device=points.device)
        ctx.save_for_backward(points, table, inv)
        levels, features = table.shape[0], table.shape[2]
        out = points.new_empty(points.shape[0], levels * features)
        if points.shape[0]:
            with section("hash grid"), TAICHI_LOCK:
                _kernels(levels, features)[0](points, table.detach().contiguous(), inv,
                                              out.view(-1, levels, features))
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        points, table, inv = ctx.saved_tensors
        need_points, need_table = ctx.needs_input_grad[:2]
        levels, features = table.shape[0], table.shape[2]
        grad_out = grad_out.float().contiguous().view(-1, levels, features)
        _, backward_table, backward_points = _kernels(levels, features)
        grad_table = torch.zeros_like(table) if need_table else None
        grad_points = torch.zeros_like(points) if need_points else None
        if points.shape[0]:
            with section("hash grid"), TAICHI_LOCK:
                if need_table:
                    backward_table(points, grad_out, inv, grad_table)
                if need_points:
                    backward_points(points, table.detach().contiguous(), grad_out, inv, grad_points)
        return grad_points, grad_table, None


def taichi_hash_interp(points: Tensor, table: Tensor, inv_cells: tuple[float, ...]) -> Tensor:
    """The hash-grid lookup (``HashGrid.interp``) through the Taichi kernels."""
    return TaichiHashInterp.apply(points, table, inv_cells)
