"""Bundle adjustment of the keyframe poses against the fixed mixed map (paper eq. 13-16).

Each step draws rays from the keyframe database in their camera frames, places them in the world at
the *corrected* keyframe poses, and lowers the mapping losses (RGB, depth, approximate TSDF, free
space) by moving only the pose model; the field's parameters are frozen, the gradient reaches the
poses through the sample points (the coarse grid's trilinear gradient and the hash grid's).

Pose models (``ba.mode``): ``rba``, the residual pose MLP of RemixFusion, or ``tba``, one free 6-D
correction per keyframe. Both correct *base poses*: a keyframe's pose when it entered the database.

Index normalisation while streaming: the authors feed ``2 i / n - 1`` with ``n`` the final keyframe
count, which an online system does not know. Normalising by the current count instead would shift
every keyframe's input whenever one is added, and with it the correction the MLP has learned for it.
We normalise by a horizon ``H`` (``ba.index_horizon`` keyframes, 4) that doubles when the database
outgrows it: inputs stay in [-1, 1], fixed between doublings, and always spread over at least half of
it. At a doubling the base poses absorb the current corrections and the MLP's output layer is zeroed,
so no pose moves at that moment; the hidden layers keep what they learned. The horizon must start
small: starting at 32 left the first keyframes' inputs 0.06 apart, the MLP could barely tell them
apart, and a drift injected into 40 synthetic frames stayed at 2.7 cm ATE (1.3 cm starting at 4).
"""

import contextlib
import time

import numpy as np
import torch
from torch import Tensor

from ..config import Config
from ..nn.lie import pose_matrix, so3_log
from ..nn.losses import as_floats
from ..nn.mapper import mapping_loss
from ..nn.pose_mlp import FreePoses, PoseMLP
from ..profiling import section
from .field import MixedField, torch_threads
from .keyframes import KeyframeDatabase, to_world
from .optimiser_state import OptimiserState, adam


@contextlib.contextmanager
def frozen(module: torch.nn.Module | None):
    """Within the block ``module``'s parameters take no gradient (the map is fixed during BA)."""
    params = [p for p in module.parameters() if p.requires_grad] if module is not None else []
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class BundleAdjuster(OptimiserState):
    """Optimises the keyframe poses of ``keyframes`` against ``field`` (RBA or TBA, from ``cfg.ba``).

    Call :meth:`step` ``ba.iterations`` times per mapping call, then :meth:`corrected_poses` to read the
    result (the caller writes it back into the database and the coarse grid).

    Args:
        field: the mixed field (fixed during BA).
        keyframes: the keyframe database; its current poses at insertion become the base poses.
        cfg: the run's config (``ba`` for the model, ``mapping`` for rays, samples and loss weights).
        seed: seed of ray sampling.
        threads: torch threads during a step; None keeps the current setting.
    """

    def __init__(self, field: MixedField, keyframes: KeyframeDatabase, cfg: Config, seed: int = 0,
                 threads: int | None = None):
        if cfg.ba.mode not in ("rba", "tba"):
            raise ValueError(f"no pose model for ba.mode={cfg.ba.mode!r}")
        self.field = field
        self.keyframes = keyframes
        self.cfg = cfg
        self.mode = cfg.ba.mode
        b = cfg.ba
        with torch.device(self.device):
            self.model: PoseMLP | FreePoses = (PoseMLP(b.hidden, b.layers, b.pose_scale) if self.mode == "rba"
                                               else FreePoses())
        self.optimizer = self._new_optimizer()
        self.generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.threads = threads
        self.horizon = max(2, int(b.index_horizon))
        self.base = torch.empty(0, 4, 4, dtype=torch.float64, device=self.device)
        """[K, 4, 4] base poses (float64)."""
        self.steps = 0
        self.step_ms: list[float] = []
        self.last: dict[str, float] = {}

    @property
    def device(self) -> torch.device:
        """Where the pose model, its optimiser state and the base poses live: the keyframe database's."""
        return self.keyframes.device

    def _new_optimizer(self) -> torch.optim.Adam:
        lr = self.cfg.ba.lr if self.mode == "rba" else self.cfg.ba.tba_lr
        return adam(self.model.parameters(), lr, tuple(self.cfg.mapping.betas))

    def _rebase(self) -> None:
        """Fold the current corrections into the base poses and zero the model's output."""
        self.base = torch.as_tensor(self.corrected_poses(), device=self.device)
        if isinstance(self.model, PoseMLP):
            self.model.zero_head()
        else:
            self.model.zero_()
        self.optimizer = self._new_optimizer()

    def sync(self) -> None:
        """Take in keyframes added since the last call (their database pose becomes their base pose)."""
        k = len(self.keyframes)
        if k > self.horizon or (isinstance(self.model, FreePoses) and k > self.model.delta.shape[0]):
            self._rebase()
            while self.horizon < k:
                self.horizon *= 2
            if isinstance(self.model, FreePoses) and self.model.reserve(self.horizon):
                self.optimizer = self._new_optimizer()
        if k > len(self.base):
            new = torch.as_tensor(np.stack([self.keyframes.pose(i) for i in range(len(self.base), k)]),
                                  device=self.device)
            self.base = torch.cat([self.base, new])

    def index_input(self, k: int) -> Tensor:
        """[k] normalised keyframe indices ``2 i / H - 1`` (H: the current horizon)."""
        return 2 * torch.arange(k, dtype=torch.float32, device=self.device) / self.horizon - 1

    def _poses(self) -> Tensor:
        """[K, 4, 4] float32 corrected poses, differentiable in the model's parameters."""
        k = len(self.base)
        base = self.base.float()
        aa, t = self.model(self.index_input(k), so3_log(base[:, :3, :3]), base[:, :3, 3])
        return pose_matrix(aa, t)

    def corrected_poses(self) -> np.ndarray:
        """[K, 4, 4] float64 corrected poses (the corrections added to the float64 base poses)."""
        k = len(self.base)
        if k == 0:
            return np.empty((0, 4, 4))
        base = self.base
        with torch.no_grad():
            aa0 = so3_log(base[:, :3, :3])
            aa, t = self.model(self.index_input(k), aa0.float(), base[:, :3, 3].float())
            aa = aa0 + (aa.double() - aa0.float().double())
            t = base[:, :3, 3] + (t.double() - base[:, :3, 3].float().double())
            return pose_matrix(aa, t).cpu().numpy()

    def step(self) -> dict[str, float]:
        """One Adam step of the pose model on ``mapping.rays_per_step`` keyframe rays.

        Returns the loss terms as floats (``total`` included); {} while only the anchor keyframe exists.
        """
        self.sync()
        if len(self.base) < 2:
            return {}
        m = self.cfg.mapping
        t0 = time.perf_counter()
        k_amp = float(self.cfg.ba.amplification)
        with section("ba"), torch_threads(self.threads), frozen(self.field.network):
            self.optimizer.zero_grad(set_to_none=True)
            origins, dirs, depth, rgb, kf = self.keyframes.sample_camera(m.rays_per_step, self.generator)
            origins, world = to_world(self._poses()[kf], dirs, origins)
            weights = {"w_rgb": m.w_rgb, "w_depth": m.w_depth, "w_sdf": m.w_sdf, "w_fs": m.w_fs,
                       "w_smooth": 0.0}
            with section("forward"):
                terms = mapping_loss(lambda p: self.field(p, amplification=k_amp), origins.contiguous(),
                                     world.contiguous(), depth, rgb, trunc=self.field.trunc,
                                     surface_samples=m.surface_samples, uniform_samples=m.uniform_samples,
                                     range_d=m.range_d, near=m.near, far=m.far, weights=weights,
                                     generator=self.generator, free_space_one_sided=k_amp > 1)
            with section("backward"):
                terms["total"].backward()
            with section("optimiser"):
                self.optimizer.step()
        self.steps += 1
        self.step_ms.append(1e3 * (time.perf_counter() - t0))
        self.last = as_floats(terms)
        return self.last
