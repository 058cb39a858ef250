"""A sparse TSDF (+ RGB) volume in Taichi fields, allocated only near observed surfaces.

One type serves the global coarse grid, the fine fusion volume and the moving volume: they differ in
voxel size, truncation, weight cap and in their *window*, the box of world blocks the volume may hold.
A static volume's window is its whole ring (e.g. +-819 m for 10 cm voxels); the moving volume's window
follows the camera (:mod:`.moving`).
"""

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti
import torch

from ..errors import UserError
from .blocks import BlockData, export_blocks, write_blocks
from .code_pool import TABLE_MAX_RING
from .frame_depth import SMOOTH_PER_VOXEL_BLOCK, depth_at, mark_smooth_quads
from .layout import BLOCK, BLOCK_VOXELS, encode_tsdf, ring_size_for
from .storage import VolumeStorage, reuse

# Blocks one frame may touch; a 640x480 frame at 1 cm touches well under 20 000.
MAX_TOUCHED_BLOCKS = 1 << 18

# Pixel stride of the pass that lists a frame's blocks (Open3D's DepthTouch uses 4). The pass took half of
# a 2 cm frame's integration at stride 1; each voxel of a listed block still projects into the whole
# image, so a coarser pass only misses blocks whose band falls between the sampled rays. 30 frames of the
# 640x480 room: at stride 2 the voxels within the truncation band were 99.88 % (1 cm) and 99.996 % (2 cm)
# of those at stride 1 (at stride 4: 99.3 %), integration 1.7x (1 cm) and 2.3x (2 cm) faster.
TOUCH_STRIDE = 2

# Blocks this wide or wider (2 cm voxels up: the building preset's moving volume, every coarse grid) are
# listed from every fourth pixel instead: the gaps between sampled rays are small against a block. Same
# room: at 2 cm stride 4 kept 99.997 % of stride 2's band voxels and made integration 17 % faster (at 1 cm
# it would keep 99.935 %, 10 % faster).
WIDE_BLOCK = 0.16
WIDE_BLOCK_TOUCH_STRIDE = 4

# Voxels up to this many truncation distances behind the measured depth are updated (clamped to -1).
# With the usual cut at one truncation, noise drops the voxels just behind the surface whose noisy
# SDF fell below -trunc, so the average near the surface is biased positive and the zero crossing sits
# behind the true surface (about 6 mm at 4 m with Kinect noise). Frame-to-model tracking then walks the
# camera forward frame after frame: 4.5 cm ATE over 200 noisy frames, 0.24 cm over 120 with this band.
BEHIND_BAND = 2.0

# Taichi 1.7.4 on the CPU segfaults once one pointer tree's cells hold about 2 GiB (measured: 165k colour
# blocks of 12 KiB, 480k geometry blocks of 4 KiB); a volume stops short of it with VolumeFull instead.
# Blocks are allocated while a frame is fused, so the check after each frame keeps half the tree free:
# a frame whose pose ran away touched 25k new blocks at 320x240 and would cross a 90 % mark.
TREE_BYTES = 2 << 30
USABLE_FRACTION = 0.5


class VolumeFull(UserError):
    """A volume cannot take a frame without exceeding what its sparse storage can address (the user can
    pick larger voxels or a shorter depth range)."""


@dataclass(frozen=True)
class MemoryUse:
    """Memory of a volume's allocated blocks."""

    blocks: int
    """Allocated (active) blocks."""
    bytes: int
    """Bytes of voxel data in those blocks."""


@ti.data_oriented
class SparseVolume:
    """A sparse TSDF volume of 8^3-voxel blocks under a pointer hierarchy.

    Args:
        voxel_size: voxel edge in metres; voxel ``i`` sits at world position ``i * voxel_size``.
        trunc: truncation distance in metres; stored TSDF values are in units of it, in [-1, 1].
        max_weight: cap on the per-voxel weight (the running average keeps adapting beyond it);
            ``inf`` for exact de-integration.
        extent: metres per axis the ring must address (the window size for a moving volume; the
            default addresses at least +-500 m).
        with_color: also fuse RGB (only inside the truncation band).
        nearest_codes: also keep the TSDF in 8 bits per voxel for fast nearest-voxel lookups
            (:func:`~taichi_remix.volume.query.nearest_tsdf`; the volume tracked against).
    """

    def __init__(self, voxel_size: float, trunc: float, max_weight: float = math.inf,
                 extent: tuple[float, float, float] | None = None, with_color: bool = True,
                 nearest_codes: bool = False):
        if voxel_size <= 0 or trunc <= 0:
            raise ValueError(f"voxel_size and trunc must be positive, got {voxel_size}, {trunc}")
        self.voxel_size = float(voxel_size)
        self.trunc = float(trunc)
        self.max_weight = float(max_weight)
        self.block_size = self.voxel_size * BLOCK
        self.touch_stride = WIDE_BLOCK_TOUCH_STRIDE if self.block_size >= WIDE_BLOCK - 1e-9 else TOUCH_STRIDE
        """Pixel stride of the pass that lists a frame's blocks."""
        self.smooth_per_voxel = self.block_size >= SMOOTH_PER_VOXEL_BLOCK - 1e-9
        """Whether a voxel tests the pixels of its bilinear depth itself (no pass over the frame first)."""
        extent = tuple(extent or (1000.0, 1000.0, 1000.0))
        self._extent = extent
        window = [math.ceil(e / self.block_size) + 1 for e in extent]
        self.ring_blocks = ring_size_for(max(window))
        self.with_color = with_color
        self.nearest_codes = nearest_codes
        self._voxel_bytes = 8 + (16 if with_color else 0) + (1 if nearest_codes else 0)
        self.capacity = int(USABLE_FRACTION * TREE_BYTES / (BLOCK_VOXELS * self._voxel_bytes))
        """Blocks this volume may allocate (Taichi crashes beyond TREE_BYTES in one sparse tree)."""
        pooled = nearest_codes and self.ring_blocks <= TABLE_MAX_RING
        self.pooled_codes = pooled
        layout = (self.ring_blocks, with_color, nearest_codes, self.capacity if pooled else 0, MAX_TOUCHED_BLOCKS,
                  self.capacity)
        storage, reused = reuse(self, ("volume", *layout), lambda: VolumeStorage.allocate(*layout))
        self.fields = storage.fields
        self.code_pool = storage.code_pool
        """The nearest codes of a small ring (a moving window), found through a block table."""
        self._window_lo, self._window_size = storage.window_lo, storage.window_size
        self._touched, self._n_touched, self._n_new = storage.touched, storage.n_touched, storage.n_new
        self.listed, self.n_listed = storage.listed, storage.n_listed
        """Every allocated block's world coordinate (the first ``n_listed[None]``), in no order: a kernel over
        all blocks loops over them (a struct-for over a fine volume's tree first spent 10 ms listing 4000
        blocks of 1 cm voxels)."""
        self.window_blocks = tuple(min(w, self.ring_blocks) for w in window)
        self._window_size[None] = self.window_blocks
        self.set_window_lo(tuple(-(w // 2) for w in self.window_blocks))
        self._frame_id = 0
        self._last_touched = 0
        self._allocated = 0
        """Blocks allocated, counted as frames allocate them (listing a tree of blocks took 10-20 ms a frame)."""
        if reused:
            self.clear()  # the blocks of the volume that had these fields

    # ----- window -----------------------------------------------------------------------------------
    @property
    def window_lo(self) -> tuple[int, int, int]:
        """Lowest world block coordinate of the window, per axis."""
        return tuple(int(v) for v in self._window_lo[None])

    def set_window_lo(self, lo: tuple[int, int, int]) -> None:
        """Move the window's lower corner (callers must first free blocks that leave it)."""
        self._window_lo[None] = [int(v) for v in lo]

    @ti.func
    def in_window(self, block):
        rel = block - self._window_lo[None]
        return (rel >= 0).all() and (rel < self._window_size[None]).all()

    @ti.func
    def slot(self, voxel):
        """Field index of world voxel index ``voxel`` (ring addressing)."""
        return voxel & (self.fields.ring_blocks * BLOCK - 1)  # floor-mod by a power of two

    @ti.func
    def window_block(self, ring_block):
        """The world block coordinate of the window's block in ring slot ``ring_block`` (a struct-for index)."""
        lo = self._window_lo[None]
        return lo + (ring_block - lo) % self.fields.ring_blocks

    @ti.func
    def block_of(self, voxel):
        return voxel >> 3  # arithmetic shift: floor division by BLOCK = 8

    @ti.func
    def is_observed(self, voxel) -> ti.i32:
        """Whether world voxel ``voxel`` lies in the window, in an allocated block, with weight > 0."""
        ok = 0
        if self.in_window(self.block_of(voxel)):
            ok = self.fields.weight[self.slot(voxel)] > 0  # an unallocated block reads as weight 0
        return ok

    @ti.func
    def nearest_code(self, voxel):
        """The 8-bit code of world voxel ``voxel`` (0 where unobserved or outside the window)."""
        code = ti.cast(0, ti.u8)
        if self.in_window(self.block_of(voxel)):
            if ti.static(self.pooled_codes):
                code = self.code_pool.read(self.slot(voxel))
            else:
                code = self.fields.code[self.slot(voxel)]  # an unallocated block reads as 0
        return code

    @ti.func
    def _set_code(self, s, code):
        if ti.static(self.pooled_codes):
            self.code_pool.write(s, code)
        else:
            self.fields.code[s] = code

    # ----- integration ------------------------------------------------------------------------------
    def integrate(self, depth, rgb, intrinsics, pose: np.ndarray, sign: int = 1) -> int:
        """Fuse (``sign=1``) or de-integrate (``sign=-1``) one frame.

        Args:
            depth: [H, W] float32 metres (0 = missing), numpy or a contiguous torch tensor.
            rgb: [H, W, 3] uint8 (ignored by a geometry-only volume), numpy or torch.
            intrinsics: :class:`~taichi_remix.geometry.Intrinsics` of ``depth``.
            pose: 4x4 camera-to-world.
            sign: +1 to integrate, -1 to remove a frame integrated earlier with the same inputs.

        Returns:
            The number of blocks the frame touched.
        """
        if depth.shape != (intrinsics.height, intrinsics.width):
            raise ValueError(f"depth is {tuple(depth.shape)}, intrinsics say "
                             f"{intrinsics.height}x{intrinsics.width}")
        if self.with_color and tuple(rgb.shape) != (intrinsics.height, intrinsics.width, 3):
            raise ValueError(f"rgb is {tuple(rgb.shape)}, expected {(intrinsics.height, intrinsics.width, 3)}")
        pose32 = np.ascontiguousarray(pose, dtype=np.float32)
        self._frame_id += 1
        self._last_touched = 0
        k = (float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy))
        shape = (1, 1) if self.smooth_per_voxel else tuple(depth.shape)
        quads = (torch.empty(shape, dtype=torch.uint8, device=depth.device) if isinstance(depth, torch.Tensor)
                 else np.empty(shape, np.uint8))
        counts = self._touch_blocks(depth, quads, pose32, *k, self._frame_id, 1 if sign > 0 else 0)
        n, n_new = int(counts[0]), int(counts[1])
        if n > MAX_TOUCHED_BLOCKS:
            raise VolumeFull(f"a frame touched {n} blocks, more than the {MAX_TOUCHED_BLOCKS} supported")
        if sign > 0:
            self._allocated += n_new
            if self._allocated > self.capacity:
                raise VolumeFull(f"the {self.voxel_size * 100:g} cm volume holds {self._allocated} blocks, more "
                                 f"than the {self.capacity} it may (Taichi crashes past 2 GiB in one sparse "
                                 "tree); use larger voxels or a smaller sensor.max_depth")
        if self.code_pool is not None:
            self.code_pool.assign(self._touched, n)
        self._update_voxels(depth, rgb if self.with_color else depth, quads, pose32, *k, n, float(sign))
        self._last_touched = n
        return n

    def listed_blocks(self) -> np.ndarray:
        """[n, 3] world coordinates of the allocated blocks, in no order (:attr:`listed`)."""
        return self.listed.to_numpy()[: int(self.n_listed[None])]

    def last_touched(self) -> np.ndarray:
        """[n, 3] world block coordinates the last :meth:`integrate` call updated."""
        return self._touched.to_numpy()[: self._last_touched]

    @ti.kernel
    def _touch_blocks(self, depth: ti.types.ndarray(), quads: ti.types.ndarray(), pose: ti.types.ndarray(),
                      fx: ti.f32, fy: ti.f32, cx: ti.f32, cy: ti.f32, frame_id: ti.i32,
                      allocate: ti.i32) -> ti.types.vector(2, ti.i32):
        """List (once each) the window blocks from one truncation in front of the frame's depth to
        ``BEHIND_BAND`` truncations behind it, mark the frame's smooth ``quads`` (small voxels), and return
        (blocks listed, blocks allocated). One launch for what took three and four counter reads and writes
        from Python (12-50 us each)."""
        self._n_touched[None] = 0
        self._n_new[None] = 0
        if ti.static(not self.smooth_per_voxel):
            mark_smooth_quads(depth, self.trunc, quads)
        R = ti.Matrix([[pose[i, j] for j in range(3)] for i in range(3)])
        t = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]])
        step = ti.min(self.block_size * 0.5, self.trunc)
        n_steps = ti.cast(ti.ceil((1.0 + BEHIND_BAND) * self.trunc / step), ti.i32)
        stride = ti.static(self.touch_stride)
        for vs, us in ti.ndrange((depth.shape[0] + stride - 1) // stride, (depth.shape[1] + stride - 1) // stride):
            v, u = vs * stride, us * stride
            d = depth[v, u]
            if d > 0:
                ray = ti.Vector([(u - cx) / fx, (v - cy) / fy, 1.0])
                previous = ti.Vector([2**30, 0, 0])
                for s in range(n_steps + 1):
                    z = d - self.trunc + s * ((1.0 + BEHIND_BAND) * self.trunc / n_steps)
                    p = R @ (ray * z) + t
                    voxel = ti.floor(p / self.voxel_size, ti.i32)
                    block = self.block_of(voxel)
                    # Consecutive samples mostly fall in one block: mark it once.
                    if z > 0 and (block != previous).any() and self.in_window(block):
                        previous = block
                        bslot = self.slot(voxel) // BLOCK
                        # De-integration visits only blocks that exist: reading stamp of an
                        # inactive block would not allocate, but atomic_max would.
                        if allocate or ti.is_active(self.fields.block_snode, bslot):
                            # A plain read first: neighbouring pixels mostly find their block already
                            # stamped, and an atomic on every one bounces the cache line between threads.
                            old = frame_id
                            if self.fields.stamp[bslot] != frame_id:
                                old = ti.atomic_max(self.fields.stamp[bslot], frame_id)
                            if old == 0:  # never stamped: this frame allocated the block
                                ti.atomic_add(self._n_new[None], 1)
                                j = ti.atomic_add(self.n_listed[None], 1)
                                if j < self.listed.shape[0]:
                                    self.listed[j] = block
                            if old != frame_id:
                                k = ti.atomic_add(self._n_touched[None], 1)
                                if k < MAX_TOUCHED_BLOCKS:
                                    self._touched[k] = block
        return ti.Vector([self._n_touched[None], self._n_new[None]])

    @ti.kernel
    def _update_voxels(self, depth: ti.types.ndarray(), rgb: ti.types.ndarray(), quads: ti.types.ndarray(),
                       pose: ti.types.ndarray(), fx: ti.f32, fy: ti.f32, cx: ti.f32, cy: ti.f32, n_blocks: ti.i32,
                       sign: ti.f32):
        """Project every voxel of the touched blocks into the frame and update its running average.

        A voxel's camera-frame position is its row's start plus a step along the block's last axis, and
        its pixel one reciprocal and a floor per axis away (against a 3x3 product per voxel, two divisions
        and ``ti.round``: the 1 cm update 13 % faster; 16 of 1.48 M voxels crossed a threshold the other way).
        :meth:`_touch_blocks` allocated every block it visits, so its writes do not activate (a write
        otherwise re-checks each pointer level). With the one-launch listing, integration 0.98x the time at
        2 cm and 0.99x at 1 cm, the same voxels bit for bit: within noise. Paired frame by frame in one
        process, in both orders of building the two volumes, as the one built second ran 6 % faster with
        identical code.
        """
        for node in ti.static(self.fields.pointer_snodes):
            ti.no_activate(node)
        if ti.static(self.pooled_codes):
            ti.no_activate(self.code_pool.chunk_snode)  # :meth:`CodePool.assign` allocated the chunks
        R = ti.Matrix([[pose[i, j] for j in range(3)] for i in range(3)])
        t = ti.Vector([pose[0, 3], pose[1, 3], pose[2, 3]])
        height, width = depth.shape[0], depth.shape[1]
        for k in range(n_blocks):
            block = self._touched[k]
            origin = block * BLOCK
            base_slot = self.slot(origin)
            # Camera-frame position of the block's first voxel and the steps along the voxel axes.
            p0 = R.transpose() @ (origin * self.voxel_size - t)
            step = R.transpose() * self.voxel_size
            for i, j in ti.ndrange(BLOCK, BLOCK):
                row = p0 + step[:, 0] * i + step[:, 1] * j
                for l in range(BLOCK):
                    p = row + step[:, 2] * l
                    if p.z > 1e-6:
                        inv_z = 1.0 / p.z
                        uf = fx * p.x * inv_z + cx
                        vf = fy * p.y * inv_z + cy
                        u = ti.cast(ti.floor(uf + 0.5), ti.i32)
                        v = ti.cast(ti.floor(vf + 0.5), ti.i32)
                        # The bilinear depth lies within a truncation of the nearest pixel's (it is taken only
                        # where the four pixels do), so the nearest one decides alone for most voxels: none
                        # where it is missing or far in front of the voxel, free space where far behind.
                        d = 0.0
                        if 0 <= u < width and 0 <= v < height:
                            d = depth[v, u]
                        if d > 0 and d - p.z >= -(BEHIND_BAND + 1.0) * self.trunc:
                            if d - p.z <= 2.0 * self.trunc:
                                d = depth_at(depth, quads, self.trunc, uf, vf, u, v, self.smooth_per_voxel)
                            sdf = d - p.z
                            if sdf >= -BEHIND_BAND * self.trunc:
                                obs = ti.min(1.0, ti.max(-1.0, sdf / self.trunc))
                                s = base_slot + ti.Vector([i, j, l])
                                self._fuse(s, obs, sign)
                                if ti.static(self.with_color):
                                    if ti.abs(sdf) < self.trunc:
                                        c = ti.Vector([rgb[v, u, 0], rgb[v, u, 1], rgb[v, u, 2]]) / 255.0
                                        self._fuse_color(s, c, sign)

    @ti.func
    def _average(self, value: ti.template(), weight: ti.template(), s, obs, sign, empty):
        """Add (sign > 0) or remove one observation to the running average ``value`` of weight ``weight``;
        returns the new value and weight."""
        w = weight[s]
        v = value[s]
        if sign > 0:
            v = (v * w + obs) / (w + 1.0)
            w = ti.min(w + 1.0, self.max_weight)
        elif w > 1.0:
            v = (v * w - obs) / (w - 1.0)
            w = w - 1.0
        else:
            v = empty
            w = 0.0
        value[s] = v
        weight[s] = w
        return v, w

    @ti.func
    def _fuse(self, s, obs, sign):
        tsdf, weight = self._average(self.fields.tsdf, self.fields.weight, s, obs, sign, 1.0)
        if ti.static(self.nearest_codes):
            self._set_code(s, encode_tsdf(tsdf, weight))

    @ti.func
    def _fuse_color(self, s, c, sign):
        self._average(self.fields.color, self.fields.color_weight, s, c, sign, ti.Vector([0.0, 0.0, 0.0]))

    # ----- bookkeeping ------------------------------------------------------------------------------
    @ti.kernel
    def _count_blocks(self) -> ti.i32:
        n = 0
        for _ in ti.grouped(self.fields.block_snode):
            n += 1
        return n

    @property
    def allocated(self) -> int:
        """Blocks allocated (kept as frames allocate and windows free them; :meth:`memory` counts them)."""
        return self._allocated

    def memory(self) -> MemoryUse:
        """Allocated blocks and the bytes of voxel data they hold."""
        n = int(self._count_blocks())
        return MemoryUse(n, n * BLOCK_VOXELS * self._voxel_bytes)

    def export_blocks(self, raw: bool = False) -> BlockData:
        """Every allocated block in numpy, sorted by world block coordinate (:func:`.blocks.export_blocks`)."""
        return export_blocks(self, raw)

    # ----- checkpoints ------------------------------------------------------------------------------
    def _init_args(self) -> tuple:
        """The constructor arguments that rebuild this volume (empty)."""
        return (self.voxel_size, self.trunc, self.max_weight, self._extent, self.with_color, self.nearest_codes)

    def __getstate__(self) -> dict:
        """A volume pickles as its constructor arguments, window, frame counter and raw blocks (the
        caller holds :data:`~taichi_remix.backend.TAICHI_LOCK` when other threads use Taichi)."""
        return {"init": self._init_args(), "window_lo": self.window_lo, "frame_id": self._frame_id,
                "blocks": self.export_blocks(raw=True)}

    def __setstate__(self, state: dict) -> None:
        """Rebuild the fields (Taichi must be initialised) and write the blocks back."""
        self.__init__(*state["init"])
        self.set_window_lo(state["window_lo"])
        self._frame_id = state["frame_id"]
        write_blocks(self, state["blocks"], max(self._frame_id, 1))
        self._allocated = len(state["blocks"].coords)

    def clear(self) -> None:
        """Free every block."""
        for node in reversed(self.fields.pointer_snodes):
            node.deactivate_all()
        self._allocated = 0
        self.n_listed[None] = 0
        if self.code_pool is not None:
            self.code_pool.clear()
