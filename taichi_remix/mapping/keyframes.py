"""The keyframe database: a few percent of every keyframe's pixels, kept as rays.

Rays are stored in the camera frame (direction with unit z, so a sample's distance along the ray is its
depth) with their observed depth and colour; the poses are those of the run's
:class:`~taichi_remix.pose_store.PoseStore`, so that bundle adjustment moves a keyframe without touching
its rays. Storage grows by amortised doubling: the
sequence length need not be known in advance (one of the authors' code's limits).
"""

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..geometry import Intrinsics, pixel_rays
from ..pose_store import PoseStore


@dataclass(frozen=True)
class RayBatch:
    """World-space rays sampled for one mapping step (float32 torch tensors)."""

    origins: Tensor
    """[R, 3] camera centres in metres."""
    directions: Tensor
    """[R, 3] world directions (camera-frame z component 1: distance along them is depth)."""
    depth: Tensor
    """[R] observed depth in metres (0 = missing)."""
    rgb: Tensor
    """[R, 3] observed colour in [0, 1]."""
    keyframe: Tensor
    """[R] int64 keyframe id of each ray (-1: rays of the current frame)."""


def select_pixels(depth: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Flat indices of a random ``fraction`` (at least 1) of the pixels with valid depth."""
    valid = np.flatnonzero(np.isfinite(depth.reshape(-1)) & (depth.reshape(-1) > 0))
    if not len(valid):
        return valid
    n = max(1, round(fraction * len(valid)))
    return np.sort(rng.choice(valid, size=min(n, len(valid)), replace=False))


def frame_rays(depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, pixels: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    """Camera-frame directions [n, 3], depths [n] and colours [n, 3] of flat pixel indices (float32)."""
    dirs = pixel_rays(intr).reshape(-1, 3)[pixels]
    d = depth.reshape(-1)[pixels]
    c = rgb.reshape(-1, 3)[pixels].astype(np.float32) / 255.0
    return (torch.from_numpy(dirs.astype(np.float32)), torch.from_numpy(d.astype(np.float32)),
            torch.from_numpy(c))


def to_world(pose: Tensor, dirs_cam: Tensor) -> tuple[Tensor, Tensor]:
    """Origins and world directions of camera-frame directions [n, 3] under poses [n, 4, 4] or [4, 4]."""
    R, t = pose[..., :3, :3], pose[..., :3, 3]
    if R.dim() == 2:
        return t.expand(dirs_cam.shape[0], 3), dirs_cam @ R.T
    return t, torch.einsum("nij,nj->ni", R, dirs_cam)


class KeyframeDatabase:
    """Rays of every keyframe (``fraction`` of its valid-depth pixels, seeded), at the poses of ``poses``.

    Args:
        poses: the run's keyframes and their poses (the database holds the rays of a prefix of them: the
            keyframes the mapping thread has taken in).
        fraction: share of a keyframe's valid-depth pixels kept (``mapping.keyframe_pixel_fraction``).
        seed: seed of the pixel choice.
    """

    def __init__(self, poses: PoseStore, fraction: float = 0.05, seed: int = 0):
        self.store = poses
        self.fraction = float(fraction)
        self.rng = np.random.default_rng(seed)
        self.size = 0
        self._count = 0
        self._dirs = torch.empty(0, 3)
        self._depth = torch.empty(0)
        self._rgb = torch.empty(0, 3)
        self._kf = torch.empty(0, dtype=torch.int64)
        self._pose_stack: tuple[tuple[int, int], Tensor] | None = None

    def __len__(self) -> int:
        """Number of keyframes whose rays the database holds."""
        return self._count

    @property
    def frame_index(self) -> list[int]:
        """Input frame index of each keyframe id held."""
        return self.store.frame_indices()[: self._count]

    def _reserve(self, n: int) -> None:
        if n <= self._dirs.shape[0]:
            return
        cap = max(n, 2 * self._dirs.shape[0], 1024)

        def grow(t: Tensor) -> Tensor:
            out = t.new_empty((cap,) + tuple(t.shape[1:]))
            out[: self.size] = t[: self.size]
            return out

        self._dirs, self._depth, self._rgb, self._kf = map(grow, (self._dirs, self._depth, self._rgb, self._kf))

    def add(self, depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, kf: int) -> None:
        """Keep ``fraction`` of the valid pixels of keyframe ``kf`` (the next of the store's) as rays."""
        if kf != self._count:
            raise ValueError(f"keyframe {kf} added after {self._count} keyframes")
        pixels = select_pixels(depth, self.fraction, self.rng)
        dirs, d, c = frame_rays(depth, rgb, intr, pixels)
        n = len(pixels)
        self._reserve(self.size + n)
        sl = slice(self.size, self.size + n)
        self._dirs[sl], self._depth[sl], self._rgb[sl] = dirs, d, c
        self._kf[sl] = kf
        self.size += n
        self._count += 1

    def pose(self, kf: int) -> np.ndarray:
        """Camera-to-world pose [4, 4] float64 of keyframe ``kf``."""
        return self.store.pose(kf)

    def poses(self) -> Tensor:
        """[K, 4, 4] float32 poses of every keyframe held."""
        key = (self.store.version, self._count)
        if self._pose_stack is None or self._pose_stack[0] != key:
            poses = [self.store.keyframes[k].pose for k in range(self._count)]
            stack = torch.as_tensor(np.stack(poses)).float() if poses else torch.empty(0, 4, 4)
            self._pose_stack = (key, stack)
        return self._pose_stack[1]

    def rays_of(self, kf: int) -> tuple[Tensor, Tensor, Tensor]:
        """Camera-frame directions, depths and colours of keyframe ``kf``."""
        m = self._kf[: self.size] == kf
        return self._dirs[: self.size][m], self._depth[: self.size][m], self._rgb[: self.size][m]

    def sample_camera(self, n: int, generator: torch.Generator | None = None
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``n`` rays drawn uniformly (with replacement) over every stored ray, in their camera frames.

        Returns camera-frame directions [n, 3], depths [n], colours [n, 3] and keyframe ids [n].
        """
        if self.size == 0:
            raise ValueError("the keyframe database is empty")
        idx = torch.randint(self.size, (n,), generator=generator)
        return self._dirs[idx], self._depth[idx], self._rgb[idx], self._kf[idx]

    def sample(self, n: int, generator: torch.Generator | None = None) -> RayBatch:
        """``n`` rays as :meth:`sample_camera` draws them, in world space at the current poses."""
        dirs, depth, rgb, kf = self.sample_camera(n, generator)
        origins, world = to_world(self.poses()[kf], dirs)
        return RayBatch(origins.contiguous(), world.contiguous(), depth, rgb, kf)


def sample_frame(depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, pose: np.ndarray, n: int,
                 rng: np.random.Generator) -> RayBatch:
    """``n`` random valid-depth rays of one frame (the current frame's share of a mapping step)."""
    valid = np.flatnonzero(np.isfinite(depth.reshape(-1)) & (depth.reshape(-1) > 0))
    pixels = rng.choice(valid, size=n, replace=len(valid) < n) if len(valid) else valid
    dirs, d, c = frame_rays(depth, rgb, intr, pixels)
    origins, world = to_world(torch.as_tensor(np.asarray(pose), dtype=torch.float32), dirs)
    return RayBatch(origins.contiguous(), world.contiguous(), d, c,
                    torch.full((len(pixels),), -1, dtype=torch.int64))


def concat(*batches: RayBatch) -> RayBatch:
    """Rays of several batches, in order."""
    return RayBatch(*(torch.cat([getattr(b, f) for b in batches]) for f in
                      ("origins", "directions", "depth", "rgb", "keyframe")))
