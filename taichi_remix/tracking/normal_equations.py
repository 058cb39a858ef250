"""The refinement's sums at one pose, in one kernel pass over the frame's points.

For each point the kernel reads the trilinear TSDF and its gradient at the transformed point and, with a
photometric reference, the grey-level residual against that frame and its Jacobian; it adds the Huber
costs, the weights of the points seen and the Gauss-Newton system ``J^T W J``, ``J^T W r`` of both terms.
:mod:`.refine` turns the sums into its normalised cost and system. One launch replaces a query, a
reference projection and a dozen NumPy passes per evaluation: on 640x480 frames the refinement took
a quarter of the tracking time that way.

Points are summed in fixed chunks, one thread each, and the chunks' sums are added in NumPy, so the
result does not depend on the thread count or the scheduling (a frame tracked twice gets the same pose).
"""

from dataclasses import dataclass

import numpy as np
import taichi as ti

from ..volume.query import trilinear
from ..volume.sparse import SparseVolume
from .photometric import PhotometricReference

CHUNK = 64
"""Points summed serially by one thread."""
TRIANGLE = [(a, b) for a in range(6) for b in range(a, 6)]
"""The upper triangle of a 6x6 system, in the order its entries are summed."""
ENTRIES = len(TRIANGLE)
SYSTEM = ENTRIES + 6
"""Sums of one term's system: the triangle of ``J^T W J`` and ``J^T W r``."""
# The row of sums a chunk writes: the TSDF term, then the grey-level term.
T_COST, T_KEPT, T_USABLE, T_SYSTEM = 0, 1, 2, 3
P_COST, P_SEEN, P_SYSTEM = 3 + SYSTEM, 4 + SYSTEM, 5 + SYSTEM
SUMS = 5 + 2 * SYSTEM


@dataclass(frozen=True)
class TermSums:
    """The sums of one term over the points: Huber cost, what counted (weight kept or points seen), points
    in the system, and the system ``H = J^T W J`` [6, 6], ``b = J^T W r`` [6]."""

    cost: float
    counted: float
    usable: int
    H: np.ndarray
    b: np.ndarray


@ti.func
def _huber(r, k):
    a = ti.abs(r)
    return 0.5 * a * a if a < k else k * (a - 0.5 * k)


@ti.func
def _add_system(out: ti.template(), c, base: ti.template(), J, w, r):
    for k in ti.static(range(ENTRIES)):
        out[c, base + k] += w * J[ti.static(TRIANGLE[k][0])] * J[ti.static(TRIANGLE[k][1])]
    for a in ti.static(range(6)):
        out[c, base + ENTRIES + a] += w * J[a] * r


@ti.kernel
def _sums(vol: ti.template(), photometric: ti.template(), points: ti.types.ndarray(), w2: ti.types.ndarray(),
          pose: ti.types.ndarray(), huber: ti.f64, channels: ti.types.ndarray(), ref_depth: ti.types.ndarray(),
          ref_pose: ti.types.ndarray(), values: ti.types.ndarray(), fx: ti.f64, fy: ti.f64, cx: ti.f64,
          cy: ti.f64, band: ti.f64, sigma: ti.f64, grey_huber: ti.f64, out: ti.types.ndarray()):
    R = ti.Matrix([[pose[i, j] for j in range(3)] for i in range(3)], ti.f64)
    t = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]], ti.f64)
    Rr = ti.Matrix([[ref_pose[i, j] for j in range(3)] for i in range(3)], ti.f64)
    tr = ti.Vector([ref_pose[0, 3], ref_pose[1, 3], ref_pose[2, 3]], ti.f64)
    n = points.shape[0]
    for c in range(out.shape[0]):
        for i in range(c * CHUNK, ti.min(n, (c + 1) * CHUNK)):
            rotated = R @ ti.Vector([points[i, 0], points[i, 1], points[i, 2]], ti.f64)
            world = rotated + t
            ok, tsdf, grad, _rgb, _jac = trilinear(vol, ti.cast(world, ti.f32), ti.f32, False)
            if ok:
                r = ti.cast(tsdf, ti.f64)
                out[c, T_COST] += w2[i] * _huber(r, huber)
                out[c, T_KEPT] += w2[i]
                if ti.abs(r) < 1.0:
                    g = ti.cast(grad, ti.f64)
                    J = ti.Vector([g[0], g[1], g[2], 0.0, 0.0, 0.0], ti.f64)
                    m = rotated.cross(g)  # d tsdf / d omega: a world point moves by delta + omega x (R p)
                    J[3], J[4], J[5] = m[0], m[1], m[2]
                    out[c, T_USABLE] += 1.0
                    _add_system(out, c, T_SYSTEM, J, w2[i] * huber / ti.max(ti.abs(r), huber), r)
            if ti.static(photometric):
                q = Rr.transpose() @ (world - tr)  # the reference camera's frame
                h, w = ref_depth.shape[0], ref_depth.shape[1]
                if q[2] > 1e-6:
                    u = fx * q[0] / q[2] + cx
                    v = fy * q[1] / q[2] + cy
                    if u >= 1 and u <= w - 2 and v >= 1 and v <= h - 2:
                        d = ti.cast(ref_depth[ti.cast(ti.round(v), ti.i32), ti.cast(ti.round(u), ti.i32)], ti.f64)
                        if d > 0 and ti.abs(d - q[2]) < band * q[2]:  # seen there, not occluded
                            u0, v0 = ti.cast(ti.floor(u), ti.i32), ti.cast(ti.floor(v), ti.i32)
                            a, b = u - u0, v - v0
                            s = ti.Vector([0.0, 0.0, 0.0], ti.f64)  # grey level, d/du, d/dv (bilinear)
                            for k in ti.static(range(3)):
                                s[k] = ((1 - b) * ((1 - a) * channels[v0, u0, k] + a * channels[v0, u0 + 1, k])
                                        + b * ((1 - a) * channels[v0 + 1, u0, k] + a * channels[v0 + 1, u0 + 1, k]))
                            r = (s[0] - values[i]) / sigma
                            z = q[2]
                            dq = ti.Vector([s[1] * fx / z, s[2] * fy / z, -(s[1] * fx * q[0] + s[2] * fy * q[1]) / (z * z)])
                            g = Rr @ dq / sigma  # d r / d world point
                            m = rotated.cross(g)
                            J = ti.Vector([g[0], g[1], g[2], m[0], m[1], m[2]], ti.f64)
                            out[c, P_COST] += _huber(r, grey_huber)
                            out[c, P_SEEN] += 1.0
                            _add_system(out, c, P_SYSTEM, J, grey_huber / ti.max(ti.abs(r), grey_huber), r)


def _term(row: np.ndarray, cost: int, counted: int, usable: int | None, system: int) -> TermSums:
    H = np.zeros((6, 6))
    for k, (a, b) in enumerate(TRIANGLE):
        H[a, b] = H[b, a] = row[system + k]
    points = int(round(row[usable])) if usable is not None else 0
    return TermSums(float(row[cost]), float(row[counted]), points, H, row[system + ENTRIES: system + SYSTEM].copy())


_NONE = np.zeros((1, 1, 3), np.float32), np.zeros((1, 1), np.float32), np.eye(4), np.zeros(1)


def refinement_sums(volume: SparseVolume, points: np.ndarray, w2: np.ndarray, pose: np.ndarray, huber: float,
                    reference: PhotometricReference | None = None, values: np.ndarray | None = None,
                    sigma: float = 1.0, grey_huber: float = 1.0) -> tuple[TermSums, TermSums | None]:
    """The TSDF term's sums over camera-frame ``points`` [M, 3] (squared weights ``w2``) at camera-to-world
    ``pose``, with Huber threshold ``huber`` (truncation units); with ``reference``, also the grey-level
    term's: residuals of the points' grey levels ``values`` [M] in units of ``sigma``, Huber threshold
    ``grey_huber``, for the points the reference sees (``counted``: how many)."""
    points = np.ascontiguousarray(points, np.float64)
    chunks = max(1, -(-len(points) // CHUNK))
    out = np.zeros((chunks, SUMS))
    channels, depth, ref_pose, grey = _NONE
    k, band = (1.0, 1.0, 0.0, 0.0), 0.0
    if reference is not None:
        channels, depth, grey = reference.channels, reference.depth, np.ascontiguousarray(values, np.float64)
        ref_pose = np.eye(4)
        ref_pose[:3, :3], ref_pose[:3, 3] = reference.rotation_t.T, reference.position
        intr = reference.intr
        k, band = (intr.fx, intr.fy, intr.cx, intr.cy), reference.occlusion_band
    if len(points):
        _sums(volume, reference is not None, points, np.ascontiguousarray(w2, np.float64),
              np.ascontiguousarray(pose, np.float64), float(huber), channels, depth, ref_pose, grey,
              *map(float, k), float(band), float(sigma), float(grey_huber), out)
    row = out.sum(axis=0)
    tsdf = _term(row, T_COST, T_KEPT, T_USABLE, T_SYSTEM)
    return tsdf, (_term(row, P_COST, P_SEEN, None, P_SYSTEM) if reference is not None else None)
