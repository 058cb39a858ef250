"""PLY meshes and point clouds through trimesh, written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from ..errors import UserError
from .atomic import atomic_path


def _to_uint8(colors: np.ndarray) -> np.ndarray:
    colors = np.asarray(colors)
    if colors.dtype != np.uint8:
        colors = np.clip(np.round(colors * 255.0), 0, 255).astype(np.uint8)
    return colors


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray | None = None,
              colors: np.ndarray | None = None, normals: np.ndarray | None = None) -> None:
    """Write a binary PLY mesh (with ``faces``) or point cloud (without), atomically.

    Args:
        vertices: [N, 3] positions in metres.
        faces: [M, 3] vertex indices, or None for a point cloud.
        colors: [N, 3] RGB, floats in [0, 1] or uint8.
        normals: [N, 3] vertex normals (meshes and point clouds).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    vertex_colors = None if colors is None else _to_uint8(colors)
    if faces is not None:
        geom = trimesh.Trimesh(vertices, np.asarray(faces, dtype=np.int64), vertex_colors=vertex_colors,
                               vertex_normals=normals, process=False)
        data = trimesh.exchange.ply.export_ply(geom, encoding="binary",
                                               include_attributes=normals is not None)
    else:
        geom = trimesh.PointCloud(vertices, colors=vertex_colors)
        if normals is not None:
            geom.vertex_normals = np.asarray(normals, dtype=np.float64)
        data = trimesh.exchange.ply.export_ply(geom, encoding="binary", vertex_normal=normals is not None)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def read_ply(path: str | Path) -> trimesh.Trimesh | trimesh.PointCloud:
    """Read a PLY mesh or point cloud (trimesh object, vertices in metres, not reprocessed)."""
    path = Path(path)
    if not path.is_file():
        raise UserError("PLY file not found", path=path)
    try:
        geom = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many types for bad files
        raise UserError(f"not a readable PLY ({type(e).__name__}: {e})", path=path) from None
    if not isinstance(geom, (trimesh.Trimesh, trimesh.PointCloud)):
        raise UserError("PLY holds neither a mesh nor a point cloud", path=path)
    return geom
