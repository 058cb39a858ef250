"""The moving volume (RemixFusion Algorithm 1): a fine TSDF window that follows the camera.

The window is ``size`` metres centred on an anchor. When the camera is farther than
``recentre_distance`` from the anchor along an axis, the anchor moves to the camera on that axis and the
window with it. Blocks are ring-addressed by world block coordinate (:mod:`.layout`), so a move only
frees the blocks that leave the window: the overlap keeps its data exactly, nothing is copied, and the
memory is bounded by the window whatever the trajectory length.
"""

import numpy as np
import taichi as ti

from ..config import MovingVolumeConfig
from .sparse import MAX_TOUCHED_BLOCKS, SparseVolume
from .storage import reuse


@ti.data_oriented
class MovingVolume(SparseVolume):
    """A geometry-only :class:`SparseVolume` whose window follows the camera.

    Args:
        cfg: window size, voxel size, truncation (in voxels), weight cap and recentring distance.
        anchor: initial anchor (the first camera position), world metres.
    """

    def __init__(self, cfg: MovingVolumeConfig, anchor: np.ndarray):
        super().__init__(cfg.voxel_size, cfg.trunc_voxels * cfg.voxel_size, cfg.max_weight,
                         extent=cfg.size, with_color=False, nearest_codes=True)
        self.cfg = cfg
        self.recentre_distance = cfg.recentre_distance
        self.size = np.asarray(cfg.size, dtype=np.float64)
        self.anchor = np.asarray(anchor, dtype=np.float64).copy()
        self.moves = 0
        self.set_window_lo(self._lo_for(self.anchor))
        n = min(self.ring_blocks**3, MAX_TOUCHED_BLOCKS)
        (self._leaving, self._n_leaving), _ = reuse(self, ("leaving", n), lambda: (
            ti.Vector.field(3, ti.i32, shape=n), ti.field(ti.i32, shape=())))

    def _init_args(self) -> tuple:
        return (self.cfg, self.anchor)

    def __getstate__(self) -> dict:
        return {**super().__getstate__(), "moves": self.moves}

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)  # the window is the saved one, the anchor restored by the constructor
        self.moves = state["moves"]

    def _lo_for(self, anchor: np.ndarray) -> tuple[int, int, int]:
        lo = np.floor((anchor - self.size / 2) / self.block_size).astype(int)
        return tuple(int(v) for v in lo)

    def follow(self, camera_position: np.ndarray) -> bool:
        """Recentre the axes on which the camera left the anchor's box; True when the window moved."""
        offset = np.asarray(camera_position, dtype=np.float64) - self.anchor
        axes = np.abs(offset) > self.recentre_distance
        if not axes.any():
            return False
        self.anchor[axes] = np.asarray(camera_position, dtype=np.float64)[axes]
        new_lo = self._lo_for(self.anchor)
        if new_lo == self.window_lo:
            return False
        self._n_leaving[None] = 0
        self._collect_leaving(np.array(new_lo, np.int32))
        n = int(self._n_leaving[None])
        if n > self._leaving.shape[0]:
            raise RuntimeError(f"{n} blocks leave the window at once, more than {self._leaving.shape[0]}")
        self._free_leaving(n)
        self._allocated -= n
        if self.code_pool is not None:
            self.code_pool.release(self._leaving, n)
        self.set_window_lo(new_lo)
        self.moves += 1
        return True

    @ti.kernel
    def _collect_leaving(self, new_lo: ti.types.ndarray()):
        """Move the listed blocks outside the window at ``new_lo`` to ``_leaving``; keep the others listed."""
        ti.loop_config(serialize=True)  # compacts the list in place
        size = self._window_size[None]
        target = ti.Vector([new_lo[0], new_lo[1], new_lo[2]])
        kept = 0
        for k in range(self.n_listed[None]):
            block = self.listed[k]
            rel = block - target
            if (rel >= 0).all() and (rel < size).all():
                self.listed[kept] = block
                kept += 1
            else:
                j = self._n_leaving[None]
                if j < self._leaving.shape[0]:
                    self._leaving[j] = block
                self._n_leaving[None] = j + 1
        self.n_listed[None] = kept

    @ti.kernel
    def _free_leaving(self, n: ti.i32):
        for k in range(n):
            ti.deactivate(self.fields.block_snode, self._leaving[k] & (self.ring_blocks - 1))
