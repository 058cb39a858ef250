"""Checks of the PLY meshes a run writes: colours without black, unit normals on the free side."""

from pathlib import Path

import numpy as np
import trimesh


def _winding_normals(mesh: trimesh.Trimesh) -> np.ndarray:
    """[V, 3] the area-weighted normals of each vertex's faces, from their winding."""
    acc = np.zeros_like(mesh.vertices)
    weighted = mesh.face_normals * mesh.area_faces[:, None]
    for k in range(3):
        np.add.at(acc, mesh.faces[:, k], weighted)
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)


def check_mesh_file(path: Path) -> None:
    """Assert that a written mesh has no pure black vertex (the synthetic scenes hold no black) and unit
    vertex normals on the side its faces are wound towards (marching cubes winds them towards free
    space, where the cameras were)."""
    mesh = trimesh.load(path, process=False)
    rgb = mesh.visual.vertex_colors[:, :3]
    assert not np.all(rgb == 0, axis=1).any(), f"{path.name}: black vertices"
    with open(path, "rb") as f:
        normals = trimesh.exchange.ply.load_ply(f).get("vertex_normals")
    assert normals is not None, f"{path.name}: no vertex normals in the file"
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-3)
    assert np.median(np.sum(normals * _winding_normals(mesh), axis=1)) > 0.5, f"{path.name}: normals inward"
