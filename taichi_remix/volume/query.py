"""Batched trilinear queries of a volume's TSDF and RGB with their spatial gradients, for torch.

:func:`query` takes and returns torch tensors without copies (they are passed to the Taichi kernel as
ndarray arguments) and is differentiable with respect to the points through :class:`TrilinearQuery`:
the kernel computes the analytic gradient of the trilinear interpolant in the forward pass and the
backward pass multiplies it with the incoming gradient. A point is valid when all 8 surrounding voxels
are observed (weight > 0); invalid points return TSDF 1, colour 0 and zero gradient (unless the query is
partial). Colour is interpolated over the voxels that observed one: a voxel fused only outside the
truncation band has a TSDF but no colour, and averaging its zero in would darken the band's edges.
"""

import functools

import taichi as ti
import torch

from ..backend import TAICHI_LOCK
from .layout import decode_tsdf
from .sparse import SparseVolume


PARTIAL_MIN_WEIGHT = 0.1
"""A partial query (:func:`query` with ``partial``) answers from the observed corners when they carry at
least this share of the trilinear weight."""


@ti.func
def trilinear(vol: ti.template(), x, real: ti.template(), with_color: ti.template()):
    """(valid, tsdf, d tsdf / dx [3], rgb [3], d rgb / dx [3x3]) at world point ``x`` (vector of ``real``).

    Colour and its Jacobian are computed only when ``with_color`` (and the volume has colour).
    """
    return trilinear_over(vol, x, real, with_color, False)


@ti.func
def trilinear_over(vol: ti.template(), x, real: ti.template(), with_color: ti.template(), partial: ti.template()):
    """:func:`trilinear`; with ``partial``, a point with some corners unobserved (still not valid) gets the
    trilinear interpolant renormalised over its observed corners, and its gradient, when they carry at
    least :data:`PARTIAL_MIN_WEIGHT` of the weight. Colour is always renormalised over the corners that
    observed a colour (colour is fused inside the truncation band only), when they carry that share."""
    g = x * (1.0 / vol.voxel_size)
    base = ti.floor(g, ti.i32)
    f = g - base
    valid = 1
    tsdf = ti.cast(0.0, real)
    grad = ti.Vector.zero(real, 3)
    rgb = ti.Vector.zero(real, 3)
    jac = ti.Matrix.zero(real, 3, 3)
    wsum = ti.cast(0.0, real)
    dwsum = ti.Vector.zero(real, 3)
    csum = ti.cast(0.0, real)
    dcsum = ti.Vector.zero(real, 3)
    for c in ti.static(range(8)):
        off = ti.Vector([(c >> 2) & 1, (c >> 1) & 1, c & 1])
        voxel = base + off
        s = vol.slot(voxel)
        if vol.in_window(vol.block_of(voxel)) and vol.fields.weight[s] > 0:
            wa = ti.Vector([f[a] if off[a] else 1.0 - f[a] for a in ti.static(range(3))])
            sgn = ti.Vector([1.0 if off[a] else -1.0 for a in ti.static(range(3))])
            w = wa[0] * wa[1] * wa[2]
            dw = ti.Vector([sgn[0] * wa[1] * wa[2], sgn[1] * wa[0] * wa[2], sgn[2] * wa[0] * wa[1]])
            dw /= vol.voxel_size
            value = ti.cast(vol.fields.tsdf[s], real)
            tsdf += w * value
            grad += dw * value
            wsum += w
            dwsum += dw
            if ti.static(vol.with_color and with_color):
                if vol.fields.color_weight[s] > 0:
                    col = ti.cast(vol.fields.color[s], real)
                    rgb += w * col
                    jac += col.outer_product(dw)
                    csum += w
                    dcsum += dw
        else:
            valid = 0
    if ti.static(vol.with_color and with_color):
        if csum >= PARTIAL_MIN_WEIGHT:  # over the voxels that observed a colour
            rgb /= csum
            jac = (jac - rgb.outer_product(dcsum)) / csum
    if not valid:
        if ti.static(partial):
            if wsum >= PARTIAL_MIN_WEIGHT:
                tsdf /= wsum
                grad = (grad - tsdf * dwsum) / wsum
            else:
                tsdf = 1.0
                grad = ti.Vector.zero(real, 3)
                rgb = ti.Vector.zero(real, 3)
                jac = ti.Matrix.zero(real, 3, 3)
        else:
            tsdf = 1.0
            grad = ti.Vector.zero(real, 3)
            rgb = ti.Vector.zero(real, 3)
            jac = ti.Matrix.zero(real, 3, 3)
    return valid, tsdf, grad, rgb, jac


@ti.func
def trilinear_value(vol: ti.template(), x):
    """(valid, TSDF) of :func:`trilinear` at world point ``x`` (f32) without its gradient, a third less work."""
    g = x * (1.0 / vol.voxel_size)
    base = ti.floor(g, ti.i32)
    f = g - base
    tsdf = 0.0
    valid = vol.in_window(vol.block_of(base)) and vol.in_window(vol.block_of(base + 1))  # a box of blocks
    if valid:
        for c in ti.static(range(8)):
            off = ti.Vector([(c >> 2) & 1, (c >> 1) & 1, c & 1])
            s = vol.slot(base + off)
            w = 1.0
            for a in ti.static(range(3)):
                w *= f[a] if off[a] else 1.0 - f[a]
            if vol.fields.weight[s] > 0:
                tsdf += w * vol.fields.tsdf[s]
            else:
                valid = 0
    if not valid:
        tsdf = 1.0
    return valid, tsdf


@ti.func
def trilinear_tsdf(vol: ti.template(), x):
    """(valid, TSDF) trilinear at world point ``x`` (f32), without gradients: from the 8-bit nearest codes
    when the volume has them (the TSDF to within 1 / (2 * ``CODE_SCALE``)), else :func:`trilinear_value`."""
    valid = 1
    tsdf = 0.0
    if ti.static(vol.nearest_codes):
        g = x * (1.0 / vol.voxel_size)
        base = ti.floor(g, ti.i32)
        f = g - base
        for c in ti.static(range(8)):
            off = ti.Vector([(c >> 2) & 1, (c >> 1) & 1, c & 1])
            code = ti.cast(vol.nearest_code(base + off), ti.i32)
            w = 1.0
            for a in ti.static(range(3)):
                w *= f[a] if off[a] else 1.0 - f[a]
            tsdf += w * decode_tsdf(code)
            if code == 0:
                valid = 0
        if not valid:
            tsdf = 1.0
    else:
        valid, tsdf = trilinear_value(vol, x)
    return valid, tsdf


@functools.cache
def _query_kernel(real, partial: bool, gradients: bool):
    """The query kernel; without ``gradients`` it writes no gradient and the compiler drops their arithmetic
    (the mapping step's 120k coarse-grid points need none: 1.8x less time)."""
    @ti.kernel
    def kernel(vol: ti.template(), points: ti.types.ndarray(), tsdf: ti.types.ndarray(),
               grad: ti.types.ndarray(), rgb: ti.types.ndarray(), jac: ti.types.ndarray(),
               valid: ti.types.ndarray()):
        for i in range(points.shape[0]):
            x = ti.Vector([points[i, 0], points[i, 1], points[i, 2]], dt=real)
            ok, t, g, c, J = trilinear_over(vol, x, real, True, partial)
            valid[i] = ok
            tsdf[i] = t
            for a in ti.static(range(3)):
                if ti.static(gradients):
                    grad[i, a] = g[a]
                if ti.static(vol.with_color):
                    rgb[i, a] = c[a]
                    if ti.static(gradients):
                        for b in ti.static(range(3)):
                            jac[i, a, b] = J[a, b]
    return kernel


_REAL = {torch.float32: ti.f32, torch.float64: ti.f64}


def query_with_gradients(vol: SparseVolume, points: torch.Tensor, partial: bool = False, gradients: bool = True):
    """Raw trilinear query: (tsdf [N], grad [N, 3] | None, rgb [N, 3] | None, jac [N, 3, 3] | None, valid [N]
    bool).

    Args:
        vol: the volume.
        points: [N, 3] float32 or float64 world metres, contiguous, on the volume's device.
        partial: answer invalid points from their observed corners (:func:`trilinear_over`).
        gradients: also the TSDF's gradient and the colour's Jacobian (else both None).
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got {tuple(points.shape)}")
    if points.dtype not in _REAL:
        raise ValueError(f"points must be float32 or float64, got {points.dtype}")
    points = points.detach().contiguous()
    n, opts = points.shape[0], {"dtype": points.dtype, "device": points.device}
    tsdf = torch.empty(n, **opts)
    grad = torch.empty(n if gradients else 1, 3, **opts)
    rgb = torch.empty(n, 3, **opts) if vol.with_color else torch.empty(1, 3, **opts)
    jac = torch.empty(n if vol.with_color and gradients else 1, 3, 3, **opts)
    valid = torch.empty(n, dtype=torch.int32, device=points.device)
    if n:
        kernel = _query_kernel(_REAL[points.dtype], bool(partial), bool(gradients))
        with TAICHI_LOCK:  # the mapping thread queries the coarse grid beside the tracking thread
            kernel(vol, points, tsdf, grad, rgb, jac, valid)
    if not vol.with_color:
        rgb = jac = None
    if not gradients:
        grad = jac = None
    return tsdf, grad, rgb, jac, valid.bool()


class TrilinearQuery(torch.autograd.Function):
    """tsdf, rgb, valid = TrilinearQuery.apply(points, vol, partial); differentiable in ``points``."""

    @staticmethod
    def forward(ctx, points: torch.Tensor, vol: SparseVolume, partial: bool):  # type: ignore[override]
        tsdf, grad, rgb, jac, valid = query_with_gradients(vol, points, partial, gradients=ctx.needs_input_grad[0])
        if grad is not None:
            ctx.save_for_backward(grad, jac if jac is not None else grad.new_zeros(0))
        ctx.mark_non_differentiable(valid)
        if rgb is None:
            rgb = points.new_zeros(points.shape[0], 3)
        return tsdf, rgb, valid

    @staticmethod
    def backward(ctx, g_tsdf, g_rgb, g_valid):  # type: ignore[override]
        grad, jac = ctx.saved_tensors
        g_points = g_tsdf[:, None] * grad
        if g_rgb is not None and jac.numel():
            g_points = g_points + torch.einsum("nc,ncd->nd", g_rgb, jac)
        return g_points, None, None


def query(vol: SparseVolume, points: torch.Tensor, partial: bool = False
          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Trilinear TSDF [N] (truncation units), RGB [N, 3] and validity [N] at world ``points`` [N, 3].

    Differentiable with respect to ``points`` (float32 or float64 torch tensor on the volume's device).
    ``partial``: an invalid point with enough observed corners reads their renormalised interpolant
    (:func:`trilinear_over`) instead of TSDF 1 and colour 0.
    """
    return TrilinearQuery.apply(points, vol, partial)


@ti.func
def nearest_voxel(vol: ti.template(), x):
    """The index of the voxel nearest world point ``x`` (a product and a floor per axis: ``ti.round`` of a
    quotient made the tracker's scoring about 6 % slower; ties go up)."""
    return ti.floor(x * (1.0 / vol.voxel_size) + 0.5, ti.i32)


@ti.func
def nearest_tsdf(vol: ti.template(), x):
    """(observed, TSDF) of the voxel nearest world point ``x``; TSDF 1 where unobserved.

    A volume with nearest codes answers from them (the TSDF to within 1 / (2 * ``CODE_SCALE``)).
    """
    voxel = nearest_voxel(vol, x)
    ok = 0
    value = 1.0
    if ti.static(vol.nearest_codes):
        code = ti.cast(vol.nearest_code(voxel), ti.i32)
        ok = code > 0
        if ok:
            value = decode_tsdf(code)
    else:
        ok = vol.is_observed(voxel)
        if ok:
            value = vol.fields.tsdf[vol.slot(voxel)]
    return ok, value


@ti.kernel
def _nearest_kernel(vol: ti.template(), points: ti.types.ndarray(), tsdf: ti.types.ndarray(),
                    valid: ti.types.ndarray()):
    for i in range(points.shape[0]):
        ok, value = nearest_tsdf(vol, ti.Vector([points[i, 0], points[i, 1], points[i, 2]], dt=ti.f32))
        valid[i] = ok
        tsdf[i] = value


def nearest(vol: SparseVolume, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """TSDF [N] of the voxel nearest each point and its validity [N] (the tracker's cheap lookup)."""
    points = points.detach().to(torch.float32).contiguous()
    tsdf = torch.empty(points.shape[0], dtype=torch.float32, device=points.device)
    valid = torch.empty(points.shape[0], dtype=torch.int32, device=points.device)
    if points.shape[0]:
        _nearest_kernel(vol, points, tsdf, valid)
    return tsdf, valid.bool()


__all__ = ["TrilinearQuery", "nearest", "nearest_tsdf", "query", "query_with_gradients", "trilinear",
           "trilinear_tsdf", "trilinear_value"]
