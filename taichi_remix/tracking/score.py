"""Scoring the particles of a template (the tracker's fitness evaluation) in Taichi launches.

A particle is the current pose perturbed by one template row scaled per dimension by the search size:
rows read as ``[tx, ty, tz, qx, qy, qz]``, the translation is added and the rotation (the unit
quaternion with that vector part) is left-multiplied. Its fitness is the mean |TSDF| (truncation units;
weighted when the points carry weights) of the frame's sampled points transformed by it, over the points
that land on observed voxels (nearest-voxel lookups, or trilinear ones, which the coarse grid's wide
voxels need); their total weight is its mass (their count when unweighted). A particle with no such point
gets fitness ``inf``, so it can never win.

The search needs only the particles that beat the current pose, and at most ``max_advanced`` of them in
template order, so the search (:mod:`.search`) scores the template in chunks, in order, until it holds
that many, and drops a particle as soon as a lower bound on its (lost-point penalised) fitness exceeds
the current pose's. Both are exact: the advanced set is the one a full scoring gives.

Most particles of a converging search are clearly worse than the current pose long before their last
point, yet the exact bound drops them only near the end. With ``drop_sigmas`` > 0 the points are scored
in a fixed random order and a particle is also dropped once its mean paired difference to the current
pose (per point: |TSDF| - 1 where the point is observed, else 0, minus the same for the pose: exact for
the penalised fitness while the particle keeps at most the pose's mass) exceeds ``drop_sigmas`` standard
errors of that mean (finite-population corrected), looking after 32, 64, 96, 128, 192, 256, 384, ... points
(each time the points scored grew by half, at the end of a run of ``BOUND_EVERY``); a particle
scored to its last point is judged by its exact fitness. Paired differences of nearby poses vary little,
so the test decides after a few percent of the points: on the 640x480 room a template's particles were
dropped after 4-14 % of them when it first looked at 64 (the exact bound: most of them), and the
particles it drops that would have improved are near-ties, with a small share of the gain-weighted step
(tests/test_tracking_score.py bounds it at 5 %).
"""

import numpy as np
import taichi as ti

from ..volume.query import nearest_tsdf, trilinear_tsdf
from ..volume.sparse import SparseVolume

BOUND_EVERY = 32
"""Points between two tests of a particle's lower bound (and of the paired test)."""
PAIRED_MIN_POINTS = 32
"""The paired test first looks after this many points (a standard error needs a sample)..."""
PAIRED_GROWTH = 1.5
"""... and then each time the points scored grew by this factor. Against 64 and 2 (``bench/track_study.py``,
lite, 2 threads, the two settings run in turn on each of six 120-frame 320x240 synthetic sequences), the
median tracking times summed to 458 against 487 ms (6 %; -19 % to +5 % a sequence: the 10240-particle
template sees 300 points there, so a first look at 64 came late), at the same ATE (0.06-0.52 cm, each
within 0.12 cm); 300 640x480 frames of the room: 103 against 112 ms, ATE 0.55 against 0.53 cm."""
PAIRED_TOLERANCE = 1e-4
"""A mean paired difference up to this (truncation units) is a tie and never drops a particle."""
PLAIN, RECORD, PAIRED = 0, 1, 2
"""Kernel modes: score; score and record each point's penalised value; score with the paired test."""


@ti.func
def penalised(total, n, n_ref, lost_cost):
    """Fitness ``total / n`` with the mass a particle sees less than the current pose (``n_ref``; the point
    count when unweighted) counted as ``lost_cost`` times that mass of points at |TSDF| = 1.

    The mean over observed points alone rewards poses that push points off the observed surface (behind
    it, into unobserved voxels): a frame shifted by the truncation along the view then fits well. A full
    penalty (1) rewards poses that keep the frame on the mapped part of the scene, i.e. that move less
    than the camera did, since the part of the view that is new is unobserved at the true pose.
    """
    lost = lost_cost * ti.max(n_ref - n, 0)
    return (total + lost) / ti.max(n + lost, 1e-12)


@ti.func
def _lower_bound(total, n, remaining, n_ref, lost_cost):
    """The least penalised fitness a particle can end with after ``total`` over a valid mass ``n``, with
    the mass ``remaining`` to go: every remaining point valid at |TSDF| 0, or some of them lost.

    The penalised fitness is monotone in the final mass on either side of ``n_ref``, so its least value
    lies at an end of the reachable masses or at ``n_ref``; a particle that cannot keep half the mass of
    the current pose is not counted at all.
    """
    bound = ti.min(penalised(total, n, n_ref, lost_cost), penalised(total, n + remaining, n_ref, lost_cost))
    if n < n_ref < n + remaining:
        bound = ti.min(bound, penalised(total, n_ref, n_ref, lost_cost))
    if 2 * (n + remaining) < n_ref:
        bound = ti.math.inf
    return bound


@ti.func
def quat_rotation(qv):
    """The rotation matrix of the unit quaternion with vector part ``qv`` (|qv| <= 1; normalised here)."""
    qw = ti.sqrt(ti.max(1.0 - qv.dot(qv), 0.0))
    norm = ti.sqrt(qv.dot(qv) + qw * qw)
    x, y, z, w = qv[0] / norm, qv[1] / norm, qv[2] / norm, qw / norm
    return ti.Matrix([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@ti.func
def perturbed_pose(rows: ti.template(), k, size, R0, t0):
    """Rotation and translation of particle ``k``: template row ``k`` scaled by ``size`` around (R0, t0)."""
    dt = ti.Vector([rows[k, 0] * size[0], rows[k, 1] * size[1], rows[k, 2] * size[2]])
    qv = ti.Vector([rows[k, 3] * size[3], rows[k, 4] * size[4], rows[k, 5] * size[5]])
    return quat_rotation(qv) @ R0, t0 + dt


@ti.func
def score_points(vol: ti.template(), points: ti.template(), R, t, ref_values: ti.template(),
                 interpolate: ti.template(), weighted: ti.template(), bounded: ti.template(),
                 mode: ti.template(), limit, n_ref, total_mass, lost_cost, drop_sigmas):
    """Score the [M, 4] ``points`` (x, y, z, weight) at (R, t), serially in the calling thread: returns the
    counted points, their mass, the sum of their (weighted) |TSDF|, the mass of every point scored and
    whether the particle was dropped (``bounded``: by its lower bound against ``limit``; mode ``PAIRED``:
    by the paired test against ``ref_values``, which mode ``RECORD`` writes)."""
    m = points.shape[0]
    total = 0.0
    wsum = 0.0  # the valid mass
    seen = 0.0  # the mass of the points scored so far, valid or not
    seen2 = 0.0  # ... and the sum of their squared weights (the paired test's effective sample size)
    diff = 0.0  # the weighted sum of the paired differences to the current pose, and of their squares
    diff2 = 0.0
    n = 0
    dropped = 0
    start = 0
    next_test = PAIRED_MIN_POINTS
    while start < m and not dropped:  # runs of BOUND_EVERY points, the bound tested between runs
        end = ti.min(start + BOUND_EVERY, m)
        for i in range(start, end):
            p = R @ ti.Vector([points[i, 0], points[i, 1], points[i, 2]]) + t
            ok, value = 0, 0.0
            if ti.static(interpolate):
                ok, value = trilinear_tsdf(vol, p)
            else:
                ok, value = nearest_tsdf(vol, p)
            w = points[i, 3] if ti.static(weighted) else 1.0
            if ti.static(weighted):
                seen += w
            if ok:
                if ti.static(weighted):
                    total += w * ti.abs(value)
                    wsum += w
                else:
                    total += ti.abs(value)
                n += 1
            # A point's paired value is |TSDF| - 1 where it lands on observed voxels, else 0: a sum whose
            # difference to the current pose's is the (lost-point penalised) fitness difference times
            # the current pose's mass, for a particle that keeps at most that mass.
            e = ti.abs(value) - 1.0 if ok else 0.0
            if ti.static(mode == RECORD):
                ref_values[i] = e
            if ti.static(mode == PAIRED):
                seen2 += w * w
                d = e - ref_values[i]
                diff += w * d
                diff2 += w * d * d
        if ti.static(not weighted):
            wsum = ti.cast(n, ti.f32)
            seen = ti.cast(end, ti.f32)
        if ti.static(bounded):
            dropped = _lower_bound(total, wsum, total_mass - seen, n_ref, lost_cost) > limit
        if ti.static(mode == PAIRED):
            if next_test <= end < m and not dropped:  # few looks (each can drop a tie by chance); the
                # last one is left to the exact fitness
                next_test = ti.cast(next_test * PAIRED_GROWTH, ti.i32)
                mean = diff / seen
                var = ti.max(diff2 / seen - mean * mean, 0.0)
                left = ti.max(1.0 - seen / total_mass, 0.0)  # finite population: 0 once all are scored
                se = ti.sqrt(var * seen2 / (seen * seen) * left)
                dropped = mean > drop_sigmas * se + PAIRED_TOLERANCE
        start = end
    return n, wsum, total, seen, dropped


@ti.kernel
def _score_kernel(vol: ti.template(), points: ti.types.ndarray(), pose: ti.types.ndarray(),
                  rows: ti.types.ndarray(), size: ti.types.ndarray(), fitness: ti.types.ndarray(),
                  counts: ti.types.ndarray(), mass: ti.types.ndarray(), interpolate: ti.template(),
                  weighted: ti.template()):
    R0 = ti.Matrix([[pose[i, j] for j in range(3)] for i in range(3)])
    t0 = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]])
    s = ti.Vector([size[d] for d in range(6)])
    for k in range(fitness.shape[0]):  # one thread per particle, a serial loop over the points
        R, t = perturbed_pose(rows, k, s, R0, t0)
        n, wsum, total, _, _ = score_points(vol, points, R, t, points, interpolate, weighted, False, PLAIN,
                                            0.0, 0.0, 0.0, 0.0, 0.0)
        counts[k] = n
        mass[k] = wsum
        fitness[k] = total / wsum if n > 0 else ti.math.inf


def kernel_points(points_cam: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """The points as the kernels read them: [M, 4] float32 rows (x, y, z, weight), the weight read with
    its point (a separate weight array cost about 30 % of a launch)."""
    xyz = np.asarray(points_cam, dtype=np.float32).reshape(-1, 3)
    points = np.empty((len(xyz), 4), np.float32)
    points[:, :3] = xyz
    points[:, 3] = 1.0 if weights is None else weights
    return points


def score_particles(vol: SparseVolume, points_cam: np.ndarray, pose: np.ndarray, rows: np.ndarray,
                    search_size: np.ndarray, interpolate: bool = False,
                    weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fitness [N], counted points [N] and their mass [N] (total weight) of every particle of ``rows``
    around camera-to-world ``pose``.

    Args:
        vol: the volume tracked against (the moving volume).
        points_cam: [M, 3] camera-frame points of the frame's sampled pixels.
        pose: 4x4 current camera-to-world pose.
        rows: [N, 6] template rows (row 0 = the current pose).
        search_size: [6] scale per dimension.
        interpolate: trilinear instead of nearest-voxel lookups.
        weights: [M] weight of each point in the mean (default: all 1).
    """
    rows = np.ascontiguousarray(rows, dtype=np.float32)
    fitness = np.empty(len(rows), np.float32)
    counts = np.empty(len(rows), np.int32)
    mass = np.empty(len(rows), np.float32)
    if len(rows):
        _score_kernel(vol, kernel_points(points_cam, weights), np.ascontiguousarray(pose, dtype=np.float32),
                      rows, np.ascontiguousarray(search_size, dtype=np.float32), fitness, counts, mass,
                      interpolate, weights is not None)
    return fitness, counts, mass
