"""Sub-voxel refinement of a tracked pose: Gauss-Newton on the trilinear TSDF (direct SDF alignment).

The particle search scores nearest-voxel lookups, which cannot tell poses apart below about half a
voxel, and its last steps jitter with the depth noise (each step is a weighted mean of a few improving
particles). A few Gauss-Newton steps that minimise the Huber cost of the trilinear TSDF at the frame's
points, with its analytic gradient, use every point at once: on noisy frames they reach the noise
floor that the search only wanders around.

With a :class:`~.photometric.PhotometricReference`, the cost adds ``photometric_weight`` times the mean
Huber cost of the points' grey-level residuals against the previous frame (in units of ``Photometric.sigma``),
which pins the directions the TSDF cannot see.

The update has the tracker's convention: translation added, rotation left-multiplied about the camera
centre, so a world point ``x = R p + t`` moves by ``delta + omega x (R p)``.
"""

from dataclasses import dataclass

import numpy as np

from ..geometry import so3_exp
from ..volume.sparse import SparseVolume
from .normal_equations import refinement_sums
from .photometric import PhotometricReference


MAX_RETRIES = 4
CONVERGED = 1e-5
"""Converged: a step lowers (or the quadratic model predicts it lowers) the cost by less than this fraction.
Against 1e-6, on the 640x480 Kinect room (300 frames, lite) and the 320x240 quick-start room, Kinect hall
and apartment: 6-18 % fewer cost evaluations and 12-29 % less refinement time, ATE 0.538 -> 0.533, 0.135
-> 0.134, 0.228 -> 0.221 and 0.543 -> 0.538 cm; 1e-4 lost 0.05-0.07 cm on the hall and the apartment."""
LOST_GREY = 3.0
"""A point the reference frame stops seeing costs as much as a grey-level residual of this many sigmas."""


@dataclass(frozen=True)
class Photometric:
    """The grey-level term of the refinement: the points' grey levels and the frame they are compared to."""

    reference: PhotometricReference
    values: np.ndarray
    """[M] grey levels of the refined points (blurred like the reference's)."""
    weight: float
    """Weight of the term's mean Huber cost beside the TSDF term's."""
    sigma: float = 0.02
    """Grey-level residual that counts as one unit (noise and interpolation of [0, 1] grey levels)."""
    huber: float = 1.0
    """Huber threshold in units of ``sigma``."""


def _huber(r: float, huber: float) -> float:
    r = abs(r)
    return 0.5 * r * r if r < huber else huber * (r - 0.5 * huber)


class _Terms:
    """The refinement's cost at a pose, and its Gauss-Newton system (``H``, ``b``), from the kernel's sums
    (:mod:`.normal_equations`). ``reference``: the (weight kept, points seen) of the first pose evaluated,
    against which points lost at this pose are counted."""

    def __init__(self, volume: SparseVolume, points: np.ndarray, pose: np.ndarray, huber: float, lost_cost: float,
                 w2: np.ndarray, photometric: Photometric | None, reference: tuple[float, int] | None = None):
        pm = photometric
        if pm is None:
            tsdf, grey = refinement_sums(volume, points, w2, pose, huber)
        else:
            tsdf, grey = refinement_sums(volume, points, w2, pose, huber, pm.reference, pm.values, pm.sigma, pm.huber)
        kept = tsdf.counted
        self.reference = (kept, int(grey.counted) if grey else 0) if reference is None else reference
        lost = lost_cost * max(self.reference[0] - kept, 0.0)
        norm = max(kept + lost, 1e-12)
        self.cost = (tsdf.cost + lost * huber * (1.0 - 0.5 * huber)) / norm
        self.H = tsdf.H / norm
        self.b = tsdf.b / norm
        self.usable = tsdf.usable
        if grey is not None:
            n_seen = int(grey.counted)
            n_ref = max(self.reference[1], n_seen, 1)
            rho = grey.cost + (n_ref - n_seen) * _huber(LOST_GREY, pm.huber)
            self.cost += pm.weight * rho / n_ref
            self.H = self.H + pm.weight / n_ref * grey.H
            self.b = self.b + pm.weight / n_ref * grey.b


def refinement_costs(volume: SparseVolume, points_cam: np.ndarray, poses: list[np.ndarray], huber: float = 0.3,
                     lost_cost: float = 1.0, weights: np.ndarray | None = None,
                     photometric: Photometric | None = None) -> list[float]:
    """The cost :func:`refine_pose` minimises at each of ``poses``, with the points lost (by the volume and by
    the photometric reference) counted relative to the first pose: what tells which of several results fits
    best."""
    points_cam = np.asarray(points_cam, dtype=np.float64)
    w2 = np.ones(len(points_cam)) if weights is None else np.asarray(weights, np.float64) ** 2
    first = _Terms(volume, points_cam, np.asarray(poses[0], np.float64), huber, lost_cost, w2, photometric)
    return [first.cost] + [_Terms(volume, points_cam, np.asarray(p, np.float64), huber, lost_cost, w2, photometric,
                                  first.reference).cost for p in poses[1:]]


def refine_pose(volume: SparseVolume, points_cam: np.ndarray, pose: np.ndarray, iterations: int,
                huber: float = 0.3, damping: float = 1e-3, lost_cost: float = 1.0,
                weights: np.ndarray | None = None, photometric: Photometric | None = None) -> np.ndarray:
    """Refine camera-to-world ``pose`` by at most ``iterations`` damped Gauss-Newton steps.

    Args:
        volume: the volume tracked against.
        points_cam: [M, 3] camera-frame points of the frame.
        pose: 4x4 start pose (the search's result).
        iterations: Gauss-Newton steps; a step that does not lower the cost is retried with 10x the
            damping (at most ``MAX_RETRIES`` times) before the loop ends; it also ends once the model
            predicts a gain below ``CONVERGED`` (a step then costs no evaluation).
        huber: Huber threshold in truncation units.
        damping: Levenberg-Marquardt damping relative to the diagonal.
        lost_cost: weight of a point that leaves the observed voxels, relative to a truncated one.
        weights: [M] per-point weights of the search (1 / sigma); the least squares use their squares.
        photometric: the grey-level term against the previous frame (None: the TSDF alone).
    """
    pose = np.array(pose, dtype=np.float64)
    points_cam = np.asarray(points_cam, dtype=np.float64)
    if iterations <= 0 or len(points_cam) == 0:
        return pose
    w2 = np.ones(len(points_cam)) if weights is None else np.asarray(weights, np.float64) ** 2
    terms = _Terms(volume, points_cam, pose, huber, lost_cost, w2, photometric)
    reference = terms.reference
    lam = damping
    for _ in range(iterations):
        if terms.usable < 6:
            break
        improved = False
        for _retry in range(MAX_RETRIES):  # Levenberg-Marquardt: a rejected step retries shorter
            A = terms.H.copy()
            # relative damping, plus a trace-scaled floor: a wall alone leaves three directions without curvature
            A[np.diag_indices(6)] *= 1.0 + lam
            A[np.diag_indices(6)] += 1e-9 * max(float(np.trace(terms.H)), 1e-30)
            step = -np.linalg.solve(A, terms.b)
            if -(terms.b @ step + 0.5 * step @ terms.H @ step) < CONVERGED * terms.cost:
                break  # the quadratic model has nothing left to gain: converged, no candidate to evaluate
            candidate = pose.copy()
            candidate[:3, :3] = so3_exp(step[3:]) @ pose[:3, :3]
            candidate[:3, 3] = pose[:3, 3] + step[:3]
            moved = _Terms(volume, points_cam, candidate, huber, lost_cost, w2, photometric, reference)
            if moved.cost < terms.cost:
                improved = True
                lam = max(lam * 0.3, damping)
                break
            lam *= 10.0
        if not improved:
            break
        converged = terms.cost - moved.cost < CONVERGED * terms.cost
        pose, terms = candidate, moved
        if converged:
            break
    return pose
