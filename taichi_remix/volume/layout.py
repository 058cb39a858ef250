"""The sparse storage of a TSDF volume: Taichi fields under a pointer hierarchy of 8^3 voxel blocks.

Blocks are addressed by their world block coordinate modulo the ring size ``ring_blocks`` (per axis),
so a volume whose valid region (its *window*) is at most the ring size never aliases two blocks, and a
window that moves only frees the blocks that leave it (see :mod:`.moving`). Voxel ``i`` (a world integer
index) sits at world position ``i * voxel_size``: integration, queries and meshes share this convention.

Layout: ``dense -> pointer(16) [-> pointer(16)] -> dense(8^3)``, pointer levels of 16 cells per axis (the
fastest arrangement measured in DESIGN.md) under a small dense top level. As few pointer levels as
possible: Taichi 1.7.4 on the CPU hangs or crashes once a process holds about 16 pointer SNodes in all,
so a run's three volumes use one (moving volume) or two (coarse grid, fine volume) each. The pointer
level right under the dense top is fully allocated, so its cells are kept under 128^3 (16 MB).
The deepest pointer cell (one per block) also holds ``stamp``, the last frame that touched the block,
used to list each frame's blocks without duplicates, and, in a volume that is tracked against (the
coarse grid), a second dense 8^3 child of one byte per voxel: the TSDF coded in 8 bits
(:data:`CODE_SCALE`), 0 where unobserved. The tracker's nearest-voxel lookups read that byte alone, a
512-byte block instead of the 4 KiB of f32 TSDF and weight, two tree walks and fewer cache misses:
scoring a template on 640x480 frames took 1.5-1.9x less time (bench/track.py; the coarse grid's
trilinear scoring 1.3-1.7x). A small ring (the moving volume's window) keeps its codes outside the tree,
in a pool found through a dense block table (:mod:`.code_pool`).
"""

from __future__ import annotations

from dataclasses import dataclass

import taichi as ti

BLOCK = 8  # voxels per block edge
BLOCK_VOXELS = BLOCK**3
CODE_SCALE = 127.0
"""Nearest codes: TSDF t in [-1, 1] is stored as ``round((t + 1) * CODE_SCALE) + 1`` in 1..255, 0 = unobserved."""


@ti.func
def encode_tsdf(tsdf, weight):
    """The 8-bit nearest code of a voxel's TSDF (0 where its weight is 0: unobserved)."""
    code = 0
    if weight > 0:
        code = ti.cast(ti.round((ti.math.clamp(tsdf, -1.0, 1.0) + 1.0) * CODE_SCALE), ti.i32) + 1
    return ti.cast(code, ti.u8)


@ti.func
def decode_tsdf(code):
    """The TSDF of a nonzero nearest code (as an i32), to within 1 / (2 * CODE_SCALE)."""
    return (code - 1) * (1.0 / CODE_SCALE) - 1.0


def _split_levels(n: int) -> tuple[int, tuple[int, ...]]:
    """(dense top size, pointer sizes) per axis whose product is the ring size ``n`` (a power of two)."""
    if n < 16 or n & (n - 1):
        raise ValueError(f"ring size must be a power of two >= 16, got {n}")
    pointers = [16]
    while n // 16 ** len(pointers) > 8 and n // 16 ** (len(pointers) - 1) > 128:
        pointers.append(16)
    return n // 16 ** len(pointers), tuple(pointers)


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
    pointer_snodes: tuple[ti.SNode, ...]
    """The pointer levels, top first; deactivating them frees the whole volume."""
    ring_blocks: int
    """Blocks per axis addressed by the ring."""
    code: ti.Field | None = None
    """Per voxel: the TSDF in 8 bits for nearest-voxel lookups (0 = unobserved), or None."""


def allocate_fields(ring_blocks: int, with_color: bool, with_codes: bool = False) -> VolumeFields:
    """Create the sparse fields of a volume with ``ring_blocks`` blocks per axis in its ring (with the
    8-bit nearest codes when ``with_codes``)."""
    top, pointers = _split_levels(ring_blocks)
    tsdf = ti.field(ti.f32)
    weight = ti.field(ti.f32)
    stamp = ti.field(ti.i32)
    color = ti.Vector.field(3, ti.f32) if with_color else None
    color_weight = ti.field(ti.f32) if with_color else None
    node = ti.root.dense(ti.ijk, top)
    pointer_nodes = []
    for n in pointers:
        node = node.pointer(ti.ijk, n)
        pointer_nodes.append(node)
    node.place(stamp)
    voxels = node.dense(ti.ijk, BLOCK)
    voxels.place(tsdf, weight)
    if with_color:
        voxels.place(color, color_weight)
    code = ti.field(ti.u8) if with_codes else None
    if with_codes:
        node.dense(ti.ijk, BLOCK).place(code)
    return VolumeFields(tsdf, weight, color, color_weight, stamp, node, tuple(pointer_nodes), ring_blocks, code)
