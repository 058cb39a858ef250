"""The keyframe database: a share of every keyframe's pixels, kept as rays.

A ray is stored as its pixel (u, v as int16), observed depth (float32), colour (uint8) and keyframe id
(int32), 15 bytes, with each keyframe's intrinsics beside; its camera-frame direction (unit z, so a
sample's distance along the ray is its depth) is computed when it is drawn. The poses are those of the run's
:class:`~taichi_remix.pose_store.PoseStore`, so that bundle adjustment moves a keyframe without touching
its rays. Storage grows by amortised doubling: the
sequence length need not be known in advance (one of the authors' code's limits).
"""

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..backend import torch_device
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


def frame_rays(depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, pixels: np.ndarray,
               device: torch.device | str = "cpu") -> tuple[Tensor, Tensor, Tensor]:
    """Camera-frame directions [n, 3], depths [n] and colours [n, 3] of flat pixel indices (float32, on
    ``device``)."""
    dirs = pixel_rays(intr).reshape(-1, 3)[pixels]
    d = depth.reshape(-1)[pixels]
    c = rgb.reshape(-1, 3)[pixels].astype(np.float32) / 255.0
    return tuple(torch.from_numpy(a).to(device) for a in (dirs.astype(np.float32), d.astype(np.float32), c))


def _directions(pixels: Tensor, intrinsics: Tensor) -> Tensor:
    """Camera-frame directions [n, 3] float32 (z = 1) of pixels [n, 2] (u, v) under intrinsics [n, 4]
    (fx, fy, cx, cy), computed in float64 as :func:`~taichi_remix.geometry.pixel_rays` does."""
    uv, k = pixels.double(), intrinsics.double()
    return torch.stack([(uv[:, 0] - k[:, 2]) / k[:, 0], (uv[:, 1] - k[:, 3]) / k[:, 1],
                        torch.ones_like(uv[:, 0])], 1).float()


def to_world(pose: Tensor, dirs_cam: Tensor) -> tuple[Tensor, Tensor]:
    """Origins and world directions of camera-frame directions [n, 3] under poses [n, 4, 4] or [4, 4]."""
    R, t = pose[..., :3, :3], pose[..., :3, 3]
    if R.dim() == 2:
        return t.expand(dirs_cam.shape[0], 3), dirs_cam @ R.T
    return t, torch.einsum("nij,nj->ni", R, dirs_cam)


class KeyframeDatabase:
    """Rays of every keyframe (``fraction`` of its valid-depth pixels, seeded), at the poses of ``poses``.

    A fifth of the pixels (the default): a thin board seen edge-on at eye level covers few pixels of any
    keyframe, and with a twentieth the residual saw too few rays end on it (quick-start room: 6 of
    46 080 ended within 3 cm of the surfaces the mixed mesh missed, 0.75 % of the truth); ``bench/meshes.py``
    with 0.05 / 0.1 / 0.2: completion ratio at 5 cm 99.2 / 99.3 / 99.4 % (room), 99.7 / 99.8 / 99.8 %
    (Kinect apartment), where the fine TSDF has 99.4 and 99.8 %, at the same run time.

    Args:
        poses: the run's keyframes and their poses (the database holds the rays of a prefix of them: the
            keyframes the mapping thread has taken in).
        fraction: share of a keyframe's valid-depth pixels kept (``mapping.keyframe_pixel_fraction``).
        seed: seed of the pixel choice.
        device: where the rays are kept and drawn (default: the run's,
            :func:`~taichi_remix.backend.torch_device`).
    """

    def __init__(self, poses: PoseStore, fraction: float = 0.05, seed: int = 0,
                 device: torch.device | str | None = None):
        self.store = poses
        self.fraction = float(fraction)
        self.rng = np.random.default_rng(seed)
        self.size = 0
        self._count = 0
        on = {"device": torch.device(device) if device is not None else torch_device()}
        self._pixels = torch.empty(0, 2, dtype=torch.int16, **on)
        self._depth = torch.empty(0, **on)
        self._rgb = torch.empty(0, 3, dtype=torch.uint8, **on)
        self._kf = torch.empty(0, dtype=torch.int32, **on)
        self._intrinsics = torch.empty(0, 4, dtype=torch.float64, **on)
        """[K, 4] fx, fy, cx, cy of each keyframe."""
        self._pose_stack: tuple[tuple[int, int], Tensor] | None = None

    def __len__(self) -> int:
        """Number of keyframes whose rays the database holds."""
        return self._count

    @property
    def device(self) -> torch.device:
        """Where the rays are kept: every tensor the database gives is on it."""
        return self._depth.device

    @property
    def frame_index(self) -> list[int]:
        """Input frame index of each keyframe id held."""
        return self.store.frame_indices()[: self._count]

    def _reserve(self, n: int) -> None:
        if n <= self._depth.shape[0]:
            return
        cap = max(n, 2 * self._depth.shape[0], 1024)

        def grow(t: Tensor) -> Tensor:
            out = t.new_empty((cap,) + tuple(t.shape[1:]))
            out[: self.size] = t[: self.size]
            return out

        self._pixels, self._depth, self._rgb, self._kf = map(grow, (self._pixels, self._depth, self._rgb, self._kf))

    def add(self, depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, kf: int) -> None:
        """Keep ``fraction`` of the valid pixels of keyframe ``kf`` (the next of the store's) as rays."""
        if kf != self._count:
            raise ValueError(f"keyframe {kf} added after {self._count} keyframes")
        if max(intr.width, intr.height) > np.iinfo(np.int16).max:
            raise ValueError(f"images of {intr.width}x{intr.height} pixels are too large for the database")
        pixels = select_pixels(depth, self.fraction, self.rng)
        n = len(pixels)
        self._reserve(self.size + n)
        sl = slice(self.size, self.size + n)
        v, u = np.divmod(pixels, intr.width)
        for stored, values in ((self._pixels, np.stack([u, v], 1).astype(np.int16)),
                               (self._depth, depth.reshape(-1)[pixels].astype(np.float32)),
                               (self._rgb, np.ascontiguousarray(rgb.reshape(-1, 3)[pixels], dtype=np.uint8))):
            stored[sl] = torch.from_numpy(values).to(self.device)
        self._kf[sl] = kf
        k = torch.tensor([[intr.fx, intr.fy, intr.cx, intr.cy]], dtype=torch.float64, device=self.device)
        self._intrinsics = torch.cat([self._intrinsics, k])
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
            stack = (torch.as_tensor(np.stack(poses), dtype=torch.float32, device=self.device) if poses
                     else torch.empty(0, 4, 4, device=self.device))
            self._pose_stack = (key, stack)
        return self._pose_stack[1]

    def _rays(self, idx: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        kf = self._kf[idx].long()
        return (_directions(self._pixels[idx], self._intrinsics[kf]), self._depth[idx],
                self._rgb[idx].float() / 255.0, kf)

    def rays_of(self, kf: int) -> tuple[Tensor, Tensor, Tensor]:
        """Camera-frame directions, depths and colours of keyframe ``kf``."""
        return self._rays(torch.nonzero(self._kf[: self.size] == kf).reshape(-1))[:3]

    def sample_camera(self, n: int, generator: torch.Generator | None = None
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """``n`` rays drawn uniformly (with replacement) over every stored ray, in their camera frames
        (``generator``, when given, on :attr:`device`).

        Returns camera-frame directions [n, 3], depths [n], colours [n, 3] and keyframe ids [n].
        """
        if self.size == 0:
            raise ValueError("the keyframe database is empty")
        return self._rays(torch.randint(self.size, (n,), generator=generator, device=self.device))

    def sample(self, n: int, generator: torch.Generator | None = None) -> RayBatch:
        """``n`` rays as :meth:`sample_camera` draws them, in world space at the current poses."""
        dirs, depth, rgb, kf = self.sample_camera(n, generator)
        origins, world = to_world(self.poses()[kf], dirs)
        return RayBatch(origins.contiguous(), world.contiguous(), depth, rgb, kf)


def sample_frame(depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, pose: np.ndarray, n: int,
                 rng: np.random.Generator, device: torch.device | str = "cpu") -> RayBatch:
    """``n`` random valid-depth rays of one frame, on ``device`` (the current frame's share of a step)."""
    valid = np.flatnonzero(np.isfinite(depth.reshape(-1)) & (depth.reshape(-1) > 0))
    pixels = rng.choice(valid, size=n, replace=len(valid) < n) if len(valid) else valid
    dirs, d, c = frame_rays(depth, rgb, intr, pixels, device)
    origins, world = to_world(torch.as_tensor(np.asarray(pose), dtype=torch.float32, device=device), dirs)
    return RayBatch(origins.contiguous(), world.contiguous(), d, c,
                    torch.full((len(pixels),), -1, dtype=torch.int64, device=device))


def concat(*batches: RayBatch) -> RayBatch:
    """Rays of several batches, in order."""
    return RayBatch(*(torch.cat([getattr(b, f) for b in batches]) for f in
                      ("origins", "directions", "depth", "rgb", "keyframe")))
