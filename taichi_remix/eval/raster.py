"""A Taichi triangle-mesh rasterizer: exact z-depth and vertex colours seen from a pinhole camera.

Used to render a reconstructed mesh at the estimated poses (rendering metrics), ground-truth depth from
a ground-truth mesh (culling for mesh metrics), and RGB-D sequences from a coloured mesh.

One thread per triangle walks the pixel centres of its screen bounding box (pixel (u, v) covers
[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5), its centre at integers). A first pass keeps the nearest z per
pixel with ``ti.atomic_min``; a second pass recomputes every fragment with the same function and writes
the colour where its z equals the buffer. Depth and colour are interpolated perspective-correctly (1/z
and colour/z are linear in screen space). Both faces of a triangle are drawn (no back-face culling).
Triangles with a vertex nearer than ``near`` to the camera plane are skipped whole (there is no
clipping), so a mesh seen from very close can show holes there.
"""

import numpy as np
import taichi as ti

from ..backend import TAICHI_LOCK
from ..geometry import Intrinsics

GREY = 0.5  # the colour of a mesh given without vertex colours


@ti.kernel
def _to_camera(vertices: ti.types.ndarray(), world_to_cam: ti.types.ndarray(), cam: ti.types.ndarray()):
    R = ti.Matrix([[world_to_cam[i, j] for j in range(3)] for i in range(3)])
    t = ti.Vector([world_to_cam[0, 3], world_to_cam[1, 3], world_to_cam[2, 3]])
    for k in range(vertices.shape[0]):
        p = R @ ti.Vector([vertices[k, 0], vertices[k, 1], vertices[k, 2]]) + t
        for a in ti.static(range(3)):
            cam[k, a] = p[a]


@ti.func
def _area(S):
    """Twice the signed area of the screen triangle ``S``."""
    return (S[0, 1] - S[0, 0]) * (S[1, 2] - S[1, 0]) - (S[0, 2] - S[0, 0]) * (S[1, 1] - S[1, 0])


@ti.func
def _face(cam: ti.template(), faces: ti.template(), f: ti.i32, fx: ti.f32, fy: ti.f32, cx: ti.f32, cy: ti.f32,
          near: ti.f32):
    """Whether face ``f`` is drawn (every corner at z >= near, a non-zero screen area), its camera-frame
    corners (columns of P) and their pixel coordinates (columns of S: u, v)."""
    P = ti.Matrix([[cam[faces[f, j], i] for j in range(3)] for i in range(3)])
    drawn = P[2, 0] >= near and P[2, 1] >= near and P[2, 2] >= near
    S = ti.Matrix.zero(ti.f32, 2, 3)
    if drawn:
        S = ti.Matrix([[fx * P[0, j] / P[2, j] + cx for j in range(3)],
                       [fy * P[1, j] / P[2, j] + cy for j in range(3)]])
        drawn = _area(S) != 0
    return drawn, P, S


@ti.func
def _bounds(S, width: ti.i32, height: ti.i32):
    """The pixel rectangle [u0, u1) x [v0, v1) whose centres can lie in the screen triangle ``S``."""
    u0 = ti.max(ti.cast(ti.ceil(ti.min(S[0, 0], S[0, 1], S[0, 2])), ti.i32), 0)
    u1 = ti.min(ti.cast(ti.floor(ti.max(S[0, 0], S[0, 1], S[0, 2])), ti.i32) + 1, width)
    v0 = ti.max(ti.cast(ti.ceil(ti.min(S[1, 0], S[1, 1], S[1, 2])), ti.i32), 0)
    v1 = ti.min(ti.cast(ti.floor(ti.max(S[1, 0], S[1, 1], S[1, 2])), ti.i32) + 1, height)
    return u0, u1, v0, v1


@ti.func
def _fragment(S, P, u: ti.i32, v: ti.i32):
    """Whether pixel centre (u, v) lies in the screen triangle ``S``, its z and its perspective-correct
    barycentric weights. Both passes call this, so a fragment's z is bit-identical in each."""
    x, y = ti.cast(u, ti.f32), ti.cast(v, ti.f32)
    area = _area(S)
    b1 = ((x - S[0, 0]) * (S[1, 2] - S[1, 0]) - (S[0, 2] - S[0, 0]) * (y - S[1, 0])) / area
    b2 = ((S[0, 1] - S[0, 0]) * (y - S[1, 0]) - (x - S[0, 0]) * (S[1, 1] - S[1, 0])) / area
    b0 = 1.0 - b1 - b2
    # Edges are inclusive: a centre on an edge shared by two triangles is drawn by both, never by none.
    inside = b0 >= 0 and b1 >= 0 and b2 >= 0
    w = ti.Vector([b0 / P[2, 0], b1 / P[2, 1], b2 / P[2, 2]])
    z = 1.0 / w.sum()
    return inside, z, w * z


@ti.kernel
def _depth_pass(cam: ti.types.ndarray(), faces: ti.types.ndarray(), fx: ti.f32, fy: ti.f32, cx: ti.f32,
                cy: ti.f32, near: ti.f32, zbuf: ti.types.ndarray()):
    for f in range(faces.shape[0]):
        drawn, P, S = _face(cam, faces, f, fx, fy, cx, cy, near)
        if drawn:
            u0, u1, v0, v1 = _bounds(S, zbuf.shape[1], zbuf.shape[0])
            for v, u in ti.ndrange((v0, v1), (u0, u1)):
                inside, z, _w = _fragment(S, P, u, v)
                if inside:
                    ti.atomic_min(zbuf[v, u], z)


@ti.kernel
def _color_pass(cam: ti.types.ndarray(), faces: ti.types.ndarray(), colors: ti.types.ndarray(), fx: ti.f32,
                fy: ti.f32, cx: ti.f32, cy: ti.f32, near: ti.f32, zbuf: ti.types.ndarray(),
                rgb: ti.types.ndarray()):
    for f in range(faces.shape[0]):
        drawn, P, S = _face(cam, faces, f, fx, fy, cx, cy, near)
        if drawn:
            u0, u1, v0, v1 = _bounds(S, zbuf.shape[1], zbuf.shape[0])
            for v, u in ti.ndrange((v0, v1), (u0, u1)):
                inside, z, w = _fragment(S, P, u, v)
                if inside and z == zbuf[v, u]:
                    for a in ti.static(range(3)):
                        rgb[v, u, a] = (w[0] * colors[faces[f, 0], a] + w[1] * colors[faces[f, 1], a]
                                        + w[2] * colors[faces[f, 2], a])


class MeshRenderer:
    """Renders a triangle mesh (uploaded once) into depth and colour images.

    Args:
        vertices: [V, 3] float world positions in metres.
        faces: [F, 3] integer vertex indices.
        colors: [V, 3] float vertex colours in [0, 1], or None for a uniform grey.

    Raises:
        ValueError: arrays of the wrong shape, non-finite vertices or face indices out of range.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None):
        vertices = np.asarray(vertices)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must be [V, 3], got shape {vertices.shape}")
        if not np.all(np.isfinite(vertices)):
            raise ValueError("vertices must be finite")
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and not np.issubdtype(faces.dtype, np.integer)):
            raise ValueError(f"faces must be [F, 3] integers, got shape {faces.shape} of {faces.dtype}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ValueError(f"face indices must lie in [0, {len(vertices)}), got [{faces.min()}, {faces.max()}]")
        if colors is None:
            colors = np.full(vertices.shape, GREY)
        colors = np.asarray(colors)
        if colors.shape != vertices.shape:
            raise ValueError(f"colors must be [V, 3] like the vertices {vertices.shape}, got {colors.shape}")
        self.n_vertices, self.n_faces = len(vertices), len(faces)
        with TAICHI_LOCK:
            # Empty arrays cannot be allocated; an empty mesh renders empty images without a kernel.
            n_v, n_f = max(self.n_vertices, 1), max(self.n_faces, 1)
            self._vertices = ti.ndarray(ti.f32, (n_v, 3))
            self._colors = ti.ndarray(ti.f32, (n_v, 3))
            self._faces = ti.ndarray(ti.i32, (n_f, 3))
            self._cam = ti.ndarray(ti.f32, (n_v, 3))
            if self.n_faces:
                self._vertices.from_numpy(np.ascontiguousarray(vertices, dtype=np.float32))
                self._colors.from_numpy(np.ascontiguousarray(colors, dtype=np.float32))
                self._faces.from_numpy(np.ascontiguousarray(faces, dtype=np.int32))

    @classmethod
    def from_mesh(cls, mesh) -> "MeshRenderer":
        """A renderer of a trimesh mesh with its vertex colours (grey when it has none)."""
        colors = np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0 if mesh.visual.kind == "vertex" else None
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces), colors)

    def render(self, intrinsics: Intrinsics, pose: np.ndarray, near: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """Render the mesh seen from camera-to-world ``pose``.

        Args:
            intrinsics: the pinhole camera (pixel centres at integer coordinates).
            pose: 4x4 camera-to-world pose (OpenCV axes: x right, y down, z forward).
            near: metres; triangles with a corner nearer to the camera plane are not drawn.

        Returns:
            depth [H, W] float32 z-depth in metres (0 = no surface) and rgb [H, W, 3] float32 in [0, 1]
            (0 where there is no surface).
        """
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise ValueError(f"pose must be a finite 4x4 matrix, got shape {pose.shape}")
        if not near > 0:
            raise ValueError(f"near must be positive, got {near}")
        problem = intrinsics.problem()
        if problem:
            raise ValueError(problem)
        h, w = intrinsics.height, intrinsics.width
        zbuf = np.full((h, w), np.inf, np.float32)
        rgb = np.zeros((h, w, 3), np.float32)
        if self.n_faces:
            world_to_cam = np.ascontiguousarray(np.linalg.inv(pose), dtype=np.float32)
            camera = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, near)
            with TAICHI_LOCK:
                _to_camera(self._vertices, world_to_cam, self._cam)
                _depth_pass(self._cam, self._faces, *camera, zbuf)
                _color_pass(self._cam, self._faces, self._colors, *camera, zbuf, rgb)
        zbuf[np.isinf(zbuf)] = 0.0
        return zbuf, rgb
