"""The keyframe database: a share of every keyframe's pixels, and of what the frames between keyframes add,
kept as rays.

A ray is stored as its pixel (u, v as int16), observed depth (float32), colour (uint8) and view id
(int32), 15 bytes. A view is a keyframe or a frame attached to one: its intrinsics, its keyframe and its
pose relative to that keyframe (the identity for the keyframe itself). A ray's direction (unit z in its
view, so a sample's distance along the ray is its depth) is computed when it is drawn. The poses are
those of the run's :class:`~taichi_remix.pose_store.PoseStore`, so that bundle adjustment moves a
keyframe, and every frame attached to it, without touching their rays. Storage grows by amortised
doubling: the sequence length need not be known in advance (one of the authors' code's limits).

Why attached frames: keyframes are every fifth frame (the paper's K), and the frames between them reached
the field only as one mapping step's current-frame rays. On the real 3DMatch fixture's 3 frames the field
then learnt from frame 0 alone: 79 % of the reference surface the mixed mesh missed lay over 5 cm in front
of frame 0's depth and on frames 1's and 2's. A frame between keyframes adds the share of its pixels that
its keyframe did not see within the field's truncation (:func:`unseen_pixels`): what it adds to the map,
and no copy of what the keyframe holds (3 % of each fixture frame's pixels; the attached frames' rays are
6-18 % of the keyframes' own on the fixture, the Kinect hall and apartment).
"""

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from ..backend import torch_device
from ..geometry import Intrinsics, pixel_rays
from ..pose_store import PoseStore

WINDOW = 2
"""Pixels around a keyframe pixel whose depths count as what it saw (:func:`depth_window`). Per pixel,
Kinect noise beyond the truncation made far pixels of every frame look unseen, and the share of them kept
(the readings that strayed most) cost the deep hall's mixed mesh completion. ``bench/meshes.py`` (tracked)
with radius 0 / 1 / 2 / 3 / 4: F1 0.920 / 0.934 / 0.933 / 0.927 / 0.929 on the hall (0.926 without
attached frames), 0.992 / 0.992 / 0.992 / 0.990 / 0.989 on the 3DMatch fixture (0.989). (The float32
projection of :func:`unseen_pixels` that followed moved the hall's figure at radius 2 to 0.930.)"""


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


def valid_pixels(depth: np.ndarray) -> np.ndarray:
    """Flat indices of the pixels with valid depth (finite, positive)."""
    d = depth.reshape(-1)
    return np.flatnonzero(np.isfinite(d) & (d > 0))


def choose(pixels: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A random ``fraction`` (at least 1, none of none) of flat pixel indices, sorted."""
    if not len(pixels):
        return pixels
    n = max(1, round(fraction * len(pixels)))
    return np.sort(rng.choice(pixels, size=min(n, len(pixels)), replace=False))


def select_pixels(depth: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Flat indices of a random ``fraction`` (at least 1) of the pixels with valid depth."""
    return choose(valid_pixels(depth), fraction, rng)


def depth_window(depth: np.ndarray, radius: int) -> np.ndarray:
    """[H, W, 2] float32 least and greatest valid depth within ``radius`` pixels of each pixel (0, 0 where
    there is none): the depths a noisy sensor could have read there."""
    d = np.asarray(depth, np.float32)
    valid = np.isfinite(d) & (d > 0)
    kernel = np.ones((2 * radius + 1,) * 2, np.uint8)
    lo = cv2.erode(np.where(valid, d, np.inf).astype(np.float32), kernel, borderValue=np.inf)
    hi = cv2.dilate(np.where(valid, d, 0).astype(np.float32), kernel, borderValue=0)
    return np.stack([np.where(np.isfinite(lo), lo, 0), hi], -1)


def unseen_pixels(depth: np.ndarray, intr: Intrinsics, relative: np.ndarray, seen: np.ndarray,
                  seen_intr: Intrinsics, tolerance: float) -> np.ndarray:
    """Flat indices of the valid-depth pixels of a frame whose points another view did not see: they project
    outside its image or onto a pixel without depth near it, or lie more than ``tolerance`` metres in front of
    or behind every depth it read near there (a surface it saw through, or one it did not see).

    Args:
        depth, intr: the frame's depth [H, W] in metres and intrinsics.
        relative: 4x4 pose of the frame in the other view's camera frame.
        seen, seen_intr: the other view's :func:`depth_window` and intrinsics.
        tolerance: metres (the field's truncation).
    """
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    z = np.where(valid, depth, 0).astype(np.float32)  # float32 throughout: um at 10 m, 4x faster than gathers
    x = ((np.arange(w, dtype=np.float32) - intr.cx) / intr.fx)[None] * z
    y = ((np.arange(h, dtype=np.float32) - intr.cy) / intr.fy)[:, None] * z
    qx, qy, qz = (r[0] * x + r[1] * y + r[2] * z + r[3] for r in np.asarray(relative, np.float32)[:3])
    ahead = qz > 1e-6
    inv = np.where(ahead, 1.0 / np.where(ahead, qz, 1.0), 0.0).astype(np.float32)
    su = np.rint(qx * inv * seen_intr.fx + seen_intr.cx)
    sv = np.rint(qy * inv * seen_intr.fy + seen_intr.cy)
    inside = valid & ahead & (su >= 0) & (su < seen_intr.width) & (sv >= 0) & (sv < seen_intr.height)
    lo, hi = cv2.remap(seen, np.where(inside, su, -1).astype(np.float32),
                       np.where(inside, sv, -1).astype(np.float32), cv2.INTER_NEAREST,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0).transpose(2, 0, 1)
    covered = inside & (hi > 0) & (qz >= lo - tolerance) & (qz <= hi + tolerance)
    return np.flatnonzero(valid & ~covered)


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


def to_world(pose: Tensor, dirs_cam: Tensor, origins_cam: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Origins and world directions of rays in camera frames (directions [n, 3]; origins [n, 3], the camera
    centre when None) under poses [n, 4, 4] or [4, 4]."""
    R, t = pose[..., :3, :3], pose[..., :3, 3]
    if R.dim() == 2:
        origins = t.expand(dirs_cam.shape[0], 3) if origins_cam is None else origins_cam @ R.T + t
        return origins, dirs_cam @ R.T
    origins = t if origins_cam is None else torch.einsum("nij,nj->ni", R, origins_cam) + t
    return origins, torch.einsum("nij,nj->ni", R, dirs_cam)


class KeyframeDatabase:
    """Rays of every keyframe (``fraction`` of its valid-depth pixels, seeded) and of the frames attached to
    them (:meth:`attach`), at the poses of ``poses``.

    A fifth of the pixels (the default): a thin board seen edge-on at eye level covers few pixels of any
    keyframe, and with a twentieth the residual saw too few rays end on it (quick-start room: 6 of
    46 080 ended within 3 cm of the surfaces the mixed mesh missed, 0.75 % of the truth); ``bench/meshes.py``
    with 0.05 / 0.1 / 0.2: completion ratio at 5 cm 99.2 / 99.3 / 99.4 % (room), 99.7 / 99.8 / 99.8 %
    (Kinect apartment), where the fine TSDF has 99.4 and 99.8 %, at the same run time.

    Args:
        poses: the run's keyframes and their poses (the database holds the rays of a prefix of them: the
            keyframes the mapping thread has taken in).
        fraction: share of a keyframe's valid-depth pixels kept (``mapping.keyframe_pixel_fraction``), and
            of the pixels an attached frame adds.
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
        self.attached = 0
        """Frames attached to keyframes so far."""
        on = {"device": torch.device(device) if device is not None else torch_device()}
        self._pixels = torch.empty(0, 2, dtype=torch.int16, **on)
        self._depth = torch.empty(0, **on)
        self._rgb = torch.empty(0, 3, dtype=torch.uint8, **on)
        self._view = torch.empty(0, dtype=torch.int32, **on)
        self._intrinsics = torch.empty(0, 4, dtype=torch.float64, **on)
        """[V, 4] fx, fy, cx, cy of each view."""
        self._view_keyframe = torch.empty(0, dtype=torch.int64, **on)
        """[V] keyframe id of each view."""
        self._view_rotation = torch.empty(0, 3, 3, **on)
        self._view_offset = torch.empty(0, 3, **on)
        """[V, 3, 3] and [V, 3]: each view's pose relative to its keyframe (the identity for a keyframe)."""
        self._keyframe_view: list[int] = []
        self._latest: tuple[np.ndarray, Intrinsics] | None = None
        """The latest keyframe's :func:`depth_window` and intrinsics (what an attached frame is compared
        with)."""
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

        self._pixels, self._depth, self._rgb, self._view = map(grow, (self._pixels, self._depth, self._rgb,
                                                                      self._view))

    def _store(self, depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, pixels: np.ndarray, kf: int,
               relative: np.ndarray) -> None:
        """Keep flat ``pixels`` of a view of keyframe ``kf`` at pose ``relative`` to it."""
        if max(intr.width, intr.height) > np.iinfo(np.int16).max:
            raise ValueError(f"images of {intr.width}x{intr.height} pixels are too large for the database")
        n = len(pixels)
        self._reserve(self.size + n)
        sl = slice(self.size, self.size + n)
        v, u = np.divmod(pixels, intr.width)
        for stored, values in ((self._pixels, np.stack([u, v], 1).astype(np.int16)),
                               (self._depth, depth.reshape(-1)[pixels].astype(np.float32)),
                               (self._rgb, np.ascontiguousarray(rgb.reshape(-1, 3)[pixels], dtype=np.uint8))):
            stored[sl] = torch.from_numpy(values).to(self.device)
        self._view[sl] = len(self._view_keyframe)
        on = {"device": self.device}
        self._intrinsics = torch.cat([self._intrinsics, torch.tensor([[intr.fx, intr.fy, intr.cx, intr.cy]],
                                                                     dtype=torch.float64, **on)])
        self._view_keyframe = torch.cat([self._view_keyframe, torch.tensor([kf], **on)])
        rel = torch.as_tensor(np.asarray(relative), dtype=torch.float32, **on)
        self._view_rotation = torch.cat([self._view_rotation, rel[None, :3, :3]])
        self._view_offset = torch.cat([self._view_offset, rel[None, :3, 3]])
        self.size += n

    def add(self, depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, kf: int) -> None:
        """Keep ``fraction`` of the valid pixels of keyframe ``kf`` (the next of the store's) as rays."""
        if kf != self._count:
            raise ValueError(f"keyframe {kf} added after {self._count} keyframes")
        self._keyframe_view.append(len(self._view_keyframe))
        self._store(depth, rgb, intr, select_pixels(depth, self.fraction, self.rng), kf, np.eye(4))
        self._latest = (depth_window(depth, WINDOW), intr)
        self._count += 1

    def attach(self, depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, relative: np.ndarray,
               tolerance: float) -> int:
        """Attach a frame to the latest keyframe, at pose ``relative`` to it: keep ``fraction`` of the valid
        pixels the keyframe did not see within ``tolerance`` metres (:func:`unseen_pixels`). Its rays then
        move with the keyframe. Returns the number of rays kept."""
        if self._latest is None:
            raise ValueError("a frame is attached before any keyframe")
        seen, seen_intr = self._latest
        pixels = choose(unseen_pixels(depth, intr, relative, seen, seen_intr, tolerance), self.fraction,
                        self.rng)
        self._store(depth, rgb, intr, pixels, self._count - 1, relative)
        self.attached += 1
        return len(pixels)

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

    def _rays(self, idx: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        view = self._view[idx].long()
        dirs = _directions(self._pixels[idx], self._intrinsics[view])
        dirs = torch.einsum("nij,nj->ni", self._view_rotation[view], dirs)
        return (self._view_offset[view], dirs, self._depth[idx], self._rgb[idx].float() / 255.0,
                self._view_keyframe[view])

    def rays_of(self, kf: int) -> tuple[Tensor, Tensor, Tensor]:
        """Camera-frame directions, depths and colours of keyframe ``kf``'s own pixels (not those of the
        frames attached to it)."""
        return self._rays(torch.nonzero(self._view[: self.size] == self._keyframe_view[kf]).reshape(-1))[1:4]

    def sample_camera(self, n: int, generator: torch.Generator | None = None
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``n`` rays drawn uniformly (with replacement) over every stored ray, in their keyframes' camera
        frames (``generator``, when given, on :attr:`device`).

        Returns origins [n, 3] (zero for a keyframe's own rays), directions [n, 3], depths [n], colours
        [n, 3] and keyframe ids [n].
        """
        if self.size == 0:
            raise ValueError("the keyframe database is empty")
        return self._rays(torch.randint(self.size, (n,), generator=generator, device=self.device))

    def sample(self, n: int, generator: torch.Generator | None = None) -> RayBatch:
        """``n`` rays as :meth:`sample_camera` draws them, in world space at the current poses."""
        origins, dirs, depth, rgb, kf = self.sample_camera(n, generator)
        origins, world = to_world(self.poses()[kf], dirs, origins)
        return RayBatch(origins.contiguous(), world.contiguous(), depth, rgb, kf)


def sample_frame(depth: np.ndarray, rgb: np.ndarray, intr: Intrinsics, pose: np.ndarray, n: int,
                 rng: np.random.Generator, device: torch.device | str = "cpu") -> RayBatch:
    """``n`` random valid-depth rays of one frame, on ``device`` (the current frame's share of a step)."""
    valid = valid_pixels(depth)
    pixels = rng.choice(valid, size=n, replace=len(valid) < n) if len(valid) else valid
    dirs, d, c = frame_rays(depth, rgb, intr, pixels, device)
    origins, world = to_world(torch.as_tensor(np.asarray(pose), dtype=torch.float32, device=device), dirs)
    return RayBatch(origins.contiguous(), world.contiguous(), d, c,
                    torch.full((len(pixels),), -1, dtype=torch.int64, device=device))


def concat(*batches: RayBatch) -> RayBatch:
    """Rays of several batches, in order."""
    return RayBatch(*(torch.cat([getattr(b, f) for b in batches]) for f in
                      ("origins", "directions", "depth", "rgb", "keyframe")))
