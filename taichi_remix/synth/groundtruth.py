"""Ground-truth geometry beyond the poses: the scene mesh and the surface the cameras saw."""

from __future__ import annotations

import numpy as np

from .scene import Scene
from .texture import surface_color

MESH_STEP = 0.05  # largest mesh cell: planar faces are exact anyway, the cells carry the colours


def scene_mesh(scene: Scene, step: float = MESH_STEP) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every primitive as one triangle soup (a mesh per primitive; hidden faces are kept).

    Returns:
        vertices [V, 3], faces [F, 3], vertex colours [V, 3] in [0, 1], vertex normals [V, 3].
    """
    verts, faces, colors, normals = [], [], [], []
    offset = 0
    for prim in scene.primitives:
        q, f, n_local = prim.local_mesh(step)
        n_world = n_local @ prim.rot.T
        verts.append(prim.to_world(q))
        faces.append(f + offset)
        colors.append(surface_color(prim.material, q, n_local, n_world))
        normals.append(n_world)
        offset += len(q)
    return tuple(np.concatenate(a) for a in (verts, faces, colors, normals))  # type: ignore[return-value]


class SurfacePoints:
    """Observed surface points, one per world-aligned voxel (``floor(p / voxel)``, see :meth:`add`):
    the first point seen in each is kept.

    Occupancy is a bit per voxel of the scene's bounding box (about 30 MB for the apartment at
    1 cm), so adding a frame costs a lookup per pixel whatever the sequence length.
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray, voxel: float = 0.01):
        self.voxel = voxel
        self.first = np.floor(np.asarray(lo) / voxel).astype(np.int64) - 1
        self.dims = np.floor(np.asarray(hi) / voxel).astype(np.int64) + 2 - self.first
        self.bits = np.zeros(int(np.prod(self.dims)) // 8 + 1, dtype=np.uint8)
        self._chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, points: np.ndarray, colors: np.ndarray, normals: np.ndarray) -> None:
        """Keep those of ``points`` [N, 3] (with colours and normals) whose voxels are new."""
        # Snapping to 1e-4 voxel first puts a plane lying on a voxel boundary (a floor at z = 0 hit
        # at z = +-1e-16) into one layer of voxels, not two.
        cell = np.floor(np.round(points / self.voxel, 4)).astype(np.int64)
        cell = np.clip(cell - self.first, 0, self.dims - 1)
        key = (cell[:, 0] * self.dims[1] + cell[:, 1]) * self.dims[2] + cell[:, 2]
        fresh = np.flatnonzero(((self.bits[key >> 3] >> (key & 7).astype(np.uint8)) & 1) == 0)
        new_keys, first = np.unique(key[fresh], return_index=True)
        keep = fresh[first]
        np.bitwise_or.at(self.bits, new_keys >> 3, (1 << (new_keys & 7)).astype(np.uint8))
        self._chunks.append((points[keep], colors[keep], normals[keep]))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points [M, 3], colours [M, 3] and normals [M, 3] kept so far."""
        if not self._chunks:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
        return tuple(np.concatenate(a) for a in zip(*self._chunks))  # type: ignore[return-value]

    def __len__(self) -> int:
        return sum(len(c[0]) for c in self._chunks)
