"""The nearest codes of a small ring (the moving volume's window) in a pool found through a block table.

The tracker's nearest-voxel lookups read one 8-bit code per point (:mod:`.layout`). Placed under the
block pointer, each lookup walks the pointer tree; a ring of at most :data:`TABLE_MAX_RING` blocks per
axis instead keeps a dense table of one i32 per ring block (8 MiB at 128^3), the block's slot in a pool
of 512-byte code blocks (slot 0 stays all zero, so a block without one reads as unobserved with no test).
A lookup is two loads: scoring one 640x480 frame's templates took 1.3-1.6x less time than through the
tree on a loaded machine and about 8 % less on a quiet one (the same kernel on both layouts, one
process). The pool grows in chunks of :data:`CHUNK_BLOCKS` under one 1-D pointer level; slots freed by
blocks that leave the window are zeroed and reused.
"""

import taichi as ti

from .layout import BLOCK, BLOCK_VOXELS

TABLE_MAX_RING = 128
"""Rings of at most this many blocks per axis keep their codes in a pool (the table is 4 bytes a block)."""
CHUNK_BLOCKS = 64
"""Code blocks per allocation of the pool (32 KiB)."""


@ti.data_oriented
class CodePool:
    """Code blocks for up to ``capacity`` blocks of a ring of ``ring_blocks`` blocks per axis."""

    def __init__(self, ring_blocks: int, capacity: int):
        self.ring_blocks = ring_blocks
        self.table = ti.field(ti.i32, shape=(ring_blocks,) * 3)
        """Pool slot of each ring block (0: none)."""
        self.codes = ti.field(ti.u8)
        chunks = -(-(capacity + 1) // CHUNK_BLOCKS)
        self.chunk_snode = ti.root.pointer(ti.i, chunks)
        self.chunk_snode.dense(ti.i, CHUNK_BLOCKS * BLOCK_VOXELS).place(self.codes)
        self.free = ti.field(ti.i32, shape=capacity + 1)
        """A stack of the released slots."""
        self.state = ti.field(ti.i32, shape=2)
        """[the next never used slot, the released slots on the stack]"""
        self.clear()

    def clear(self) -> None:
        """Release every slot."""
        self.chunk_snode.deactivate_all()
        self.table.fill(0)
        self.state[0] = 1
        self.state[1] = 0

    @ti.func
    def _index(self, s):
        """Pool index of the code of ring voxel ``s`` (a block without a slot gives slot 0's zeros)."""
        local = s & (BLOCK - 1)
        return self.table[s >> 3] * BLOCK_VOXELS + (local[0] * BLOCK + local[1]) * BLOCK + local[2]

    @ti.func
    def read(self, s):
        """The code of ring voxel ``s`` (0 where its block has no slot)."""
        return self.codes[self._index(s)]

    @ti.func
    def write(self, s, code):
        """Set the code of ring voxel ``s``, whose block holds a slot (:meth:`assign`, which allocated its
        chunk: a kernel that writes may turn activation off, ``ti.no_activate(chunk_snode)``)."""
        self.codes[self._index(s)] = code

    @ti.kernel
    def assign(self, blocks: ti.template(), n: ti.i32):
        """Give each of the first ``n`` blocks of ``blocks`` (world or ring block coordinates) that has no
        slot one: a released slot (already zeroed) or a new one."""
        ti.loop_config(serialize=True)
        for k in range(n):
            b = blocks[k] & (self.ring_blocks - 1)
            if self.table[b] == 0:
                slot = 0
                if self.state[1] > 0:
                    self.state[1] -= 1
                    slot = self.free[self.state[1]]
                else:
                    slot = self.state[0]
                    self.state[0] += 1
                    ti.activate(self.chunk_snode, [slot // CHUNK_BLOCKS])  # so that writes need not activate
                self.table[b] = slot

    @ti.kernel
    def _release(self, blocks: ti.template(), n: ti.i32):
        ti.loop_config(serialize=True)
        for k in range(n):
            b = blocks[k] & (self.ring_blocks - 1)
            slot = self.table[b]
            if slot > 0:
                self.table[b] = 0
                self.free[self.state[1]] = slot
                self.state[1] += 1

    @ti.kernel
    def _zero(self, first: ti.i32, last: ti.i32):
        for k, i in ti.ndrange((first, last), BLOCK_VOXELS):
            self.codes[self.free[k] * BLOCK_VOXELS + i] = 0

    def release(self, blocks, n: int) -> None:
        """Return the slots of the first ``n`` blocks of ``blocks`` (a vector field of block coordinates) to
        the pool, zeroed for their next block."""
        first = int(self.state[1])
        self._release(blocks, n)
        self._zero(first, int(self.state[1]))
