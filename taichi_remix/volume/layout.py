"""The sparse storage of a TSDF volume: Taichi fields under a pointer hierarchy of 8^3 voxel blocks.

Blocks are addressed by their world block coordinate modulo the ring size ``ring_blocks`` (per axis),
so a volume whose valid region (its *window*) is at most the ring size never aliases two blocks, and a
window that moves only frees the blocks that leave it (see :mod:`.moving`). Voxel ``i`` (a world integer
index) sits at world position ``i * voxel_size``: integration, queries and meshes share this convention.

Layout (measured fastest in DESIGN.md): ``pointer -> pointer -> pointer -> dense(8^3)``; each pointer
level has at most 16 cells per axis. The deepest pointer cell (one per block) also holds ``stamp``, the
last frame that touched the block, used to list each frame's blocks without duplicates.
"""

from __future__ import annotations

from dataclasses import dataclass

import taichi as ti

BLOCK = 8  # voxels per block edge
BLOCK_VOXELS = BLOCK**3


def _split_levels(n: int) -> tuple[int, ...]:
    """Per-level pointer sizes (each <= 16, powers of two) whose product is ``n`` (a power of two)."""
    if n < 1 or n & (n - 1):
        raise ValueError(f"ring size must be a power of two, got {n}")
    levels = []
    while n > 16:
        levels.append(16)
        n //= 16
    levels.append(n)
    return tuple(levels)


def ring_size_for(extent_blocks: float) -> int:
    """The smallest power of two >= ``extent_blocks`` (at least 16)."""
    n = 16
    while n < extent_blocks:
        n *= 2
    return n


@dataclass(frozen=True)
class VolumeFields:
    """The Taichi fields of one volume (created by :func:`allocate_fields`)."""

    tsdf: ti.Field
    """Per voxel: truncated signed distance in truncation units, in [-1, 1]."""
    weight: ti.Field
    """Per voxel: accumulated integration weight (0 = unobserved)."""
    color: ti.Field | None
    """Per voxel: RGB in [0, 1] (a 3-vector field), or None for a geometry-only volume."""
    color_weight: ti.Field | None
    """Per voxel: weight of the colour average (colour is fused only inside the truncation band)."""
    stamp: ti.Field
    """Per block: the last frame id that touched it (0 = never)."""
    block_snode: ti.SNode
    """The deepest pointer level: one cell per block; struct-for over it visits active blocks."""
    root_snode: ti.SNode
    """The top pointer level; deactivating it frees the whole volume."""
    ring_blocks: int
    """Blocks per axis addressed by the ring."""


def allocate_fields(ring_blocks: int, with_color: bool) -> VolumeFields:
    """Create the sparse fields of a volume with ``ring_blocks`` blocks per axis in its ring."""
    levels = _split_levels(ring_blocks)
    tsdf = ti.field(ti.f32)
    weight = ti.field(ti.f32)
    stamp = ti.field(ti.i32)
    color = ti.Vector.field(3, ti.f32) if with_color else None
    color_weight = ti.field(ti.f32) if with_color else None
    root = ti.root.pointer(ti.ijk, levels[0])
    node = root
    for n in levels[1:]:
        node = node.pointer(ti.ijk, n)
    node.place(stamp)
    voxels = node.dense(ti.ijk, BLOCK)
    voxels.place(tsdf, weight)
    if with_color:
        voxels.place(color, color_weight)
    return VolumeFields(tsdf, weight, color, color_weight, stamp, node, root, ring_blocks)
