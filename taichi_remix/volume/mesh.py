"""Mesh extraction: marching cubes (scikit-image) over a volume's allocated blocks.

Blocks are pasted into dense chunks of 16^3 blocks with a one-voxel border shared with the next chunk,
so the chunk meshes meet exactly; a triangle is kept only when all 8 voxels of its cube are observed
(no surfaces between observed and unobserved space). Vertex colours are the volume's trilinear RGB.
"""

from dataclasses import dataclass

import numpy as np
import torch
from skimage.measure import marching_cubes

from .layout import BLOCK
from .query import query
from .sparse import BlockData, SparseVolume

CHUNK_BLOCKS = 16


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in world metres."""

    vertices: np.ndarray
    """[V, 3] float64."""
    faces: np.ndarray
    """[F, 3] int64."""
    colors: np.ndarray | None
    """[V, 3] float32 RGB in [0, 1], or None."""


def _chunk_arrays(blocks: BlockData, chunk: np.ndarray, members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense TSDF and observed-mask of one chunk (plus its shared border) from the blocks that touch it."""
    size = CHUNK_BLOCKS * BLOCK + 1
    tsdf = np.ones((size,) * 3, np.float32)
    observed = np.zeros((size,) * 3, bool)
    origin = chunk * CHUNK_BLOCKS
    for k in members:
        lo = (blocks.coords[k] - origin) * BLOCK
        hi = np.minimum(lo + BLOCK, size)
        src = tuple(slice(0, h - l) for l, h in zip(lo, hi))
        dst = tuple(slice(l, h) for l, h in zip(lo, hi))
        tsdf[dst] = blocks.tsdf[k][src]
        observed[dst] = blocks.weight[k][src] > 0
    return tsdf, observed


def _cube_observed(observed: np.ndarray) -> np.ndarray:
    """[n-1]^3 mask of cubes whose 8 corner voxels are all observed."""
    o = observed
    return (o[:-1, :-1, :-1] & o[1:, :-1, :-1] & o[:-1, 1:, :-1] & o[:-1, :-1, 1:]
            & o[1:, 1:, :-1] & o[1:, :-1, 1:] & o[:-1, 1:, 1:] & o[1:, 1:, 1:])


def extract_mesh(vol: SparseVolume, with_color: bool = True) -> Mesh:
    """Marching-cubes mesh of the zero level set of ``vol`` (world metres, colours from the volume)."""
    blocks = vol.export_blocks()
    all_v, all_f, n_v = [], [], 0
    if len(blocks.coords):
        chunk_of = np.floor_divide(blocks.coords, CHUNK_BLOCKS)
        # A block also feeds the border layer of the chunks below it along each axis.
        for chunk in np.unique(chunk_of, axis=0):
            lo, hi = chunk * CHUNK_BLOCKS, chunk * CHUNK_BLOCKS + CHUNK_BLOCKS
            members = np.flatnonzero(np.all((blocks.coords >= lo) & (blocks.coords <= hi), axis=1))
            tsdf, observed = _chunk_arrays(blocks, chunk, members)
            if tsdf.min() > 0 or tsdf.max() < 0:
                continue
            verts, faces, _, _ = marching_cubes(tsdf, level=0.0, allow_degenerate=False)
            cube = np.clip(np.floor(verts[faces].mean(axis=1)).astype(int), 0, tsdf.shape[0] - 2)
            keep = _cube_observed(observed)[cube[:, 0], cube[:, 1], cube[:, 2]]
            faces = faces[keep]
            if not len(faces):
                continue
            used, faces = np.unique(faces, return_inverse=True)
            verts = (verts[used] + chunk * CHUNK_BLOCKS * BLOCK) * vol.voxel_size
            all_v.append(verts)
            all_f.append(faces.reshape(-1, 3) + n_v)
            n_v += len(verts)
    vertices = np.concatenate(all_v) if all_v else np.zeros((0, 3))
    faces = np.concatenate(all_f).astype(np.int64) if all_f else np.zeros((0, 3), np.int64)
    vertices, faces = weld(vertices, faces, vol.voxel_size)
    colors = None
    if with_color and vol.with_color and len(vertices):
        _, rgb, _ = query(vol, torch.from_numpy(vertices.astype(np.float32)))
        colors = rgb.numpy()
    return Mesh(vertices, faces, colors)


def weld(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge the duplicate vertices that neighbouring chunks (grid step ``spacing``) create on their
    shared border; drop the faces that collapse."""
    if not len(vertices):
        return vertices, faces
    keys = np.round(vertices / (spacing * 1e-3)).astype(np.int64)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    good = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return vertices[first], faces[good]
