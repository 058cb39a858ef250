"""A sparse volume's blocks as numpy arrays, out (meshes, checkpoints, comparisons) and back in (a restored
checkpoint): kernels over any :class:`~.sparse.SparseVolume` passed as a template."""

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np
import taichi as ti
import torch

from .layout import BLOCK, encode_tsdf

if TYPE_CHECKING:
    from .sparse import SparseVolume


@dataclass(frozen=True)
class BlockData:
    """A copy of a volume's allocated blocks in numpy (for meshes, checkpoints and comparisons)."""

    coords: np.ndarray
    """[B, 3] int32 world block coordinates (voxel ``coords * 8 + (i, j, k)``), sorted."""
    tsdf: np.ndarray
    """[B, 8, 8, 8] float32."""
    weight: np.ndarray
    """[B, 8, 8, 8] float32 (0 = unobserved)."""
    color: np.ndarray | None
    """[B, 8, 8, 8, 3] float32 in [0, 1], or None for a geometry-only volume."""
    color_weight: np.ndarray | None = None
    """[B, 8, 8, 8] float32 weights of the colour average (0: no colour observed), or None."""

    def __getstate__(self) -> dict:
        """The arrays as tensors sharing their memory: ``torch.save`` writes a tensor's bytes straight to its
        file, where a numpy array is first copied into the pickle (a lite run's 221 MB checkpoint took
        1.6-2.4 s to write with its blocks as arrays, 0.75-0.8 s as tensors)."""
        arrays = {f.name: getattr(self, f.name) for f in fields(self)}
        return {name: None if a is None else torch.from_numpy(a) for name, a in arrays.items()}

    def __setstate__(self, state: dict) -> None:
        # .cpu(): a checkpoint's tensors are loaded on the run's device, which may be a GPU
        for name, value in state.items():
            object.__setattr__(self, name, None if value is None else value.cpu().numpy())


@ti.kernel
def _list_blocks(vol: ti.template(), coords: ti.types.ndarray()) -> ti.i32:
    n = 0
    for b in ti.grouped(vol.fields.block_snode):
        k = ti.atomic_add(n, 1)
        if k < coords.shape[0]:
            world = vol.window_block(b)
            for a in ti.static(range(3)):
                coords[k, a] = world[a]
    return n


@ti.kernel
def _copy_blocks(vol: ti.template(), coords: ti.types.ndarray(), tsdf: ti.types.ndarray(),
                 weight: ti.types.ndarray(), color: ti.types.ndarray(), color_weight: ti.types.ndarray(), raw: ti.i32):
    for k, i, j, l in ti.ndrange(coords.shape[0], BLOCK, BLOCK, BLOCK):
        voxel = ti.Vector([coords[k, 0], coords[k, 1], coords[k, 2]]) * BLOCK + ti.Vector([i, j, l])
        s = vol.slot(voxel)
        w = vol.fields.weight[s]
        tsdf[k, i, j, l] = vol.fields.tsdf[s] if w > 0 or raw else 1.0  # unobserved reads as free space
        weight[k, i, j, l] = w
        if ti.static(vol.with_color):
            for a in ti.static(range(3)):
                color[k, i, j, l, a] = vol.fields.color[s][a]
            color_weight[k, i, j, l] = vol.fields.color_weight[s]


@ti.kernel
def _write_blocks(vol: ti.template(), coords: ti.types.ndarray(), tsdf: ti.types.ndarray(),
                  weight: ti.types.ndarray(), color: ti.types.ndarray(), color_weight: ti.types.ndarray(),
                  frame_id: ti.i32):
    for k, i, j, l in ti.ndrange(coords.shape[0], BLOCK, BLOCK, BLOCK):
        voxel = ti.Vector([coords[k, 0], coords[k, 1], coords[k, 2]]) * BLOCK + ti.Vector([i, j, l])
        s = vol.slot(voxel)  # writing allocates the block
        if i == 0 and j == 0 and l == 0:
            vol.fields.stamp[s // BLOCK] = frame_id  # stamped: a restored block is not counted as new
        vol.fields.tsdf[s] = tsdf[k, i, j, l]
        vol.fields.weight[s] = weight[k, i, j, l]
        if ti.static(vol.nearest_codes):
            vol._set_code(s, encode_tsdf(tsdf[k, i, j, l], weight[k, i, j, l]))
        if ti.static(vol.with_color):
            for a in ti.static(range(3)):
                vol.fields.color[s][a] = color[k, i, j, l, a]
            vol.fields.color_weight[s] = color_weight[k, i, j, l]


@ti.kernel
def _set_listed(vol: ti.template(), coords: ti.types.ndarray()):
    for k in range(coords.shape[0]):
        vol.listed[k] = ti.Vector([coords[k, 0], coords[k, 1], coords[k, 2]])
    vol.n_listed[None] = coords.shape[0]


def export_blocks(vol: "SparseVolume", raw: bool = False) -> BlockData:
    """Copy every allocated block of ``vol`` to numpy, sorted by world block coordinate.

    Args:
        raw: copy the stored values exactly, colour weights included (for checkpoints); otherwise
            unobserved voxels read as free space (TSDF 1).
    """
    n = int(vol._count_blocks())
    coords = np.zeros((n, 3), np.int32)
    if n:
        _list_blocks(vol, coords)
    coords = coords[np.lexsort(coords.T[::-1])]
    tsdf = np.zeros((n, BLOCK, BLOCK, BLOCK), np.float32)
    weight = np.zeros_like(tsdf)
    shape = (n if vol.with_color else 1, BLOCK, BLOCK, BLOCK)
    color, color_weight = np.zeros((*shape, 3), np.float32), np.zeros(shape, np.float32)
    if n:
        _copy_blocks(vol, coords, tsdf, weight, color, color_weight, int(raw))
    return BlockData(coords, tsdf, weight, color if vol.with_color else None,
                     color_weight if vol.with_color else None)


def write_blocks(vol: "SparseVolume", blocks: BlockData, frame_id: int) -> None:
    """Write ``blocks`` (from :func:`export_blocks` with ``raw``) into the empty ``vol``, stamped ``frame_id``,
    their nearest-voxel codes assigned where the volume keeps them."""
    n = len(blocks.coords)
    if not n:
        return
    _set_listed(vol, blocks.coords)
    if vol.code_pool is not None:
        vol.code_pool.assign(vol.listed, n)
    dummy = np.zeros((1, BLOCK, BLOCK, BLOCK), np.float32)
    color = blocks.color if blocks.color is not None else np.zeros((1, BLOCK, BLOCK, BLOCK, 3), np.float32)
    _write_blocks(vol, blocks.coords, blocks.tsdf, blocks.weight, color,
                  blocks.color_weight if blocks.color_weight is not None else dummy, frame_id)
