"""Mapping: Adam over the residual network on rays from the keyframe database (and the newest frame).

:class:`Mapper` is one optimisation step: ``rays_per_step`` keyframe rays plus ``current_frame_rays`` of
the newest frame. The schedule a run follows is :class:`~taichi_remix.mapping.online.OnlineMap`.
"""

import time

import numpy as np
import torch

from ..config import MappingConfig
from ..nn.losses import as_floats
from ..nn.mapper import mapping_loss
from ..profiling import section
from .field import MixedField, torch_threads
from .keyframes import KeyframeDatabase, RayBatch, concat, sample_frame
from .optimiser_state import OptimiserState, adam

WEIGHTS = ("w_rgb", "w_depth", "w_sdf", "w_fs", "w_smooth")


class Mapper(OptimiserState):
    """Optimises ``field.network`` on rays of ``keyframes``.

    Args:
        field: the mixed field (must have a network).
        keyframes: the ray database.
        cfg: mapping parameters (rays, samples, range, near/far, lr, betas, loss weights).
        seed: seed of ray sampling and depth jitter.
        smooth_size, smooth_spacing: lattice points per axis and their spacing (metres) of the hash
            smoothness term (size 0: leave it out). Default 16 x 0.2 m: the span of the paper's 32 x 0.1 m
            at an eighth of the points (at w_smooth 1e-6 the term is tiny; 32^3 cost 25 % of a step).
        threads: torch threads during a step (restored after); None keeps the backend's setting.
    """

    def __init__(self, field: MixedField, keyframes: KeyframeDatabase, cfg: MappingConfig, seed: int = 0,
                 smooth_size: int = 16, smooth_spacing: float = 0.2, threads: int | None = None):
        if field.network is None:
            raise ValueError("the coarse-only field has nothing to optimise")
        self.field = field
        self.keyframes = keyframes
        self.cfg = cfg
        self.optimizer = self._new_optimizer()
        self.generator = torch.Generator(device=keyframes.device).manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.smooth_size = smooth_size
        self.smooth_spacing = smooth_spacing
        self.threads = threads
        self.steps = 0
        self.step_ms: list[float] = []
        self.last: dict[str, float] = {}
        self.history: list[tuple[float, dict[str, float]]] = []
        """(milliseconds, loss terms) of every step."""

    def rays(self, current_frame=None) -> RayBatch:
        """The rays of one step: keyframe rays, plus the newest frame's (``(frame, pose)``) when given."""
        batch = self.keyframes.sample(self.cfg.rays_per_step, self.generator)
        if current_frame is not None and self.cfg.current_frame_rays > 0:
            frame, pose = current_frame
            extra = sample_frame(frame.depth, frame.rgb, frame.intrinsics, pose, self.cfg.current_frame_rays,
                                 self.rng, self.keyframes.device)
            batch = concat(batch, extra)
        return batch

    def loss(self, rays: RayBatch) -> dict[str, torch.Tensor]:
        """The mapping loss terms on ``rays`` (with the graph, for backward)."""
        c = self.cfg
        weights = {name: getattr(c, name) for name in WEIGHTS}
        smooth = None
        if self.smooth_size and c.w_smooth > 0 and self.field.network is not None:
            smooth = self.field.network.smoothness_loss(size=self.smooth_size, spacing=self.smooth_spacing,
                                                           generator=self.generator)
        return mapping_loss(self.field, rays.origins, rays.directions, rays.depth, rays.rgb,
                            trunc=self.field.trunc, surface_samples=c.surface_samples,
                            uniform_samples=c.uniform_samples, range_d=c.range_d, near=c.near, far=c.far,
                            weights=weights, smooth=smooth, generator=self.generator)

    def step(self, current_frame=None) -> dict[str, float]:
        """One Adam step; ``current_frame`` is ``(Frame, pose)`` of the newest frame or None.

        Returns the loss terms as floats (``total`` included).
        """
        t0 = time.perf_counter()
        with section("mapping"), torch_threads(self.threads):
            self.optimizer.zero_grad(set_to_none=True)
            with section("rays"):
                rays = self.rays(current_frame)
            with section("forward"):
                terms = self.loss(rays)
            with section("backward"):
                terms["total"].backward()
            with section("optimiser"):
                self.optimizer.step()
        self.steps += 1
        self.step_ms.append(1e3 * (time.perf_counter() - t0))
        self.last = as_floats(terms)
        self.history.append((self.step_ms[-1], self.last))
        return self.last

    def _new_optimizer(self) -> torch.optim.Adam:
        return adam(self.field.network.parameters(), self.cfg.lr, tuple(self.cfg.betas))
