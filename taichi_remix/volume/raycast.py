"""Ray casting a volume: depth, RGB and normals seen from a pose, by sphere tracing the TSDF."""

from dataclasses import dataclass

import numpy as np
import taichi as ti

from ..geometry import Intrinsics
from .query import trilinear
from .sparse import SparseVolume


@dataclass(frozen=True)
class RayCast:
    """One rendered view; pixels with no surface have depth 0, colour 0 and normal 0."""

    depth: np.ndarray
    """[H, W] float32 z-depth in metres."""
    rgb: np.ndarray
    """[H, W, 3] float32 colour in [0, 1] (zeros for a geometry-only volume)."""
    normals: np.ndarray
    """[H, W, 3] float32 unit world normals (pointing towards the camera side of the surface)."""


@ti.kernel
def _raycast_kernel(vol: ti.template(), pose: ti.types.ndarray(), fx: ti.f32, fy: ti.f32, cx: ti.f32,
                    cy: ti.f32, near: ti.f32, far: ti.f32, depth: ti.types.ndarray(),
                    rgb: ti.types.ndarray(), normals: ti.types.ndarray()):
    R = ti.Matrix([[pose[i, j] for j in range(3)] for i in range(3)])
    o = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]])
    for v, u in ti.ndrange(depth.shape[0], depth.shape[1]):
        d_cam = ti.Vector([(u - cx) / fx, (v - cy) / fy, 1.0]).normalized()
        d = R @ d_cam
        t = near
        prev_t = near
        prev_sdf = 1.0
        prev_valid = 0
        hit_t = -1.0
        while t < far and hit_t < 0:
            x = o + d * t
            voxel = ti.floor(x / vol.voxel_size, ti.i32)
            block = vol.block_of(voxel)
            step = vol.voxel_size
            if not vol.in_window(block) or not ti.is_active(vol.fields.block_snode,
                                                             vol.slot(voxel) // 8):
                prev_valid = 0
                step = vol.block_size * 0.5  # skip unallocated space a half block at a time
            else:
                ok, sdf, _g, _c, _j = trilinear(vol, x, ti.f32, False)
                if ok:
                    if prev_valid and prev_sdf > 0 and sdf <= 0:
                        hit_t = prev_t + (t - prev_t) * prev_sdf / (prev_sdf - sdf)
                    prev_valid, prev_sdf, prev_t = 1, sdf, t
                    # Sphere tracing: |TSDF| * trunc is a lower bound on the distance to the surface.
                    step = ti.max(0.8 * sdf * vol.trunc, 0.5 * vol.voxel_size)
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
    _raycast_kernel(vol, np.ascontiguousarray(pose, dtype=np.float32), intrinsics.fx, intrinsics.fy,
                    intrinsics.cx, intrinsics.cy, near, far, depth, rgb, normals)
    return RayCast(depth, rgb, normals)
