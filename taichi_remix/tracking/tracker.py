"""Frame-to-model tracking by randomized optimization over particle swarm templates (ROSEFusion's
update, RemixFusion appendix "Camera Tracking").

Per iteration k the template of size ``pst_sizes[k % 3]`` is scored on the frame's pixels sampled with
stride ``pixel_strides[k % 3]`` (the offset shifts each iteration). Particles that fit better than the
current pose, and see at least half as many points, form the advanced set (at most ``max_advanced``, in
template order); the pose moves by their fitness-gain-weighted mean step (translation added, rotation
left-multiplied) and the search size becomes ``s_c * f_mean * s_hat + min_search_size`` per dimension,
with ``s_hat`` the normalised |mean step|. When no particle improves, the search size halves (down to
its floor), so the next template searches closer.
"""

from dataclasses import dataclass

import numpy as np

from ..config import TrackingConfig
from ..geometry import pixel_rays
from ..io.frame import Frame
from ..volume.sparse import SparseVolume
from .pst import templates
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
    """Camera-frame points [M, 3] of the valid-depth pixels on a ``stride`` grid shifted by ``offset``."""
    o = offset % stride
    depth = frame.depth[o::stride, o::stride]
    rays = pixel_rays(frame.intrinsics)[o::stride, o::stride]
    valid = depth > 0
    return rays[valid] * depth[valid, None]


class Tracker:
    """Tracks frames against a volume (the moving volume) with the configured template schedule."""

    def __init__(self, cfg: TrackingConfig, template_cache=None):
        self.cfg = cfg
        self.templates = templates(tuple(cfg.pst_sizes), cfg.templates_per_size, template_cache)

    def track(self, frame: Frame, volume: SparseVolume, init_pose: np.ndarray) -> TrackResult:
        """Estimate the camera-to-world pose of ``frame``, starting from ``init_pose``."""
        cfg = self.cfg
        pose = np.array(init_pose, dtype=np.float64)
        size = np.full(6, cfg.init_search_size)
        fitness, count = np.inf, 0
        for k in range(cfg.iterations):
            n_particles = cfg.pst_sizes[k % len(cfg.pst_sizes)]
            rows = self.templates[n_particles][(k // len(cfg.pst_sizes)) % cfg.templates_per_size]
            stride = cfg.pixel_strides[k % len(cfg.pixel_strides)]
            points = sample_points(frame, stride, k)
            if len(points) == 0:
                break
            fit, counts = score_particles(volume, points, pose, rows, size)
            fitness, count = float(fit[0]), int(counts[0])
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
            size = cfg.scale_coefficient * float(np.mean(fit[better])) * s_hat + cfg.min_search_size
        final_points = sample_points(frame, cfg.pixel_strides[-1], 0)
        fit, counts = score_particles(volume, final_points, pose, np.zeros((1, 6), np.float32), size)
        fitness, count = float(fit[0]), int(counts[0])
        ok = count >= cfg.min_valid_points and fitness <= cfg.max_fitness
        return TrackResult(pose, fitness, count, size, ok)
