"""Ray casting a volume: depth, RGB and normals seen from a pose, by sphere tracing the TSDF.

Rays march only near surfaces: a first pass (:func:`_surface_ranges`) reads the allocated blocks' voxels
and keeps, per :data:`TILE` x :data:`TILE` pixel tile, the range of depths where its rays can meet a zero
crossing: every 2x2x2 voxel group holding an observed voxel behind a surface (TSDF <= 0) covers the tiles
and depths within reach of it. A ray starts at its tile's nearest depth and stops after the farthest; a
tile without such voxels casts no ray. Bounding each block by its corners instead (Open3D's
``VoxelBlockGrid.ray_cast`` estimates that range) started rays on average 35 cm in front of the first
allocated block at 2 cm voxels, and half of a ray's 17 steps crossed unallocated space; from the voxels
rays take 8.5 steps. The pass loops over the volume's block list (:attr:`~.sparse.SparseVolume.listed`),
not a struct-for over the tree (whose listing took 10 ms at 1 cm). 30 frames of the 640x480 room (Kinect
noise), one process: 89-90 -> 77-78 ms a cast at 1 cm, 78 -> 68-69 ms at 2 cm; 0.24 % of the pixels change
from hit to miss or back, along depth edges, as many each way and as close to the frame's depth.

In free space (the nearest voxel at TSDF 1) a step reads that voxel alone; nearer the surface it reads
the trilinear TSDF without its gradient (:func:`~.query.trilinear_value`), and steps as Open3D does, by
the TSDF times the truncation and at least a voxel. Gradient and colour are read once, at the hit. A
march on nearest voxels only was slower on noisy frames: their sign changes bracket no trilinear zero,
and the rays march on (the trilinear march took a 1 cm cast from 168 to 84 ms).
"""

from dataclasses import dataclass

import numpy as np
import taichi as ti

from ..geometry import Intrinsics
from .layout import BLOCK
from .query import nearest_voxel, trilinear, trilinear_value
from .sparse import SparseVolume

TILE = 8
"""Pixels per side of the tiles whose depth range the surface voxels bound."""

GROUP_REACH = 2.61
"""Voxels from a 2x2x2 group's centre within which a zero crossing that reads one of its voxels lies."""


@dataclass(frozen=True)
class RayCast:
    """One rendered view; pixels with no surface have depth 0, colour 0 and normal 0."""

    depth: np.ndarray
    """[H, W] float32 z-depth in metres."""
    rgb: np.ndarray
    """[H, W, 3] float32 colour in [0, 1] (zeros for a geometry-only volume)."""
    normals: np.ndarray
    """[H, W, 3] float32 unit world normals (pointing towards the camera side of the surface)."""


@ti.func
def _cover(z_lo: ti.template(), z_hi: ti.template(), umin, umax, vmin, vmax, lo, hi):
    """Widen to [lo, hi] the depth range of every tile that the pixel box [umin, umax] x [vmin, vmax] touches."""
    tiles_y, tiles_x = z_lo.shape[0], z_lo.shape[1]
    tx0 = ti.max(0, ti.cast(ti.floor(umin / TILE), ti.i32))
    tx1 = ti.min(tiles_x - 1, ti.cast(ti.floor(umax / TILE), ti.i32))
    ty0 = ti.max(0, ti.cast(ti.floor(vmin / TILE), ti.i32))
    ty1 = ti.min(tiles_y - 1, ti.cast(ti.floor(vmax / TILE), ti.i32))
    for ty, tx in ti.ndrange((ty0, ty1 + 1), (tx0, tx1 + 1)):
        # A plain read first: most tiles already hold a wider range, and atomics bounce between threads.
        if z_lo[ty, tx] > lo:
            ti.atomic_min(z_lo[ty, tx], lo)
        if z_hi[ty, tx] < hi:
            ti.atomic_max(z_hi[ty, tx], hi)


@ti.kernel
def _surface_ranges(vol: ti.template(), pose: ti.types.ndarray(), fx: ti.f32, fy: ti.f32, cx: ti.f32,
                    cy: ti.f32, near: ti.f32, far: ti.f32, z_lo: ti.types.ndarray(), z_hi: ti.types.ndarray()):
    """Per tile, a depth range [z_lo, z_hi] that holds every zero crossing its rays can meet: each 2x2x2 voxel
    group with an observed voxel at TSDF <= 0 covers the tiles and depths within :data:`GROUP_REACH` voxels
    of its centre (a crossing lies in a trilinear cell with such a corner, within 1.74 voxels of it, and
    the corner within 0.87 of the group's centre), with a voxel to spare in depth."""
    R = ti.Matrix([[pose[i, j] for j in range(3)] for i in range(3)])
    o = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]])
    reach = GROUP_REACH * vol.voxel_size
    margin = reach + vol.voxel_size
    for k in range(vol.n_listed[None]):
        origin = vol.listed[k] * BLOCK
        base = vol.slot(origin)
        p0 = R.transpose() @ (origin * vol.voxel_size - o)
        step = R.transpose() * vol.voxel_size
        for gi, gj, gl in ti.ndrange(BLOCK // 2, BLOCK // 2, BLOCK // 2):
            inside = 0
            for c in ti.static(range(8)):
                s = base + ti.Vector([2 * gi + (c >> 2), 2 * gj + ((c >> 1) & 1), 2 * gl + (c & 1)])
                if vol.fields.weight[s] > 0 and vol.fields.tsdf[s] <= 0.0:
                    inside = 1
            if inside:
                p = p0 + step @ (ti.Vector([gi, gj, gl]) * 2.0 + 0.5)
                # No crossing in front of the camera, or none within [near, far] along a ray: nothing to cover.
                if p.z + margin > 0 and p.norm() + margin >= near and p.z - margin <= far:
                    umin, umax, vmin, vmax = -1e9, 1e9, -1e9, 1e9  # near the camera plane: every tile
                    if p.z > 2.0 * reach:
                        # A point within `reach` of p projects within this many pixels of p's projection.
                        u = fx * p.x / p.z + cx
                        v = fy * p.y / p.z + cy
                        ru = reach * (fx + ti.abs(u - cx)) / (p.z - reach)
                        rv = reach * (fy + ti.abs(v - cy)) / (p.z - reach)
                        umin, umax, vmin, vmax = u - ru, u + ru, v - rv, v + rv
                    _cover(z_lo, z_hi, umin, umax, vmin, vmax, ti.max(p.z - margin, 0.0), p.z + margin)


@ti.kernel
def _raycast_kernel(vol: ti.template(), pose: ti.types.ndarray(), fx: ti.f32, fy: ti.f32, cx: ti.f32,
                    cy: ti.f32, near: ti.f32, far: ti.f32, z_lo: ti.types.ndarray(), z_hi: ti.types.ndarray(),
                    depth: ti.types.ndarray(), rgb: ti.types.ndarray(), normals: ti.types.ndarray()):
    R = ti.Matrix([[pose[i, j] for j in range(3)] for i in range(3)])
    o = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]])
    for v, u in ti.ndrange(depth.shape[0], depth.shape[1]):
        d_cam = ti.Vector([(u - cx) / fx, (v - cy) / fy, 1.0]).normalized()
        d = R @ d_cam
        t = ti.max(near, z_lo[v // TILE, u // TILE] / d_cam.z)
        t_end = ti.min(far, z_hi[v // TILE, u // TILE] / d_cam.z)
        prev_t = t
        prev_sdf = 1.0
        prev_valid = 0
        hit_t = -1.0
        while t <= t_end and hit_t < 0:
            x = o + d * t
            voxel = ti.floor(x * (1.0 / vol.voxel_size), ti.i32)
            block = vol.block_of(voxel)
            step = vol.voxel_size
            if not vol.in_window(block) or not ti.is_active(vol.fields.block_snode,
                                                             vol.slot(voxel) // 8):
                prev_valid = 0
                step = vol.block_size * 0.5  # skip unallocated space a half block at a time
            else:
                s = vol.slot(nearest_voxel(vol, x))
                if vol.fields.weight[s] > 0 and vol.fields.tsdf[s] >= 1.0:
                    # Free space: every view saw the nearest voxel (at most half a diagonal away) a
                    # truncation or more in front of the surface, so one read, not eight, bounds the step;
                    # 0.8 of that bound, as a projective distance along other rays overestimates.
                    prev_valid, prev_sdf, prev_t = 1, 1.0, t
                    step = ti.max(0.8 * (vol.trunc - 0.87 * vol.voxel_size), 0.5 * vol.voxel_size)
                else:
                    ok, sdf = trilinear_value(vol, x)
                    if ok:
                        if prev_valid and prev_sdf > 0 and sdf <= 0:
                            hit_t = prev_t + (t - prev_t) * prev_sdf / (prev_sdf - sdf)
                        prev_valid, prev_sdf, prev_t = 1, sdf, t
                        # Sphere tracing: |TSDF| * trunc bounds the distance to the surface (Open3D's
                        # step; at least a voxel, as the crossing is interpolated between samples).
                        step = ti.max(sdf * vol.trunc, vol.voxel_size)
                    else:
                        prev_valid = 0
            t += step
        depth[v, u] = 0.0
        for a in ti.static(range(3)):
            rgb[v, u, a] = 0.0
            normals[v, u, a] = 0.0
        if hit_t > 0:
            x = o + d * hit_t
            ok, _s, g, c, _j = trilinear(vol, x, ti.f32, True)
            if ok and g.norm() > 0:
                depth[v, u] = hit_t * d_cam.z
                n = g.normalized()
                for a in ti.static(range(3)):
                    rgb[v, u, a] = c[a]
                    normals[v, u, a] = n[a]


def raycast(vol: SparseVolume, intrinsics: Intrinsics, pose: np.ndarray, near: float = 0.1,
            far: float = 10.0) -> RayCast:
    """Render depth, RGB and normals of ``vol`` seen from camera-to-world ``pose``.

    Args:
        vol: the volume.
        intrinsics: the virtual camera.
        pose: 4x4 camera-to-world.
        near, far: ray range in metres along each ray.
    """
    h, w = intrinsics.height, intrinsics.width
    depth = np.zeros((h, w), np.float32)
    rgb = np.zeros((h, w, 3), np.float32)
    normals = np.zeros((h, w, 3), np.float32)
    tiles = ((h + TILE - 1) // TILE, (w + TILE - 1) // TILE)
    z_lo = np.full(tiles, np.inf, np.float32)
    z_hi = np.zeros(tiles, np.float32)
    pose32 = np.ascontiguousarray(pose, dtype=np.float32)
    k = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    _surface_ranges(vol, pose32, *k, near, far, z_lo, z_hi)
    _raycast_kernel(vol, pose32, *k, near, far, z_lo, z_hi, depth, rgb, normals)
    return RayCast(depth, rgb, normals)
