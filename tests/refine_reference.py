"""NumPy references of the tracker's refinement: the photometric residuals and Jacobians per point, and the
cost and Gauss-Newton system the kernel of :mod:`taichi_remix.tracking.normal_equations` sums."""

import numpy as np
import torch

from taichi_remix.tracking.photometric import PhotometricReference
from taichi_remix.tracking.refine import LOST_GREY, Photometric
from taichi_remix.volume.query import query_with_gradients
from taichi_remix.volume.sparse import SparseVolume


def residuals(reference: PhotometricReference, rotated: np.ndarray, world: np.ndarray, values: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(residuals [M], Jacobians [M, 6] in (delta, omega), valid [M]) of points at world positions
    ``world`` = R p + t (``rotated`` = R p) with grey levels ``values``.

    The Jacobian follows the tracker's update: a world point moves by ``delta + omega x (R p)``.
    """
    intr = reference.intr
    q = (world - reference.position) @ reference.rotation_t.T  # reference camera frame
    z = q[:, 2]
    ahead = z > 1e-6
    zs = np.where(ahead, z, 1.0)
    u = intr.fx * q[:, 0] / zs + intr.cx
    v = intr.fy * q[:, 1] / zs + intr.cy
    h, w = reference.depth.shape
    inside = ahead & (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2)
    ui = np.clip(np.rint(u).astype(np.int64), 0, w - 1)
    vi = np.clip(np.rint(v).astype(np.int64), 0, h - 1)
    d = reference.depth[vi, ui]
    valid = inside & (d > 0) & (np.abs(d - z) < reference.occlusion_band * z)
    sample = _bilinear(reference.channels, np.clip(u, 0, w - 2), np.clip(v, 0, h - 2))
    r = sample[:, 0] - values
    du = np.stack([intr.fx / zs, np.zeros_like(zs), -intr.fx * q[:, 0] / zs**2], axis=1)
    dv = np.stack([np.zeros_like(zs), intr.fy / zs, -intr.fy * q[:, 1] / zs**2], axis=1)
    g = (sample[:, 1:2] * du + sample[:, 2:3] * dv) @ reference.rotation_t  # d r / d world point
    return r, np.concatenate([g, np.cross(rotated, g)], axis=1), valid


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """[M, C] bilinear samples of ``image`` [H, W, C] at pixels (u, v) within [0, W - 2] x [0, H - 2], in float64
    (OpenCV's remap rounds positions to 1/32 pixel)."""
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    a, b = (u - u0)[:, None], (v - v0)[:, None]
    corner = lambda dv, du: image[v0 + dv, u0 + du].astype(np.float64)  # noqa: E731
    return (1 - b) * ((1 - a) * corner(0, 0) + a * corner(0, 1)) + b * ((1 - a) * corner(1, 0) + a * corner(1, 1))


def _huber(r: np.ndarray, huber: float) -> np.ndarray:
    r = np.abs(r)
    return np.where(r < huber, 0.5 * r * r, huber * (r - 0.5 * huber))


class Terms:
    """The refinement's cost at a pose and its Gauss-Newton system (``H``, ``b``), in NumPy per point."""

    def __init__(self, volume: SparseVolume, points: np.ndarray, pose: np.ndarray, huber: float, lost_cost: float,
                 w2: np.ndarray, photometric: Photometric | None, reference: tuple[float, int] | None = None):
        rotated = points @ pose[:3, :3].T
        world = rotated + pose[:3, 3]
        tsdf, grad, _, _, valid = query_with_gradients(volume, torch.from_numpy(world.astype(np.float32)))
        tsdf, grad, valid = tsdf.numpy().astype(np.float64), grad.numpy().astype(np.float64), valid.numpy()
        kept = float(w2[valid].sum())
        self.reference = (kept, 0) if reference is None else reference
        lost = lost_cost * max(self.reference[0] - kept, 0.0)
        norm = max(kept + lost, 1e-12)
        self.cost = float(((w2[valid] * _huber(tsdf[valid], huber)).sum() + lost * huber * (1.0 - 0.5 * huber)) / norm)
        use = valid & (np.abs(tsdf) < 1.0)
        g, r = grad[use], tsdf[use]
        J = np.concatenate([g, np.cross(rotated[use], g)], axis=1)  # d tsdf / d (delta, omega)
        w = w2[use] * huber / np.maximum(np.abs(r), huber)  # Huber weights: 1 inside the threshold
        self.H = J.T @ (w[:, None] * J) / norm
        self.b = J.T @ (w * r) / norm
        self.usable = int(use.sum())
        if photometric is not None:
            pm = photometric
            r, J, seen = residuals(pm.reference, rotated, world, pm.values)
            n_seen = int(seen.sum())
            if reference is None:
                self.reference = (kept, n_seen)
            n_ref = max(self.reference[1], n_seen, 1)
            r, J = r[seen] / pm.sigma, J[seen] / pm.sigma
            rho = _huber(r, pm.huber).sum() + (n_ref - n_seen) * _huber(np.array([LOST_GREY]), pm.huber)[0]
            self.cost += pm.weight * float(rho) / n_ref
            w = pm.weight * pm.huber / np.maximum(np.abs(r), pm.huber) / n_ref
            self.H = self.H + J.T @ (w[:, None] * J)
            self.b = self.b + J.T @ (w * r)
