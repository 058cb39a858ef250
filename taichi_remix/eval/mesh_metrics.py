"""Mesh accuracy and completion against a ground-truth surface, on dense surface samples.

Both surfaces are compared as point samples: a mesh is sampled uniformly by area (``spacing`` apart on
average), a point cloud is used as it is. Distances are nearest-neighbour distances (scipy's KD-tree).
Culling by frustum and ground-truth depth (the paper's protocol) is a separate step, applied before.
"""

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class MeshMetrics:
    """Distances in metres, ratios in [0, 1]."""

    accuracy: float
    """Mean distance from the reconstruction to the ground truth."""
    completion: float
    """Mean distance from the ground truth to the reconstruction."""
    completion_ratio_5cm: float
    """Fraction of the ground truth within 5 cm of the reconstruction."""
    completion_ratio_10cm: float
    """Fraction of the ground truth within 10 cm of the reconstruction."""
    precision: float
    """Fraction of the reconstruction within ``threshold`` of the ground truth."""
    recall: float
    """Fraction of the ground truth within ``threshold`` of the reconstruction."""
    f1: float
    """Harmonic mean of precision and recall."""
    threshold: float
    """Distance threshold of precision, recall and F1."""


def surface_samples(geometry: trimesh.Trimesh | trimesh.PointCloud | np.ndarray, spacing: float,
                    seed: int = 0) -> np.ndarray:
    """Points on a surface about ``spacing`` apart: area-uniform samples of a mesh, or the cloud itself."""
    if isinstance(geometry, trimesh.Trimesh):
        if len(geometry.faces) == 0:
            return np.zeros((0, 3))
        count = max(int(np.ceil(geometry.area / spacing**2)), 1)
        points, _ = trimesh.sample.sample_surface(geometry, count, seed=seed)
        return np.asarray(points)
    if isinstance(geometry, trimesh.PointCloud):
        return np.asarray(geometry.vertices)
    return np.asarray(geometry, dtype=np.float64)


def mesh_metrics(reconstruction: np.ndarray, truth: np.ndarray, threshold: float = 0.05) -> MeshMetrics:
    """Accuracy, completion and F1 between two point samplings [N, 3] and [M, 3] of surfaces."""
    if len(reconstruction) == 0 or len(truth) == 0:
        raise ValueError("cannot compare an empty surface")
    d_acc, _ = cKDTree(truth).query(reconstruction, workers=-1)
    d_comp, _ = cKDTree(reconstruction).query(truth, workers=-1)
    precision = float(np.mean(d_acc < threshold))
    recall = float(np.mean(d_comp < threshold))
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return MeshMetrics(float(d_acc.mean()), float(d_comp.mean()), float(np.mean(d_comp < 0.05)),
                       float(np.mean(d_comp < 0.10)), precision, recall, f1, threshold)
