"""The global coarse grid: a sparse TSDF + RGB volume at 10-25 cm that can re-fuse corrected frames.

Bundle adjustment moves keyframe poses after they were fused. The grid keeps a reduced copy of every
frame it fused (depth and colour subsampled by ``keyframe_depth_downsample``) and their poses, so
:meth:`CoarseGrid.refuse` can remove a frame at its old pose and fuse it again at the corrected one.
Without a weight cap the running averages are sums, so removal is exact up to float rounding.
"""

from dataclasses import dataclass

import numpy as np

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


@dataclass
class _StoredFrame:
    depth: np.ndarray
    rgb: np.ndarray
    intrinsics: Intrinsics
    pose: np.ndarray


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
        """Fuse a frame (reduced) under ``key`` and keep it for :meth:`refuse`."""
        if key in self.frames:
            raise ValueError(f"frame {key} is already fused")
        d, c, sub = subsample(depth, rgb, intr, self.downsample)
        stored = _StoredFrame(d, c, sub, np.array(pose, dtype=np.float64))
        self.volume.integrate(stored.depth, stored.rgb, stored.intrinsics, stored.pose)
        self.frames[key] = stored

    def refuse(self, key: int, pose: np.ndarray) -> None:
        """Move frame ``key`` to a corrected ``pose``: de-integrate at its old pose, integrate at the new."""
        stored = self.frames[key]
        self.volume.integrate(stored.depth, stored.rgb, stored.intrinsics, stored.pose, sign=-1)
        stored.pose = np.array(pose, dtype=np.float64)
        self.volume.integrate(stored.depth, stored.rgb, stored.intrinsics, stored.pose)

    def stored_bytes(self) -> int:
        """Bytes held by the reduced frame copies."""
        return sum(f.depth.nbytes + f.rgb.nbytes for f in self.frames.values())
