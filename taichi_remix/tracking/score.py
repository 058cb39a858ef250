"""Scoring every particle of a template in one Taichi launch (the tracker's fitness evaluation).

A particle is the current pose perturbed by one template row scaled per dimension by the search size:
rows read as ``[tx, ty, tz, qx, qy, qz]``, the translation is added and the rotation (the unit
quaternion with that vector part) is left-multiplied. Its fitness is the mean |TSDF| (truncation units;
weighted when the points carry weights) of the frame's sampled points transformed by it, over the points
that land on observed voxels (nearest-voxel lookups, or trilinear ones, which the coarse grid's wide
voxels need). A particle with no such point gets fitness ``inf``, so it can never win.
"""

import numpy as np
import taichi as ti

from ..geometry import make_pose, quat_to_matrix
from ..volume.query import nearest_tsdf, trilinear
from ..volume.sparse import SparseVolume


def particle_poses(pose: np.ndarray, rows: np.ndarray, search_size: np.ndarray) -> np.ndarray:
    """Camera-to-world poses [N, 4, 4] of template ``rows`` [N, 6] scaled by ``search_size`` [6]."""
    step = np.asarray(rows, np.float64) * np.asarray(search_size, np.float64)
    qv = step[:, 3:]
    w = np.sqrt(np.clip(1.0 - np.sum(qv * qv, axis=1, keepdims=True), 0.0, None))
    R = quat_to_matrix(np.concatenate([qv, w], axis=1)) @ pose[:3, :3]
    return make_pose(R, pose[:3, 3] + step[:, :3])


@ti.kernel
def _score_kernel(vol: ti.template(), points: ti.types.ndarray(), pose: ti.types.ndarray(),
                  rows: ti.types.ndarray(), size: ti.types.ndarray(), weights: ti.types.ndarray(),
                  fitness: ti.types.ndarray(), counts: ti.types.ndarray(), interpolate: ti.template()):
    R0 = ti.Matrix([[pose[i, j] for j in range(3)] for i in range(3)])
    t0 = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]])
    for k in range(rows.shape[0]):  # one thread per particle, a serial loop over the points
        dt = ti.Vector([rows[k, 0] * size[0], rows[k, 1] * size[1], rows[k, 2] * size[2]])
        qv = ti.Vector([rows[k, 3] * size[3], rows[k, 4] * size[4], rows[k, 5] * size[5]])
        qw = ti.sqrt(ti.max(1.0 - qv.dot(qv), 0.0))
        x, y, z = qv[0], qv[1], qv[2]
        dR = ti.Matrix([[1 - 2 * (y * y + z * z), 2 * (x * y - z * qw), 2 * (x * z + y * qw)],
                        [2 * (x * y + z * qw), 1 - 2 * (x * x + z * z), 2 * (y * z - x * qw)],
                        [2 * (x * z - y * qw), 2 * (y * z + x * qw), 1 - 2 * (x * x + y * y)]])
        R = dR @ R0
        t = t0 + dt
        total = 0.0
        wsum = 0.0
        n = 0
        for i in range(points.shape[0]):
            p = R @ ti.Vector([points[i, 0], points[i, 1], points[i, 2]]) + t
            ok, value = 0, 0.0
            if ti.static(interpolate):
                ok, value, _grad, _rgb, _jac = trilinear(vol, p, ti.f32, False)
            else:
                ok, value = nearest_tsdf(vol, p)
            if ok:
                total += weights[i] * ti.abs(value)
                wsum += weights[i]
                n += 1
        counts[k] = n
        fitness[k] = total / wsum if n > 0 else ti.math.inf


def score_particles(vol: SparseVolume, points_cam: np.ndarray, pose: np.ndarray, rows: np.ndarray,
                    search_size: np.ndarray, interpolate: bool = False,
                    weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fitness [N] and counted points [N] of every particle of ``rows`` around camera-to-world ``pose``.

    Args:
        vol: the volume tracked against (the moving volume).
        points_cam: [M, 3] camera-frame points of the frame's sampled pixels.
        pose: 4x4 current camera-to-world pose.
        rows: [N, 6] template rows (row 0 = the current pose).
        search_size: [6] scale per dimension.
        interpolate: trilinear instead of nearest-voxel lookups.
        weights: [M] weight of each point in the mean (default: all 1).
    """
    points = np.ascontiguousarray(points_cam, dtype=np.float32)
    weights = (np.ones(len(points), np.float32) if weights is None
               else np.ascontiguousarray(weights, dtype=np.float32))
    rows = np.ascontiguousarray(rows, dtype=np.float32)
    fitness = np.empty(len(rows), np.float32)
    counts = np.empty(len(rows), np.int32)
    if len(rows):
        _score_kernel(vol, points.reshape(-1, 3), np.ascontiguousarray(pose, dtype=np.float32), rows,
                      np.ascontiguousarray(search_size, dtype=np.float32), weights, fitness, counts, interpolate)
    return fitness, counts
