"""Ranges and relations every resolved configuration must satisfy, checked before a run starts.

Types are checked as values are read (:mod:`.config_files`); here every number gets a range that the
code behind it can work with (a zero voxel size divides by zero, a 0.1 mm one sizes the moving volume's
ring beyond what a process can hold, a negative iteration count silently does nothing), and values
that depend on each other are checked together. A violation is a one-line :class:`~.errors.UserError`
naming the key, its value, the accepted range and where the value came from.
"""

import math
import os
from collections.abc import Iterable
from pathlib import Path
from dataclasses import dataclass

from .config import Config
from .errors import UserError

INF = math.inf


@dataclass(frozen=True)
class Range:
    """Accepted values ``lo <= v <= hi`` (``lo < v`` when ``open_low``); NaN is never accepted."""

    lo: float
    hi: float
    open_low: bool = False

    def holds(self, v: float) -> bool:
        return (self.lo < v if self.open_low else self.lo <= v) and v <= self.hi

    def __str__(self) -> str:
        hi = "inf" if self.hi == INF else f"{self.hi:g}"
        return f"{'(' if self.open_low else '['}{self.lo:g}, {hi}]"


def positive(hi: float = INF) -> Range:
    return Range(0.0, hi, open_low=True)


def at_least(lo: float, hi: float = 1e9) -> Range:
    return Range(lo, hi)


FRACTION = Range(0.0, 1.0)
COUNT = at_least(0)
SEED_MAX = 2**32 - 1

RANGES: dict[str, Range] = {
    "sensor.min_depth": Range(0.0, 100.0),
    "sensor.max_depth": Range(0.0, 1000.0),
    "sensor.depth_sigma": Range(0.0, 10.0),
    "tracking.iterations": at_least(1, 10_000),
    "tracking.pst_sizes": at_least(1, 10_000_000),
    "tracking.pixel_strides": at_least(1, 1024),
    "tracking.check_stride": at_least(1, 1024),
    "tracking.templates_per_size": at_least(1, 100),
    "tracking.init_search_size": positive(1.0),
    "tracking.scale_coefficient": Range(0.0, 100.0),
    "tracking.min_search_size": Range(0.0, 1.0),
    "tracking.max_advanced": at_least(1, 10_000_000),
    "tracking.drop_sigmas": Range(0.0, 100.0),
    "tracking.max_depth": Range(0.0, 1000.0),
    "tracking.min_normal_cos": FRACTION,
    "tracking.edge_jump": positive(),
    "tracking.lost_point_cost": Range(0.0, 100.0),
    "tracking.min_valid_points": COUNT,
    "tracking.initial_noise_floor": FRACTION,
    "tracking.flag_level": FRACTION,
    "tracking.noise_floor_frames": at_least(1),
    "tracking.stop_gain": FRACTION,
    "tracking.stop_patience": at_least(1, 10_000),
    "tracking.refine_iterations": at_least(0, 10_000),
    "tracking.photometric_weight": Range(0.0, 1e6),
    "tracking.coarse_stage_level": FRACTION,
    "tracking.settled_level": FRACTION,
    "tracking.coarse_iterations": at_least(0, 10_000),
    "tracking.coarse_init_search_size": positive(1.0),
    "tracking.coarse_scale_coefficient": Range(0.0, 100.0),
    "moving_volume.size": positive(1000.0),
    "moving_volume.voxel_size": Range(0.001, 1.0),
    "moving_volume.trunc_voxels": Range(1.0, 100.0),
    "moving_volume.max_weight": positive(),
    "moving_volume.recentre_distance": positive(1000.0),
    "coarse.voxel_size": Range(0.005, 10.0),
    "coarse.trunc": positive(100.0),
    "coarse.max_weight": positive(),
    "coarse.keyframe_depth_downsample": at_least(1, 64),
    "residual.trunc": positive(10.0),
    "residual.hash_levels": at_least(1, 64),
    "residual.hash_features": at_least(1, 64),
    "residual.hash_base_resolution": at_least(1, 1_000_000),
    "residual.hash_finest_cell": Range(0.001, 100.0),
    "residual.hash_log2_table_size": at_least(4, 28),
    "residual.oneblob_bins": at_least(1, 1024),
    "residual.sdf_hidden": at_least(1, 4096),
    "residual.geo_features": at_least(1, 4096),
    "residual.color_hidden": at_least(1, 4096),
    "mapping.keyframe_every": at_least(1),
    "mapping.keyframe_pixel_fraction": positive(1.0),
    "mapping.map_every": COUNT,
    "mapping.iterations": at_least(0, 1_000_000),
    "mapping.warmup_iterations": at_least(0, 1_000_000),
    "mapping.final_iterations": at_least(0, 1_000_000),
    "mapping.final_min_iterations": at_least(0, 1_000_000),
    "mapping.rays_per_step": at_least(1, 10_000_000),
    "mapping.current_frame_rays": at_least(0, 10_000_000),
    "mapping.surface_samples": at_least(0, 4096),
    "mapping.uniform_samples": at_least(0, 4096),
    "mapping.range_d": positive(100.0),
    "mapping.near": Range(0.0, 1000.0),
    "mapping.far": positive(1000.0),
    "mapping.lr": positive(10.0),
    "mapping.betas": Range(0.0, 0.999999),
    "mapping.w_rgb": Range(0.0, 1e9),
    "mapping.w_depth": Range(0.0, 1e9),
    "mapping.w_sdf": Range(0.0, 1e9),
    "mapping.w_fs": Range(0.0, 1e9),
    "mapping.w_smooth": Range(0.0, 1e9),
    "ba.iterations": at_least(0, 1_000_000),
    "ba.lr": positive(10.0),
    "ba.tba_lr": positive(10.0),
    "ba.hidden": at_least(1, 65536),
    "ba.layers": at_least(1, 100),
    "ba.pose_scale": positive(100.0),
    "ba.amplification": Range(1.0, 100.0),
    "ba.index_horizon": at_least(1),
    "system.seed": at_least(0, SEED_MAX),
    "system.mapping_threads": at_least(0, 1024),
    "system.max_lead_frames": at_least(1),
    "system.checkpoint_every": at_least(1),
    "system.checkpoint_seconds": Range(0.0, 1e9),
    "system.max_unreadable_frames": COUNT,
}
"""The accepted range of every numeric key (of each element, for lists)."""

MAX_WINDOW_VOXELS = 2048
"""Voxels along one axis of the moving volume's window (its ring of blocks is sized from it)."""


def _values(value) -> Iterable[float]:
    return value if isinstance(value, tuple) else (value,)


def check_config(cfg: Config, sources: dict[str, str] | None = None) -> None:
    """Raise a one-line :class:`UserError` for the first key outside its range or relation.

    Args:
        sources: where keys were set (``section.key`` -> a file or ``--set ...``), named in the message.
    """
    sources = sources or {}

    def fail(key: str, problem: str, *related: str) -> None:
        where = list(dict.fromkeys(sources[k] for k in (key, *related) if k in sources))
        raise UserError(f"config key '{key}' {problem}" + (f" ({'; '.join(where)})" if where else ""))

    for key, accepted in RANGES.items():
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if not all(accepted.holds(float(v)) for v in _values(value)):
            fail(key, f"= {value!r} is outside {accepted}")

    t, mv, m = cfg.tracking, cfg.moving_volume, cfg.mapping
    if len(t.pst_sizes) != len(t.pixel_strides):
        fail("tracking.pixel_strides", f"has {len(t.pixel_strides)} entries, tracking.pst_sizes "
                                       f"{len(t.pst_sizes)}: they are cycled together, one stride per size",
             "tracking.pst_sizes")
    voxels = max(mv.size) / mv.voxel_size
    if voxels > MAX_WINDOW_VOXELS:
        fail("moving_volume.voxel_size", f"= {mv.voxel_size:g} gives {voxels:.0f} voxels along the "
                                         f"{max(mv.size):g} m window (moving_volume.size), more than "
                                         f"{MAX_WINDOW_VOXELS}: use a larger voxel or a smaller window",
             "moving_volume.size")
    s = cfg.sensor
    if s.max_depth > 0 and s.min_depth >= s.max_depth:
        fail("sensor.min_depth", f"= {s.min_depth:g} is not below sensor.max_depth = {s.max_depth:g}",
             "sensor.max_depth")
    if m.near >= m.far:
        fail("mapping.near", f"= {m.near:g} is not below mapping.far = {m.far:g}", "mapping.far")
    if m.surface_samples + m.uniform_samples < 1:
        fail("mapping.surface_samples", "and mapping.uniform_samples are both 0: a ray needs samples",
             "mapping.uniform_samples")


HASH_COPIES = 4
"""Copies of the hash tables a run holds: the weights, their gradients and Adam's two moments."""
KEYFRAME_RAY_BYTES = 2 * 2 + 4 + 3 + 4
"""Bytes of one stored keyframe ray: pixel (int16 u, v), depth (float32), colour (uint8), view (int32)."""
ATTACHED_SHARE = 0.25
"""Rays the frames attached to keyframes add (``mapping.attach_frames``: the pixels their keyframe did not
see), as a share of the keyframes' own: 6, 10 and 18 % on the 3DMatch fixture, the Kinect hall and the
Kinect apartment."""
KEYFRAME_PIXEL_BYTES = 4 * (1 + 3)
"""Bytes per kept pixel of the coarse grid's keyframe images (depth and colour, for re-integration)."""
MEMORY_SHARE = 0.8
"""What a run may plan to use of the machine's memory (the volumes, bounded at 1 GiB each, come on top)."""


def machine_memory() -> int | None:
    """Bytes of memory this process may use: the machine's, or its cgroup's limit when lower (None when
    neither can be read)."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit.isdigit():
            total = min(total, int(limit))
    except OSError:
        pass
    return total


def planned_memory(cfg: Config, frames: int, width: int, height: int) -> dict[str, int]:
    """Bytes of what the run of ``cfg`` over ``frames`` frames of ``width`` x ``height`` allocates by
    design (the sparse volumes grow with what is observed and stop at their own bound), by the config key
    that sizes it."""
    keyframes = 0 if frames <= 0 else -(-frames // cfg.mapping.keyframe_every)
    ds = cfg.coarse.keyframe_depth_downsample
    planned = {"coarse.keyframe_depth_downsample":
               keyframes * -(-width // ds) * -(-height // ds) * KEYFRAME_PIXEL_BYTES}
    r = cfg.residual
    if r.enabled:
        planned["residual.hash_log2_table_size"] = (HASH_COPIES * r.hash_levels * 2**r.hash_log2_table_size
                                                    * r.hash_features * 4)
        attached = 1.0 + (ATTACHED_SHARE if cfg.mapping.attach_frames else 0.0)
        planned["mapping.keyframe_pixel_fraction"] = int(keyframes * cfg.mapping.keyframe_pixel_fraction
                                                         * attached * width * height * KEYFRAME_RAY_BYTES)
    return planned


def check_memory(cfg: Config, frames: int, width: int, height: int, available: int | None = None) -> None:
    """Raise a one-line :class:`UserError` when :func:`planned_memory` exceeds ``MEMORY_SHARE`` of the
    machine's memory (``available``, default :func:`machine_memory`), naming the key of the largest part."""
    available = machine_memory() if available is None else available
    if available is None:
        return
    planned = planned_memory(cfg, frames, width, height)
    total = sum(planned.values())
    if total <= MEMORY_SHARE * available:
        return
    key = max(planned, key=planned.get)
    section, name = key.split(".")
    raise UserError(f"config key '{key}' = {getattr(getattr(cfg, section), name)!r}: the run would need about "
                    f"{total / 2**30:.1f} GiB ({planned[key] / 2**30:.1f} GiB of it for what this key sizes, "
                    f"{frames} frames of {width}x{height}), more than {MEMORY_SHARE:.0%} of the "
                    f"{available / 2**30:.1f} GiB this machine has")
