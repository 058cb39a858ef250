"""Analytic scene primitives: oriented boxes, spheres and vertical capped cylinders.

World frame: z up, metres. Every primitive has a centre and a yaw (rotation about the vertical axis)
that define its local frame; textures are evaluated in that frame so that they move with the object.
Ray queries share one origin (a pinhole camera) and take the direction components as three arrays of
any shape, scaled so that the ray parameter ``t`` is the camera z-depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .texture import Material

_EPS = 1e-9
# Largest distance of a tessellated curved surface from the true one (well below the 2 mm checks).
CHORD_TOL = 2e-4


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class Primitive:
    """Base: local frame (``center``, ``yaw``) and material; subclasses add the shape."""

    center: np.ndarray
    material: Material
    yaw: float = 0.0
    rot: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", np.asarray(self.center, dtype=np.float64))
        object.__setattr__(self, "rot", _yaw_matrix(self.yaw))

    def local(self, p: np.ndarray) -> np.ndarray:
        """Local coordinates [N, 3] of world points [N, 3]."""
        return (p - self.center) @ self.rot

    def to_world(self, q: np.ndarray) -> np.ndarray:
        """World points [N, 3] of local points [N, 3]."""
        return q @ self.rot.T + self.center

    def moved(self, angle: float, pivot: np.ndarray, shift: np.ndarray) -> Primitive:
        """A copy turned by ``angle`` about the vertical axis through ``pivot``, then shifted."""
        pivot = np.asarray(pivot, dtype=np.float64)
        center = (self.center - pivot) @ _yaw_matrix(angle).T + pivot + shift
        return replace(self, center=center, yaw=self.yaw + angle)

    # Shape interface -------------------------------------------------------------------------
    def intersect(self, o: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray) -> np.ndarray:
        """Ray parameter of the first hit in front of ``o`` (inf where the ray misses)."""
        raise NotImplementedError

    def local_normals(self, q: np.ndarray) -> np.ndarray:
        """Outward unit normals [N, 3] (local frame) at local surface points [N, 3]."""
        raise NotImplementedError

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Signed distance [N] of world points [N, 3] to the surface (negative inside)."""
        raise NotImplementedError

    def extent(self) -> np.ndarray:
        """Full size [3] of the shape along its local axes."""
        raise NotImplementedError

    def local_mesh(self, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Outward-wound triangle mesh in the local frame, cells at most ``step``: vertices [V, 3],
        faces [F, 3] and vertex normals [V, 3] (those of the face a vertex belongs to on edges)."""
        raise NotImplementedError

    def corners(self) -> np.ndarray:
        """The 8 corners [8, 3] of a world box enclosing the shape (for screen-space culling)."""
        h = self.extent() / 2.0
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=np.float64)
        return self.to_world(signs * h)


@dataclass(frozen=True, eq=False)
class Box(Primitive):
    """An oriented box of half sizes ``half`` (local x, y, z)."""

    half: np.ndarray = field(default_factory=lambda: np.full(3, 0.5))

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "half", np.asarray(self.half, dtype=np.float64))

    def intersect(self, o, dx, dy, dz):
        ol = (o - self.center) @ self.rot
        if self.yaw:
            c, s = self.rot[0, 0], self.rot[1, 0]
            dx, dy = c * dx + s * dy, c * dy - s * dx
        t_near = np.full(dx.shape, -np.inf)
        t_far = np.full(dx.shape, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for k, d in enumerate((dx, dy, dz)):
                inv = 1.0 / d
                a = (-self.half[k] - ol[k]) * inv
                b = (self.half[k] - ol[k]) * inv
                np.maximum(t_near, np.minimum(a, b), out=t_near)
                np.minimum(t_far, np.maximum(a, b), out=t_far)
        # The camera is never inside a primitive, so the entry point is the hit.
        return np.where((t_near <= t_far) & (t_near > _EPS), t_near, np.inf)

    def local_normals(self, q):
        k = np.argmin(self.half - np.abs(q), axis=1)
        n = np.zeros_like(q)
        n[np.arange(len(q)), k] = np.sign(q[np.arange(len(q)), k])
        return n

    def sdf(self, p):
        d = np.abs(self.local(p)) - self.half
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)

    def extent(self):
        return 2.0 * self.half

    def local_mesh(self, step):
        verts, faces, normals = [], [], []
        for k in range(3):
            a, b = (k + 1) % 3, (k + 2) % 3  # e_a x e_b = e_k
            ua = np.linspace(-self.half[a], self.half[a], max(1, math.ceil(2 * self.half[a] / step)) + 1)
            ub = np.linspace(-self.half[b], self.half[b], max(1, math.ceil(2 * self.half[b] / step)) + 1)
            A, B = np.meshgrid(ua, ub, indexing="ij")
            for sign in (-1.0, 1.0):
                q = np.zeros((A.size, 3))
                q[:, a], q[:, b], q[:, k] = A.ravel(), B.ravel(), sign * self.half[k]
                quads = _grid_faces(len(ua), len(ub), wrap=False)
                faces.append((quads if sign > 0 else quads[:, ::-1]) + sum(len(v) for v in verts))
                verts.append(q)
                normals.append(np.tile(np.eye(3)[k] * sign, (len(q), 1)))
        return np.concatenate(verts), np.concatenate(faces), np.concatenate(normals)


@dataclass(frozen=True, eq=False)
class Sphere(Primitive):
    """A sphere of ``radius`` around ``center``."""

    radius: float = 0.5

    def intersect(self, o, dx, dy, dz):
        ox, oy, oz = o - self.center
        a = dx * dx + dy * dy + dz * dz
        b = ox * dx + oy * dy + oz * dz
        c = ox * ox + oy * oy + oz * oz - self.radius**2
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / a
        return np.where((disc >= 0) & (t > _EPS), t, np.inf)

    def local_normals(self, q):
        return q / np.linalg.norm(q, axis=1, keepdims=True)

    def sdf(self, p):
        return np.linalg.norm(p - self.center, axis=1) - self.radius

    def extent(self):
        return np.full(3, 2.0 * self.radius)

    def local_mesh(self, step):
        r = self.radius
        # Flat facets sag by about r * angle^2 / 4 across a cell's diagonal.
        d_angle = min(math.sqrt(4.0 * CHORD_TOL / r), step / r)
        n_lat = max(8, math.ceil(math.pi / d_angle))
        n_lon = 2 * n_lat
        theta = np.pi * np.arange(1, n_lat) / n_lat
        phi = 2.0 * np.pi * np.arange(n_lon) / n_lon
        T, P = np.meshgrid(theta, phi, indexing="ij")
        ring = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
        verts = np.concatenate([ring, [[0, 0, 1.0], [0, 0, -1.0]]]) * r
        top, bottom = len(ring), len(ring) + 1
        j = np.arange(n_lon)
        last = (n_lat - 2) * n_lon
        faces = np.concatenate([
            _grid_faces(n_lat - 1, n_lon, wrap=True),
            np.stack([np.full(n_lon, top), j, (j + 1) % n_lon], -1),
            np.stack([np.full(n_lon, bottom), last + (j + 1) % n_lon, last + j], -1),
        ])
        return verts, faces, verts / r


@dataclass(frozen=True, eq=False)
class Cylinder(Primitive):
    """A vertical capped cylinder: axis through ``center``, ``radius``, height ``2 * half_height``."""

    radius: float = 0.5
    half_height: float = 0.5

    def intersect(self, o, dx, dy, dz):
        ox, oy, oz = o - self.center
        h, r2 = self.half_height, self.radius**2
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        disc = b * b - a * (ox * ox + oy * oy - r2)
        with np.errstate(divide="ignore", invalid="ignore"):
            ts = (-b - np.sqrt(disc)) / a
            zs = oz + ts * dz
            t = np.where((disc >= 0) & (ts > _EPS) & (np.abs(zs) <= h), ts, np.inf)
            if abs(oz) > h:  # above or below: the near cap may be hit first
                tc = (math.copysign(h, oz) - oz) / dz
                inside = (ox + tc * dx) ** 2 + (oy + tc * dy) ** 2 <= r2
                t = np.where(inside & (tc > _EPS), np.minimum(t, tc), t)
        return t

    def local_normals(self, q):
        rho = np.hypot(q[:, 0], q[:, 1])
        on_cap = np.abs(np.abs(q[:, 2]) - self.half_height) < np.abs(rho - self.radius)
        side = np.stack([q[:, 0], q[:, 1], np.zeros(len(q))], -1) / np.maximum(rho, 1e-12)[:, None]
        cap = np.stack([np.zeros(len(q)), np.zeros(len(q)), np.sign(q[:, 2])], -1)
        return np.where(on_cap[:, None], cap, side)

    def sdf(self, p):
        q = p - self.center
        d = np.stack([np.hypot(q[:, 0], q[:, 1]) - self.radius, np.abs(q[:, 2]) - self.half_height], -1)
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)

    def extent(self):
        return np.array([2.0 * self.radius, 2.0 * self.radius, 2.0 * self.half_height])

    def local_mesh(self, step):
        r, h = self.radius, self.half_height
        # A chord of angle a sags by r * a^2 / 8.
        n_theta = max(12, math.ceil(2.0 * math.pi / min(math.sqrt(8.0 * CHORD_TOL / r), step / r)))
        phi = 2.0 * np.pi * np.arange(n_theta) / n_theta
        circle = np.stack([np.cos(phi), np.sin(phi)], -1)
        z = np.linspace(-h, h, max(1, math.ceil(2 * h / step)) + 1)
        side = np.concatenate([np.column_stack([r * circle, np.full(n_theta, zi)]) for zi in z])
        # Rows go up and columns counter-clockwise: reverse the winding to face outwards.
        verts, faces = [side], [_grid_faces(len(z), n_theta, wrap=True)[:, ::-1]]
        normals = [np.column_stack([np.tile(circle, (len(z), 1)), np.zeros(len(side))])]
        radii = r * np.arange(1, max(1, math.ceil(r / step)) + 1) / max(1, math.ceil(r / step))
        for sign in (-1.0, 1.0):
            base = sum(len(v) for v in verts)
            rings = np.concatenate([np.column_stack([ri * circle, np.full(n_theta, sign * h)]) for ri in radii])
            cap = np.concatenate([[[0.0, 0.0, sign * h]], rings])
            j = np.arange(n_theta)
            fan = np.stack([np.zeros(n_theta, dtype=np.int64), 1 + j, 1 + (j + 1) % n_theta], -1)
            cap_faces = np.concatenate([fan, 1 + _grid_faces(len(radii), n_theta, wrap=True)])
            faces.append((cap_faces if sign > 0 else cap_faces[:, ::-1]) + base)
            verts.append(cap)
            normals.append(np.tile([0.0, 0.0, sign], (len(cap), 1)))
        return np.concatenate(verts), np.concatenate(faces), np.concatenate(normals)


def _grid_faces(rows: int, cols: int, wrap: bool) -> np.ndarray:
    """Triangles [2 * quads, 3] of a row-major vertex grid; ``wrap`` closes the columns (a ring)."""
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols if wrap else cols - 1), indexing="ij")
    i, j = i.ravel(), j.ravel()
    jn = (j + 1) % cols
    v00, v10, v11, v01 = i * cols + j, (i + 1) * cols + j, (i + 1) * cols + jn, i * cols + jn
    return np.concatenate([np.stack([v00, v10, v11], -1), np.stack([v00, v11, v01], -1)])

