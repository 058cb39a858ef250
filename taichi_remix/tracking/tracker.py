"""Frame-to-model tracking by randomized optimization over particle swarm templates (ROSEFusion's
update, RemixFusion appendix "Camera Tracking").

Per iteration k the template of size ``pst_sizes[k % 3]`` is scored on the frame's pixels sampled with
stride ``pixel_strides[k % 3]`` (at 640 px width; the offset shifts each iteration). Particles that fit
better than the current pose, and see at least half as many points, form the advanced set (at most
``max_advanced``, in template order); the pose moves by their fitness-gain-weighted mean step
(translation added, rotation left-multiplied) and the search size becomes
``s_c * f_mean * s_hat + min_search_size`` per dimension, with ``s_hat`` the normalised |mean step|.
When no particle improves, the search size halves (down to its floor), so the next template searches
closer.

Three departures from the authors' code, each measured (tests/test_tracking_tracker.py and the note of
issue 4): points a particle loses relative to the current pose count as fully truncated (otherwise
pushing points behind the surface wins); a few Gauss-Newton steps on the trilinear TSDF finish the
search (:mod:`.refine`: nearest-voxel scores cannot resolve below half a voxel, and the search's last
steps jitter with the depth noise); and a start pose that fits badly is first searched against the
coarse grid, whose 20 cm band still sees offsets beyond the fine volume's 3 cm.
"""

from dataclasses import dataclass

import numpy as np

from ..config import TrackingConfig
from ..geometry import pixel_rays
from ..io.frame import Frame
from ..volume.sparse import SparseVolume
from .pst import templates
from .refine import refine_pose
from .score import particle_poses, score_particles


@dataclass(frozen=True)
class TrackResult:
    """The outcome of tracking one frame."""

    pose: np.ndarray
    """4x4 camera-to-world estimate."""
    fitness: float
    """Mean |TSDF| (truncation units) of the sampled points at the final pose."""
    valid_points: int
    """Sampled points that landed on observed voxels at the final pose."""
    search_size: np.ndarray
    """[6] final search size."""
    ok: bool
    """False when the frame was flagged: too few valid points or fitness above the threshold."""


def sample_points(frame: Frame, stride: int, offset: int) -> np.ndarray:
    """Camera-frame points [M, 3] of the valid-depth pixels on a grid shifted by ``offset``.

    ``stride`` is the pixel stride at 640 pixels of width, scaled to the frame's width, so a frame
    yields about as many points as the paper's 640x480 frames at any resolution.
    """
    step = max(1, round(stride * frame.intrinsics.width / 640))
    o = offset % step
    depth = frame.depth[o::step, o::step]
    rays = pixel_rays(frame.intrinsics)[o::step, o::step]
    valid = depth > 0
    return rays[valid] * depth[valid, None]


class Tracker:
    """Tracks frames against a volume (the moving volume) with the configured template schedule."""

    def __init__(self, cfg: TrackingConfig, template_cache=None):
        self.cfg = cfg
        self.templates = templates(tuple(cfg.pst_sizes), cfg.templates_per_size, template_cache)

    def track(self, frame: Frame, volume: SparseVolume, init_pose: np.ndarray,
              coarse: SparseVolume | None = None) -> TrackResult:
        """Estimate the camera-to-world pose of ``frame``, starting from ``init_pose``.

        When ``coarse`` (the coarse grid) is given and the start pose fits the fine volume worse than
        ``coarse_stage_fitness``, the search first runs ``coarse_iterations`` against the coarse grid,
        whose wide truncation still sees offsets the fine volume's band cannot.
        """
        cfg = self.cfg
        pose = np.array(init_pose, dtype=np.float64)
        check = sample_points(frame, cfg.pixel_strides[-1], 0)
        if len(check) == 0:
            return TrackResult(pose, np.inf, 0, np.full(6, cfg.init_search_size), False)
        start_fitness = _fitness(volume, check, pose)[0]
        if coarse is not None and cfg.coarse_iterations > 0 and not start_fitness <= cfg.coarse_stage_fitness:
            pose, _ = self._search(frame, coarse, pose, cfg.coarse_init_search_size, cfg.coarse_iterations,
                                   cfg.coarse_scale_coefficient, interpolate=True)
        pose, size = self._search(frame, volume, pose, cfg.init_search_size, cfg.iterations, cfg.scale_coefficient)
        pose = refine_pose(volume, check, pose, cfg.refine_iterations)
        fitness, count = _fitness(volume, check, pose)
        ok = count >= cfg.min_valid_points and fitness <= cfg.max_fitness
        return TrackResult(pose, fitness, count, size, ok)

    def _search(self, frame: Frame, volume: SparseVolume, pose: np.ndarray, init_size: float,
                iterations: int, scale: float, interpolate: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``iterations`` steps of the randomized search from ``pose``; returns the pose and the search size.

        Lookups are trilinear when ``interpolate`` (the coarse grid's wide voxels need it), else nearest-voxel.
        """
        cfg = self.cfg
        size = np.full(6, init_size)
        cycle = len(cfg.pst_sizes)
        current = []  # fitness of the current pose per iteration (same template and stride every cycle)
        for k in range(iterations):
            n_particles = cfg.pst_sizes[k % len(cfg.pst_sizes)]
            rows = self.templates[n_particles][(k // len(cfg.pst_sizes)) % cfg.templates_per_size]
            points = sample_points(frame, cfg.pixel_strides[k % len(cfg.pixel_strides)], k)
            fit, counts = score_particles(volume, points, pose, rows, size, interpolate)
            fit = _penalise_lost_points(fit, counts)
            current.append(float(fit[0]))
            if cfg.early_stop and k >= 2 * cycle - 1 and current[k] > (1.0 - cfg.stop_gain) * current[k - cycle]:
                break  # a whole template cycle gained less than stop_gain: converged (or stuck)
            better = np.flatnonzero((fit < fit[0]) & (counts >= 0.5 * counts[0]) & (counts > 0))
            better = better[: cfg.max_advanced]
            if len(better) == 0:
                size = np.maximum(size * 0.5, cfg.min_search_size)
                continue
            gain = (fit[0] - fit[better]).astype(np.float64)
            step_rows = (gain[:, None] * rows[better]).sum(axis=0) / gain.sum()
            pose = particle_poses(pose, step_rows[None], size)[0]
            step = np.abs(step_rows * size)
            s_hat = step / max(float(np.linalg.norm(step)), 1e-12)
            size = scale * float(np.mean(fit[better])) * s_hat + cfg.min_search_size
        return pose, size


def _fitness(volume: SparseVolume, points: np.ndarray, pose: np.ndarray,
             interpolate: bool = False) -> tuple[float, int]:
    """Fitness and counted points of ``points`` (camera frame) at ``pose``."""
    fit, counts = score_particles(volume, points, pose, np.zeros((1, 6), np.float32), np.zeros(6), interpolate)
    return float(fit[0]), int(counts[0])


def _penalise_lost_points(fitness: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Fitness with every point a particle sees fewer than the current pose (row 0) counted as |TSDF| = 1.

    The mean over observed points alone rewards poses that push points off the observed surface (behind
    it, into unobserved voxels): a frame shifted by the truncation along the view then fits well.
    """
    ref = counts[0]
    lost = np.maximum(ref - counts, 0)
    with np.errstate(invalid="ignore"):
        return np.where(counts > 0, (fitness * counts + lost) / np.maximum(counts, ref), np.inf).astype(np.float32)
