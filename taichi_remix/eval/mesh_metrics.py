"""Mesh accuracy and completion against a ground-truth surface, on dense surface samples.

Both surfaces are compared as point samples: a mesh is sampled uniformly by area (``spacing`` apart on
average), a point cloud is used as it is. Distances are nearest-neighbour distances (scipy's KD-tree).
Culling by frustum and depth (the paper's protocol, :mod:`.culling`) and an optional ICP pre-alignment
are applied to the samples first (:func:`compare_surfaces`).
"""

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..geometry import Intrinsics
from .culling import TOLERANCE, seen_mask

Views = Callable[[], Iterable[tuple[np.ndarray, np.ndarray]]]
"""A fresh iterator of (depth image, camera-to-world pose) pairs on each call (see :func:`.culling.seen_mask`)."""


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


def oriented_samples(geometry: trimesh.Trimesh | trimesh.PointCloud | np.ndarray, spacing: float,
                     seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """Points on a surface about ``spacing`` apart with their unit normals: area-uniform samples of a mesh
    (the normals of the faces they lie on), or the cloud itself (no normals)."""
    if isinstance(geometry, trimesh.Trimesh):
        if len(geometry.faces) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        count = max(int(np.ceil(geometry.area / spacing**2)), 1)
        points, faces = trimesh.sample.sample_surface(geometry, count, seed=seed)
        return np.asarray(points), np.asarray(geometry.face_normals)[faces]
    if isinstance(geometry, trimesh.PointCloud):
        return np.asarray(geometry.vertices), None
    return np.asarray(geometry, dtype=np.float64), None


def surface_samples(geometry: trimesh.Trimesh | trimesh.PointCloud | np.ndarray, spacing: float,
                    seed: int = 0) -> np.ndarray:
    """Points on a surface about ``spacing`` apart: area-uniform samples of a mesh, or the cloud itself."""
    return oriented_samples(geometry, spacing, seed)[0]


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


@dataclass(frozen=True)
class Samples:
    """Surface samples, with unit normals when the surface is a mesh."""

    points: np.ndarray
    normals: np.ndarray | None

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class SurfaceComparison:
    """:func:`compare_surfaces`' result."""

    metrics: MeshMetrics
    vertex_error: np.ndarray
    """[V] distance of each reconstruction vertex to the culled ground truth (nan: culled, or a cloud):
    to the tangent plane of the nearest ground-truth sample when the truth has normals and the vertex lies
    within two sample spacings of it (so the sampling does not show as noise), else to the sample."""
    alignment: np.ndarray
    """4x4 rigid ICP transform applied to the reconstruction (identity without ICP)."""
    samples: tuple[int, int]
    """Culled sample counts (reconstruction, ground truth)."""


def culled_samples(geometry: trimesh.Trimesh | trimesh.PointCloud, views: Views, intrinsics: Intrinsics,
                   spacing: float = 0.01, tolerance: float = TOLERANCE) -> Samples:
    """Surface samples of ``geometry`` (:func:`oriented_samples`) that some view saw
    (:func:`.culling.seen_mask`)."""
    points, normals = oriented_samples(geometry, spacing)
    seen = seen_mask(points, views(), intrinsics, tolerance)
    return Samples(points[seen], None if normals is None else normals[seen])


def compare_surfaces(reconstruction: trimesh.Trimesh | trimesh.PointCloud, truth: Samples, views: Views,
                     intrinsics: Intrinsics, spacing: float = 0.01, icp: bool = False, threshold: float = 0.05,
                     tolerance: float = TOLERANCE) -> SurfaceComparison:
    """Sample the reconstruction, cull it with its views (the estimated poses), optionally ICP-align it
    onto ``truth`` (the culled ground-truth samples, :func:`culled_samples` at the ground-truth poses), and
    measure.

    Raises:
        ValueError: a surface is empty after culling.
    """
    rec = culled_samples(reconstruction, views, intrinsics, spacing, tolerance).points
    if len(rec) == 0 or len(truth) == 0:
        raise ValueError(f"{'reconstruction' if len(rec) == 0 else 'ground truth'} is empty after culling")
    align = np.eye(4)
    if icp:
        align, rec, _ = trimesh.registration.icp(rec, truth.points, max_iterations=30, reflection=False,
                                                 scale=False)
    vertices = np.asarray(reconstruction.vertices, dtype=np.float64)
    vertex_error = np.full(len(vertices), np.nan)
    if isinstance(reconstruction, trimesh.Trimesh) and len(vertices):
        kept = seen_mask(vertices, views(), intrinsics, tolerance)
        moved = vertices[kept] @ align[:3, :3].T + align[:3, 3]
        distance, nearest = cKDTree(truth.points).query(moved, workers=-1)
        if truth.normals is not None:
            plane = np.abs(np.einsum("ij,ij->i", moved - truth.points[nearest], truth.normals[nearest]))
            distance = np.where(distance < 2 * spacing, plane, distance)
        vertex_error[kept] = distance
    metrics = mesh_metrics(rec, truth.points, threshold)
    return SurfaceComparison(metrics, vertex_error, align, (len(rec), len(truth)))
