"""Sub-voxel refinement of a tracked pose: Gauss-Newton on the trilinear TSDF (direct SDF alignment).

The particle search scores nearest-voxel lookups, which cannot tell poses apart below about half a
voxel, and its last steps jitter with the depth noise (each step is a weighted mean of a few improving
particles). A few Gauss-Newton steps that minimise the Huber cost of the trilinear TSDF at the frame's
points, with its analytic gradient, use every point at once: on noisy frames they reach the noise
floor that the search only wanders around.

The update has the tracker's convention: translation added, rotation left-multiplied about the camera
centre, so a world point ``x = R p + t`` moves by ``delta + omega x (R p)``.
"""

import numpy as np
import torch

from ..geometry import so3_exp
from ..volume.query import query_with_gradients
from ..volume.sparse import SparseVolume


MAX_RETRIES = 4


def _residuals(volume: SparseVolume, points_cam: np.ndarray, pose: np.ndarray):
    """(rotated points R p [M, 3], TSDF [M], gradient [M, 3], valid [M]) at ``pose``."""
    rotated = points_cam @ pose[:3, :3].T
    world = torch.from_numpy(np.ascontiguousarray(rotated + pose[:3, 3], dtype=np.float32))
    tsdf, grad, _, _, valid = query_with_gradients(volume, world)
    return rotated, tsdf.numpy().astype(np.float64), grad.numpy().astype(np.float64), valid.numpy()


def _cost(tsdf: np.ndarray, valid: np.ndarray, reference: float, huber: float, lost_cost: float = 1.0,
          weights: np.ndarray | None = None) -> float:
    """Weighted mean Huber cost; the weight lost relative to ``reference`` (the weight of the points valid
    at the start) adds ``lost_cost`` times the cost of a fully truncated point (as in the search)."""
    w = np.ones(len(tsdf)) if weights is None else weights
    r = np.abs(tsdf[valid])
    rho = np.where(r < huber, 0.5 * r * r, huber * (r - 0.5 * huber))
    kept = float(w[valid].sum())
    lost = lost_cost * max(reference - kept, 0.0)
    return float(((w[valid] * rho).sum() + lost * huber * (1.0 - 0.5 * huber)) / max(kept + lost, 1e-12))


def refine_pose(volume: SparseVolume, points_cam: np.ndarray, pose: np.ndarray, iterations: int,
                huber: float = 0.3, damping: float = 1e-3, lost_cost: float = 1.0,
                weights: np.ndarray | None = None) -> np.ndarray:
    """Refine camera-to-world ``pose`` by at most ``iterations`` damped Gauss-Newton steps.

    Args:
        volume: the volume tracked against.
        points_cam: [M, 3] camera-frame points of the frame.
        pose: 4x4 start pose (the search's result).
        iterations: Gauss-Newton steps; a step that does not lower the cost is retried with 10x the
            damping (at most ``MAX_RETRIES`` times) before the loop ends.
        huber: Huber threshold in truncation units.
        damping: Levenberg-Marquardt damping relative to the diagonal.
        lost_cost: weight of a point that leaves the observed voxels, relative to a truncated one.
        weights: [M] per-point weights of the search (1 / sigma); the least squares use their squares.
    """
    pose = np.array(pose, dtype=np.float64)
    points_cam = np.asarray(points_cam, dtype=np.float64)
    if iterations <= 0 or len(points_cam) == 0:
        return pose
    w2 = np.ones(len(points_cam)) if weights is None else np.asarray(weights, np.float64) ** 2
    rotated, tsdf, grad, valid = _residuals(volume, points_cam, pose)
    reference = float(w2[valid].sum())
    cost = _cost(tsdf, valid, reference, huber, lost_cost, w2)
    lam = damping
    for _ in range(iterations):
        use = valid & (np.abs(tsdf) < 1.0)
        if use.sum() < 6:
            break
        g, r = grad[use], tsdf[use]
        J = np.concatenate([g, np.cross(rotated[use], g)], axis=1)  # d tsdf / d (delta, omega)
        w = w2[use] * huber / np.maximum(np.abs(r), huber)  # Huber weights: 1 inside the threshold
        H = J.T @ (w[:, None] * J)
        b = J.T @ (w * r)
        improved = False
        for _retry in range(MAX_RETRIES):  # Levenberg-Marquardt: a rejected step retries shorter
            A = H.copy()
            A[np.diag_indices(6)] *= 1.0 + lam
            step = -np.linalg.solve(A, b)
            candidate = pose.copy()
            candidate[:3, :3] = so3_exp(step[3:]) @ pose[:3, :3]
            candidate[:3, 3] = pose[:3, 3] + step[:3]
            c_rotated, c_tsdf, c_grad, c_valid = _residuals(volume, points_cam, candidate)
            c_cost = _cost(c_tsdf, c_valid, reference, huber, lost_cost, w2)
            if c_cost < cost:
                improved = True
                lam = max(lam * 0.3, damping)
                break
            lam *= 10.0
        if not improved:
            break
        converged = cost - c_cost < 1e-6 * cost
        pose, cost = candidate, c_cost
        rotated, tsdf, grad, valid = c_rotated, c_tsdf, c_grad, c_valid
        if converged:
            break
    return pose
