"""The global coarse grid: a sparse TSDF + RGB volume at 10-25 cm that can re-integrate corrected frames.

Bundle adjustment moves keyframe poses after they were fused. The grid keeps a reduced copy of every
frame it fused (depth and colour subsampled by ``keyframe_depth_downsample``) and the pose it sits at, so
:meth:`CoarseGrid.reintegrate` can remove a frame at its old pose and integrate it again at the corrected one.
Without a weight cap the running averages are sums, so removal is exact up to float rounding.

The grid is the one volume both threads of a run use (the frontend fuses keyframes, the mapping thread
queries it and re-integrates them), so its methods take :data:`~taichi_remix.backend.TAICHI_LOCK` themselves.
"""

from dataclasses import dataclass

import numpy as np

from ..backend import TAICHI_LOCK
from ..config import CoarseGridConfig
from ..geometry import Intrinsics
from .sparse import SparseVolume


def subsample(depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, k: int) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
    """Every ``k``-th pixel (the centre of each k x k cell; no averaging across depth edges).

    Returns the subsampled depth and colour and the intrinsics of the subsampled image.
    """
    if k == 1:
        return depth, rgb, intr
    o = k // 2
    d = np.ascontiguousarray(depth[o::k, o::k])
    c = np.ascontiguousarray(rgb[o::k, o::k])
    sub = Intrinsics(intr.fx / k, intr.fy / k, (intr.cx - o) / k, (intr.cy - o) / k, d.shape[1], d.shape[0])
    return d, c, sub


def cell_camera(sub: Intrinsics, k: int) -> Intrinsics:
    """The camera :func:`subsample` reduced to ``sub``, cut to whole ``k`` x ``k`` cells (those of
    :func:`depth_range`): its pixel ``(u, v)`` lies in the cell ``(u // k, v // k)``."""
    o = k // 2
    return Intrinsics(sub.fx * k, sub.fy * k, sub.cx * k + o, sub.cy * k + o, sub.width * k, sub.height * k)


def depth_range(depth: np.ndarray, k: int, shape: tuple[int, int]) -> np.ndarray:
    """[h, w, 2] float16 least and greatest valid depth of each ``k`` x ``k`` cell of ``depth`` (the cells
    of :func:`subsample`, ``shape`` = its (h, w)); 0 where a cell has no valid depth."""
    h, w = shape
    d = np.zeros((h * k, w * k), np.float32)
    rows, cols = min(h * k, depth.shape[0]), min(w * k, depth.shape[1])
    d[:rows, :cols] = depth[:rows, :cols]
    cells = d.reshape(h, k, w, k).transpose(0, 2, 1, 3).reshape(h, w, k * k)
    valid = np.isfinite(cells) & (cells > 0)
    lo = np.where(valid, cells, np.inf).min(-1)
    hi = np.where(valid, cells, 0.0).max(-1)
    return np.stack([np.where(np.isfinite(lo), lo, 0.0), hi], -1).astype(np.float16)


@dataclass
class _StoredFrame:
    depth: np.ndarray
    rgb: np.ndarray
    intrinsics: Intrinsics
    pose: np.ndarray
    depth_range: np.ndarray
    """[h, w, 2] least and greatest full-resolution depth behind each stored pixel (:func:`depth_range`):
    what the mesh's support test reads, so that a structure thinner than the reduction still counts."""


class CoarseGrid:
    """The coarse global TSDF + RGB grid (covers at least +-500 m; memory grows with the surface).

    Args:
        cfg: voxel size, truncation ``c_trunc``, weight cap and the reduction of the stored frames.
    """

    def __init__(self, cfg: CoarseGridConfig):
        self.volume = SparseVolume(cfg.voxel_size, cfg.trunc, cfg.max_weight, with_color=True, nearest_codes=True)
        self.downsample = cfg.keyframe_depth_downsample
        self.frames: dict[int, _StoredFrame] = {}

    def integrate(self, key: int, depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, pose: np.ndarray) -> None:
        """Fuse a frame (reduced) under ``key`` and keep it for :meth:`reintegrate`."""
        if key in self.frames:
            raise ValueError(f"frame {key} is already fused")
        d, c, sub = subsample(depth, rgb, intr, self.downsample)
        stored = _StoredFrame(d, c, sub, np.array(pose, dtype=np.float64),
                              depth_range(depth, self.downsample, d.shape))
        with TAICHI_LOCK:
            self.volume.integrate(stored.depth, stored.rgb, stored.intrinsics, stored.pose)
        self.frames[key] = stored

    def reintegrate(self, key: int, pose: np.ndarray) -> None:
        """Move frame ``key`` to a corrected ``pose``: de-integrate at its old pose, integrate at the new."""
        stored = self.frames[key]
        with TAICHI_LOCK:
            self.volume.integrate(stored.depth, stored.rgb, stored.intrinsics, stored.pose, sign=-1)
            stored.pose = np.array(pose, dtype=np.float64)
            self.volume.integrate(stored.depth, stored.rgb, stored.intrinsics, stored.pose)

    def stored_bytes(self) -> int:
        """Bytes held by the reduced frame copies."""
        return sum(f.depth.nbytes + f.rgb.nbytes + f.depth_range.nbytes for f in self.frames.values())
