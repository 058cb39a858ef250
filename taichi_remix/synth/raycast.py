"""Vectorised ray casting of a scene's analytic primitives into exact depth, colour and normals.

Per frame, each primitive is tested only against the pixels of its projected bounding box (the whole
image when the box reaches behind the camera), and against none when it lies behind; a z-buffer keeps
the nearest hit. Colours are then evaluated once per pixel, primitive by primitive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import Intrinsics, pixel_rays
from .scene import Scene
from .texture import surface_color

_NEAR = 1e-3  # a bounding-box corner closer than this to the camera plane disables screen culling


@dataclass(frozen=True)
class Render:
    """One rendered frame.

    Attributes:
        depth: [H, W] float64 z-depth in metres, 0 where no surface is hit.
        rgb: [H, W, 3] float64 colours in [0, 1] (black where nothing is hit).
        normals: [H, W, 3] float64 world unit normals (0 where nothing is hit).
        prim: [H, W] int32 index of the primitive seen in ``scene.primitives``, -1 for none.
    """

    depth: np.ndarray
    rgb: np.ndarray
    normals: np.ndarray
    prim: np.ndarray


class Renderer:
    """Renders ``scene`` through a pinhole camera of intrinsics ``intr``."""

    def __init__(self, scene: Scene, intr: Intrinsics):
        self.scene = scene
        self.intr = intr
        # Directions with camera z = 1, so the ray parameter of a hit is its z-depth.
        self.rays = np.ascontiguousarray(np.moveaxis(pixel_rays(intr), -1, 0))  # [3, H, W]

    def _screen_boxes(self, pose: np.ndarray) -> list[tuple[slice, slice] | None]:
        """Per primitive, the pixel rectangle that can see it (None: it cannot be seen)."""
        intr = self.intr
        cam = (self.scene.corners - pose[:3, 3]) @ pose[:3, :3]  # [P, 8, 3] camera coordinates
        z = cam[..., 2]
        full = (slice(0, intr.height), slice(0, intr.width))
        out: list[tuple[slice, slice] | None] = []
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intr.fx * cam[..., 0] / z + intr.cx
            v = intr.fy * cam[..., 1] / z + intr.cy
        for k in range(len(cam)):
            if (z[k] <= 0).all():
                out.append(None)
            elif (z[k] <= _NEAR).any():
                out.append(full)
            else:
                # Pixel centres sit at integers: the rectangle covers every centre inside the hull.
                u0, u1 = max(0, math.ceil(u[k].min())), min(intr.width, math.floor(u[k].max()) + 1)
                v0, v1 = max(0, math.ceil(v[k].min())), min(intr.height, math.floor(v[k].max()) + 1)
                out.append((slice(v0, v1), slice(u0, u1)) if u0 < u1 and v0 < v1 else None)
        return out

    def render(self, pose: np.ndarray) -> Render:
        """Render the view of the camera-to-world ``pose`` (4x4)."""
        h, w = self.intr.height, self.intr.width
        rot, origin = pose[:3, :3], pose[:3, 3]
        d = np.einsum("ij,jhw->ihw", rot, self.rays)
        zbuf = np.full((h, w), np.inf)
        prim = np.full((h, w), -1, dtype=np.int32)
        for k, rect in enumerate(self._screen_boxes(pose)):
            if rect is None:
                continue
            t = self.scene.primitives[k].intersect(origin, d[0][rect], d[1][rect], d[2][rect])
            z_view = zbuf[rect]
            nearer = t < z_view
            z_view[nearer] = t[nearer]
            prim[rect][nearer] = k

        depth = np.where(prim >= 0, zbuf, 0.0)
        rgb = np.zeros((h * w, 3))
        normals = np.zeros((h * w, 3))
        flat = prim.ravel()
        order = np.argsort(flat, kind="stable")
        ids, starts = np.unique(flat[order], return_index=True)
        for k, pix in zip(ids, np.split(order, starts[1:])):
            if k < 0:
                continue
            p = origin + depth.ravel()[pix, None] * d.reshape(3, -1)[:, pix].T
            obj = self.scene.primitives[k]
            q = obj.local(p)
            n_local = obj.local_normals(q)
            n_world = n_local @ obj.rot.T
            normals[pix] = n_world
            rgb[pix] = surface_color(obj.material, q, n_local, n_world)
        return Render(depth, rgb.reshape(h, w, 3), normals.reshape(h, w, 3), prim)
