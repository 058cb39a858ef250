"""Camera intrinsics, back-projection and SE(3) helpers (numpy, float64).

Conventions (see DESIGN.md): poses are camera-to-world 4x4 matrices, OpenCV camera axes
(x right, y down, z forward), metres. Quaternions are ``[qx, qy, qz, qw]`` (TUM order).
Twists are ``[tx, ty, tz, rx, ry, rz]``: translation first, then rotation (axis-angle), the order
the tracker's particle rows use. Every function accepts a leading batch shape.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

_EPS = 1e-12


FOCAL_RANGE = (0.05, 100.0)
"""Focal lengths accepted, in image sizes along their axis: fields of view from 170 to 0.6 degrees."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels (pixel centres at integers)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def problem(self) -> str | None:
        """A one-line description of what is wrong with these numbers, or None when they are sound."""
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(values)):
            return f"intrinsics are not finite numbers ({self})"
        if self.width <= 0 or self.height <= 0:
            return f"image size must be positive, got {self.width}x{self.height}"
        if self.fx <= 0 or self.fy <= 0:
            return f"focal lengths must be positive, got fx={self.fx:g} fy={self.fy:g}"
        for name, f, size in (("fx", self.fx, self.width), ("fy", self.fy, self.height)):
            if not FOCAL_RANGE[0] * size <= f <= FOCAL_RANGE[1] * size:
                return (f"focal length {name}={f:g} is not {FOCAL_RANGE[0]:g}-{FOCAL_RANGE[1]:g} times the image's "
                        f"{size} px (a field of view of 170 to 0.6 degrees)")
        if not (0 <= self.cx < self.width and 0 <= self.cy < self.height):
            return (f"principal point ({self.cx:g}, {self.cy:g}) lies outside the "
                    f"{self.width}x{self.height} image")
        return None

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> Intrinsics:
        """Build from a 3x3 camera matrix."""
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention kept)."""
        return Intrinsics(self.fx * factor, self.fy * factor, (self.cx + 0.5) * factor - 0.5,
                          (self.cy + 0.5) * factor - 0.5, round(self.width * factor),
                          round(self.height * factor))


@functools.lru_cache(maxsize=8)
def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """Camera-frame ray directions with z = 1 for every pixel: [H, W, 3] float64, read-only (one array per
    intrinsics, kept: the tracker asks for it every frame, and building it took 5 ms a 640x480 frame)."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
    rays.flags.writeable = False
    return rays


def backproject(depth: np.ndarray, intr: Intrinsics, pose: np.ndarray | None = None) -> np.ndarray:
    """Back-project a depth image (metres, 0 = missing) to 3-D points.

    Args:
        depth: [H, W] z-depth in metres.
        intr: intrinsics of the depth image.
        pose: optional 4x4 camera-to-world pose; points are returned in the world frame if given.

    Returns:
        [N, 3] float64 points of the pixels with valid (finite, > 0) depth, in row-major pixel order.
    """
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth is {depth.shape[1]}x{depth.shape[0]}, intrinsics are "
                         f"{intr.width}x{intr.height}")
    valid = np.isfinite(depth) & (depth > 0)
    points = pixel_rays(intr)[valid] * depth[valid, None].astype(np.float64)
    return points if pose is None else transform_points(pose, points)


def project(points_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points [..., 3] to pixel coordinates [..., 2]; also returns their depth z."""
    z = points_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * points_cam[..., 0] / z + intr.cx
        v = intr.fy * points_cam[..., 1] / z + intr.cy
    return np.stack([u, v], axis=-1), z


def measured_depth(points: np.ndarray, depth: np.ndarray, pose: np.ndarray, intr: Intrinsics, cell: int = 1
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What a depth image says about world ``points`` [N, 3]: their depth z in the camera at ``pose``
    (camera-to-world), the measured depth at their nearest pixel (0 where missing; [N, C] for an image
    [H, W, C] of C values per pixel) and whether they project in front of the camera into the image.
    ``cell`` > 1: each value of ``depth`` stands for a ``cell`` x ``cell`` block of the camera's pixels
    (``intr``, full resolution), and a point reads the block its nearest pixel lies in."""
    w2c = invert(pose)
    cam = np.asarray(points, dtype=np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    front = z > 1e-6
    z_safe = np.where(front, z, 1.0)
    u = np.round(intr.fx * cam[:, 0] / z_safe + intr.cx).astype(np.int64) // cell
    v = np.round(intr.fy * cam[:, 1] / z_safe + intr.cy).astype(np.int64) // cell
    inside = front & (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    measured = np.zeros((len(z),) + depth.shape[2:])
    measured[inside] = depth[v[inside], u[inside]]
    return z, np.where(np.isfinite(measured), measured, 0.0), inside


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices [..., 3, 3] of vectors [..., 3]."""
    w = np.asarray(w, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1),
                     np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] from axis-angle vectors [..., 3] (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = hat(w)
    small = theta < 1e-8
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors [..., 3] (angle in [0, pi]) of rotation matrices [..., 3, 3]."""
    return quat_to_axis_angle(matrix_to_quat(R))


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """Axis-angle [..., 3] of unit quaternions [..., 4] ([qx, qy, qz, qw]); the shorter rotation."""
    q = np.asarray(q, dtype=np.float64)
    q = q * np.where(q[..., 3:] < 0, -1.0, 1.0)
    v, w = q[..., :3], q[..., 3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-8
    scale = np.where(small, 2.0 / np.where(small, np.maximum(w, _EPS), 1.0), angle / np.where(small, 1.0, s))
    return v * scale[..., None]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of quaternions [..., 4] ([qx, qy, qz, qw]; normalised here)."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < _EPS):
        raise ValueError("zero-length quaternion")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions [..., 4] ([qx, qy, qz, qw], qw >= 0) of rotation matrices [..., 3, 3].

    Uses the numerically stable branch per matrix (Shepperd's method).
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.diagonal(m, axis1=1, axis2=2)
    # Candidates 4*q_i*q_k for the four choices of the largest component k (x, y, z, w).
    cand = np.stack([
        np.stack([1 + 2 * diag[:, 0] - tr, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0],
                  m[:, 2, 1] - m[:, 1, 2]], -1),
        np.stack([m[:, 0, 1] + m[:, 1, 0], 1 + 2 * diag[:, 1] - tr, m[:, 1, 2] + m[:, 2, 1],
                  m[:, 0, 2] - m[:, 2, 0]], -1),
        np.stack([m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 + 2 * diag[:, 2] - tr,
                  m[:, 1, 0] - m[:, 0, 1]], -1),
        np.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1], 1 + tr], -1),
    ], 1)
    k = np.argmax(np.stack([diag[:, 0], diag[:, 1], diag[:, 2], tr], -1), axis=-1)
    q = cand[np.arange(len(m)), k]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 (batched) transforms from rotations [..., 3, 3] and translations [..., 3]."""
    R = np.asarray(R, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = hat(w)
    small = theta < 1e-8
    t = np.where(small, 1.0, theta)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t**2)
    c = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / t**3)
    return np.eye(3) + b * W + c * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Transforms [..., 4, 4] from twists [..., 6] = [tx, ty, tz, rx, ry, rz] (SE(3) exponential)."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, w = xi[..., :3], xi[..., 3:]
    return make_pose(so3_exp(w), (_left_jacobian(w) @ rho[..., None])[..., 0])


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twists [..., 6] = [tx, ty, tz, rx, ry, rz] of transforms [..., 4, 4] (inverse of :func:`se3_exp`)."""
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[..., :3, :3])
    rho = np.linalg.solve(_left_jacobian(w), T[..., :3, 3:4])[..., 0]
    return np.concatenate([rho, w], axis=-1)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms [..., 4, 4] (uses R^T, never a general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def interpolate_pose(A: np.ndarray, B: np.ndarray, s: float) -> np.ndarray:
    """The rigid transform a share ``s`` in [0, 1] of the way from ``A`` to ``B``: positions linearly,
    rotations along the geodesic (``R_A exp(s log(R_A^T R_B))``)."""
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    R = A[:3, :3] @ so3_exp(s * so3_log(A[:3, :3].T @ B[:3, :3]))
    return make_pose(R, (1.0 - s) * A[:3, 3] + s * B[:3, 3])


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Product ``T1 @ T2 @ ...`` of rigid transforms (batched shapes broadcast)."""
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points [N, 3]."""
    T = np.asarray(T, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """[..., 7] = [tx, ty, tz, qx, qy, qz, qw] of camera-to-world transforms [..., 4, 4]."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], matrix_to_quat(T[..., :3, :3])], axis=-1)


def tum_to_pose(v: np.ndarray) -> np.ndarray:
    """Transforms [..., 4, 4] from [..., 7] = [tx, ty, tz, qx, qy, qz, qw]."""
    v = np.asarray(v, dtype=np.float64)
    return make_pose(quat_to_matrix(v[..., 3:7]), v[..., :3])


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """Whether ``T`` is a finite 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
            and np.allclose(T[3], [0, 0, 0, 1], atol=tol))
