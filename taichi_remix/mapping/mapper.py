"""Mapping: Adam over the residual network on rays from the keyframe database (and the newest frame).

:class:`Mapper` is one optimisation step; :class:`OnlineMapping` is the schedule a run follows: every
keyframe enters the database, the first frame gets ``warmup_iterations`` steps, then every frame whose
index is a multiple of ``map_every`` (right after its keyframe entered, with the defaults) ``iterations`` steps, each with ``current_frame_rays`` rays of the newest frame besides the
``rays_per_step`` keyframe rays.
"""

import os
import time
from pathlib import Path

import numpy as np
import torch

from ..config import Config, MappingConfig
from ..nn.mapper import mapping_loss
from ..volume.coarse import CoarseGrid
from .field import MixedField, torch_threads
from .keyframes import KeyframeDatabase, RayBatch, concat, sample_frame

WEIGHTS = ("w_rgb", "w_depth", "w_sdf", "w_fs", "w_smooth")


class Mapper:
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
        self.optimizer = torch.optim.Adam(field.network.parameters(), lr=cfg.lr, betas=tuple(cfg.betas))
        self.generator = torch.Generator().manual_seed(seed)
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
                                 self.rng)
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
        with torch_threads(self.threads):
            self.optimizer.zero_grad(set_to_none=True)
            terms = self.loss(self.rays(current_frame))
            terms["total"].backward()
            self.optimizer.step()
        self.steps += 1
        self.step_ms.append(1e3 * (time.perf_counter() - t0))
        self.last = {k: float(v.detach()) for k, v in terms.items()}
        self.history.append((self.step_ms[-1], self.last))
        return self.last

    def warmup(self, iterations: int, current_frame=None) -> dict[str, float]:
        """``iterations`` steps (on the first frame: the database then holds only it)."""
        for _ in range(iterations):
            self.step(current_frame)
        return self.last

    def state_dict(self) -> dict:
        return {"network": self.field.network.state_dict(), "optimizer": self.optimizer.state_dict(),
                "steps": self.steps, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.field.network.load_state_dict(state["network"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.steps = int(state["steps"])
        self.generator.set_state(state["generator"])

    def save(self, path: str | os.PathLike) -> Path:
        """torch.save the network and optimiser state atomically (temporary file, then os.replace)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        try:
            torch.save(self.state_dict(), tmp)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path


class OnlineMapping:
    """The residual mapping of a run: keyframe database, mixed field and mapper, fed frame by frame.

    Build it beside the coarse grid; call :meth:`on_frame` after the frame was fused (the coarse grid
    must already hold the first frame when the field is created).

    Args:
        cfg: the run's config.
        coarse: the run's coarse grid.
        network_only: ablation: the network without the coarse base.
    """

    def __init__(self, cfg: Config, coarse: CoarseGrid, network_only: bool = False):
        self.cfg = cfg
        self.coarse = coarse
        self.network_only = network_only
        self.keyframes = KeyframeDatabase(cfg.mapping.keyframe_pixel_fraction, cfg.system.seed)
        self.field: MixedField | None = None
        self.mapper: Mapper | None = None
        self.frames = 0

    def on_frame(self, frame, pose: np.ndarray, keyframe: bool | None = None) -> dict[str, float] | None:
        """Take in a fused frame at ``pose``; returns the last step's losses when mapping ran."""
        m = self.cfg.mapping
        if keyframe is None:
            keyframe = frame.index % m.keyframe_every == 0
        if keyframe:
            self.keyframes.add(frame.depth, frame.rgb, frame.intrinsics, pose, frame.index)
        self.frames += 1
        if self.mapper is None:
            if not len(self.keyframes):
                return None
            self.field = MixedField.from_config(self.cfg, self.coarse, pose[:3, 3],
                                                network_only=self.network_only)
            self.mapper = Mapper(self.field, self.keyframes, m, self.cfg.system.seed)
            return self.mapper.warmup(m.warmup_iterations, (frame, pose)) if m.warmup_iterations else None
        if m.map_every > 0 and frame.index % m.map_every == 0 and m.iterations > 0:
            for _ in range(m.iterations):
                self.mapper.step((frame, pose))
            return self.mapper.last
        return None

    def csv(self) -> str:
        """Every mapping step as CSV: step, ms, then the loss terms."""
        names = ("total", "rgb", "depth", "sdf", "fs", "smooth")
        rows = ["step,ms," + ",".join(names)]
        for i, (ms, terms) in enumerate(self.mapper.history if self.mapper else []):
            rows.append(f"{i},{ms:.2f}," + ",".join(f"{terms.get(n, float('nan')):.6g}" for n in names))
        return "\n".join(rows) + "\n"

    @property
    def ms_per_step(self) -> float:
        """Median milliseconds of a mapping step so far (nan before any)."""
        return float(np.median(self.mapper.step_ms)) if self.mapper and self.mapper.step_ms else float("nan")
