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

Departures from the authors' code, each measured (tests/test_tracking_*.py and bench/track_study.py):
points a particle loses relative to the current pose count as fully truncated (otherwise pushing points
behind the surface wins); Levenberg-Marquardt steps on the trilinear
TSDF finish the search (:mod:`.refine`: nearest-voxel scores cannot resolve below half a voxel, and the
search's last steps jitter with the depth noise); a frame whose start or result fits badly is searched
again from its start against the coarse grid, whose 20 cm band still sees offsets beyond the fine
volume's 3 cm, and only a better result is kept; the
flag and coarse-stage thresholds follow the running noise floor instead of a fixed 0.5; a result
worse than the start keeps the start; the search stops once ``stop_patience`` iterations in a row
gained nothing on the frame's fixed check points, keeping the pose that fits them best (the paper runs
all ``iterations``; lite's 11 took 530 ms per 640x480 frame on 2 cores, mostly after the swarm had
stopped gaining); every point is weighted by its sensor noise (``noise_weights``: the search, the check
points and the refinement alike); and the refinement adds grey-level residuals against the previous
frame (:mod:`.photometric`), which see the sideways shift and yaw that a deep room's TSDF fit cannot
tell apart (the hall with Kinect noise: 30.5 cm ATE unweighted and without them, 0.20 cm with both);
and a particle stops being scored once a paired test on its first points finds it clearly worse than the
current pose (``drop_sigmas``, :mod:`.score`: the scoring of a 640x480 frame took about 3x less time, at
the same ATE on the study's sequences).
"""

from dataclasses import dataclass

import numpy as np

from ..backend import TAICHI_LOCK
from ..config import TrackingConfig
from ..io.frame import Frame
from ..profiling import section
from ..volume.sparse import SparseVolume
from .photometric import PhotometricReference, grey
from .points import FramePoints, PointFilter, point_weights
from .pst import templates
from .refine import Photometric, refine_pose, refinement_costs
from .score import score_particles
from .search import Search, SearchBuffers, SearchParams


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
    iterations: int = 0
    """Iterations the randomized searches ran (fine and coarse stages together)."""


class Check:
    """A frame's fixed check points and their noise weights: what a pose is judged by (convergence, the
    kept result, flags) and refined on, with the same weights as the search's fitness."""

    def __init__(self, points: np.ndarray, point_filter: PointFilter, photometric: Photometric | None = None):
        self.points = points
        self.weights = point_weights(points[:, 2], point_filter)
        self.photometric = photometric

    def costs(self, volume: SparseVolume, poses: list[np.ndarray], lost_cost: float) -> list[float]:
        """The refinement's cost (trilinear TSDF, and grey levels when given) at each of ``poses``."""
        with section("refine"):
            return refinement_costs(volume, self.points, poses, lost_cost=lost_cost, weights=self.weights,
                                    photometric=self.photometric)

    def fitness(self, volume: SparseVolume, pose: np.ndarray, interpolate: bool = False) -> tuple[float, int, float]:
        """Fitness, counted points and their mass at ``pose``."""
        with section("score coarse grid" if interpolate else "score"):
            fit, counts, mass = score_particles(volume, self.points, pose, np.zeros((1, 6), np.float32), np.zeros(6),
                                                interpolate, self.weights)
        return float(fit[0]), int(counts[0]), float(mass[0])


class Tracker:
    """Tracks frames against a volume (the moving volume) with the configured template schedule."""

    def __init__(self, cfg: TrackingConfig, template_cache=None,
                 depth_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0), map_sigma: float = 0.003):
        """``depth_sigma``: the sensor's noise model (zero: unweighted points); ``map_sigma``: the error of
        the volume's own lookups (metres), added in quadrature to the sensor's."""
        self.cfg = cfg
        self.template_cache = None if template_cache is None else str(template_cache)
        """Folder of the template cache (None: the default one)."""
        self.buffers = self._buffers()
        self.point_filter = PointFilter(cfg.max_depth, cfg.min_normal_cos, depth_sigma=tuple(depth_sigma),
                                        sigma_floor=map_sigma, edge_jump=cfg.edge_jump)
        self.recent_fitness: list[float] = []
        """Final fitness of the last ``noise_floor_frames`` well-tracked frames (the running noise floor; a list,
        not a deque, as checkpoints hold plain containers)."""
        self.reference: PhotometricReference | None = None
        """The last frame passed to :meth:`remember` (the photometric term's reference)."""
        self._grey: tuple[int, np.ndarray] | None = None
        """(index, grey levels) of the frame :meth:`track` last read grey levels of, for :meth:`remember`."""

    def _buffers(self) -> SearchBuffers:
        cfg = self.cfg
        return SearchBuffers(templates(tuple(cfg.pst_sizes), cfg.templates_per_size, self.template_cache),
                             cfg.max_advanced)

    def __getstate__(self) -> dict:
        """The tracker without its device buffers: a checkpoint holds none, and a resumed run rebuilds them
        on its own device."""
        return {k: v for k, v in self.__dict__.items() if k != "buffers"}

    def __setstate__(self, state: dict) -> None:
        state = dict(state)
        state.pop("templates", None)  # checkpoints written before the search ran on the device held these
        state.setdefault("template_cache", None)
        self.__dict__.update(state)
        self.buffers = self._buffers()

    def remember(self, frame: Frame, pose: np.ndarray) -> None:
        """Keep ``frame`` at ``pose`` (a well-tracked or placed frame) as the next frame's photometric reference."""
        if self.cfg.photometric_weight > 0:
            known, self._grey = self._grey, None
            image = known[1] if known is not None and known[0] == frame.index else None
            self.reference = PhotometricReference(frame.rgb, frame.depth, frame.intrinsics, pose, image=image)

    def record_fitness(self, fitness: float) -> None:
        """Add a well-tracked frame's fitness to the noise floor (beyond ``noise_floor_frames`` the oldest leaves)."""
        self.recent_fitness = (self.recent_fitness + [float(fitness)])[-self.cfg.noise_floor_frames:]

    def noise_floor(self) -> float | None:
        """Median fitness of the recent well-tracked frames (None before the first): what noise alone costs."""
        return float(np.median(self.recent_fitness)) if self.recent_fitness else None

    def threshold(self, level: float) -> float:
        """The fitness ``level`` of the way from the noise floor to a complete misfit (1); before any frame
        was tracked the floor is ``initial_noise_floor``.

        A fixed threshold of 0.5 flagged nearly every frame of a deep room, whose Kinect noise alone
        scores 0.56, and fired the coarse stage on noise; halfway from the floor to 1 is about 0.5 on
        clean data (floor near 0) and follows the sensor on noisy data.
        """
        floor = self.noise_floor()
        floor = self.cfg.initial_noise_floor if floor is None else floor
        return floor + level * (1.0 - floor)

    def track(self, frame: Frame, volume: SparseVolume, init_pose: np.ndarray,
              coarse: SparseVolume | None = None) -> TrackResult:
        """Estimate the camera-to-world pose of ``frame``, starting from ``init_pose``.

        The search runs against the fine volume and is refined by Gauss-Newton steps. When ``coarse``
        (the coarse grid) is given and that result fits worse than the coarse-stage threshold, or the start
        does while the result has not settled near the noise floor (``settled_level``), the search also
        runs ``coarse_iterations`` against the coarse grid from the start,
        whose wide truncation still sees offsets the fine band cannot, then the fine search again; the
        better of the two results is kept. A result that costs more than the start gives way to the
        start. Both comparisons use the refinement's cost (the TSDF term, plus the grey-level term when
        ``photometric_weight`` > 0 and a previous frame was remembered), since that is what the result
        minimised. The frame is flagged when it keeps too few valid points or its fitness exceeds the
        flag threshold (:meth:`threshold`).
        """
        cfg = self.cfg
        start = np.array(init_pose, dtype=np.float64)
        with section("points"):
            points = FramePoints(frame.depth, frame.intrinsics, self.point_filter)
            photometric = None
            if self.reference is not None and cfg.photometric_weight > 0:
                self._grey = (frame.index, grey(frame.rgb))
                values = points.values(self._grey[1], cfg.check_stride, 0).astype(np.float64)
                photometric = Photometric(self.reference, values, cfg.photometric_weight)
            check = Check(points.sample(cfg.check_stride, 0), self.point_filter, photometric)
        if len(check.points) == 0:
            return TrackResult(start, np.inf, 0, np.full(6, cfg.init_search_size), False)
        start_fit = check.fitness(volume, start)
        pose, size, iterations = self._fine(points, check, volume, start, start_fit)
        fitness, count, _ = check.fitness(volume, pose)
        trigger = self.threshold(cfg.coarse_stage_level)
        settled = (cfg.settled_level > 0 and self.noise_floor() is not None
                   and fitness <= self.threshold(cfg.settled_level))
        bad_start = not start_fit[0] <= trigger and not settled
        if coarse is not None and cfg.coarse_iterations > 0 and (bad_start or not fitness <= trigger):
            # The start or the result fits badly: search the coarse grid from the start, then the fine volume
            # again, and keep the better result (a coarse result taken unseen pulled fast frames 5-7 cm off).
            moved, _, coarse_its = self._search(points, check, coarse, start, cfg.coarse_init_search_size,
                                                cfg.coarse_iterations, cfg.coarse_scale_coefficient, interpolate=True)
            moved, moved_size, fine_its = self._fine(points, check, volume, moved)
            iterations += coarse_its + fine_its
            before, after = check.costs(volume, [pose, moved], cfg.lost_point_cost)
            if after < before:
                pose, size = moved, moved_size
                fitness, count, _ = check.fitness(volume, pose)
        start_cost, cost = check.costs(volume, [start, pose], cfg.lost_point_cost)
        if cost > start_cost:
            pose, (fitness, count, _) = start, start_fit
        ok = count >= cfg.min_valid_points and fitness <= self.threshold(cfg.flag_level)
        if ok:
            self.record_fitness(fitness)
        return TrackResult(pose, fitness, count, size, ok, iterations)

    def _fine(self, points: FramePoints, check: Check, volume: SparseVolume, pose: np.ndarray,
              pose_fit: tuple[float, int, float] | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """The search against the fine volume from ``pose`` (with its fitness and count on ``check`` when
        known), then the Gauss-Newton refinement on ``check``; returns the pose, search size and search
        iterations."""
        cfg = self.cfg
        pose, size, iterations = self._search(points, check, volume, pose, cfg.init_search_size, cfg.iterations,
                                              cfg.scale_coefficient, pose_fit=pose_fit)
        with section("refine"):
            pose = refine_pose(volume, check.points, pose, cfg.refine_iterations, lost_cost=cfg.lost_point_cost,
                               weights=check.weights, photometric=check.photometric)
        return pose, size, iterations

    def _search(self, frame_points: FramePoints, check: Check, volume: SparseVolume, pose: np.ndarray,
                init_size: float, iterations: int, scale: float,
                interpolate: bool = False, pose_fit: tuple[float, int, float] | None = None
                ) -> tuple[np.ndarray, np.ndarray, int]:
        """At most ``iterations`` steps of the randomized search from ``pose`` (with its fitness and count on
        ``check`` when known); returns the pose that fits the ``check`` points best, its search size and the
        iterations run.

        Each iteration scores its own stride and offset, whose fitness values cannot be compared, so
        convergence is judged on the fixed ``check`` points: the search stops once ``stop_patience``
        iterations in a row lowered their best fitness by less than ``stop_gain`` (on the 640x480 room the
        swarm stops gaining after three or four of lite's 11 iterations; the refinement finishes the job).
        Lookups are trilinear when ``interpolate`` (the coarse grid's wide voxels need it), else nearest-voxel.
        The iterations run on the device (:mod:`.search`): the host only samples each iteration's points.
        """
        cfg = self.cfg
        fit, _, mass = pose_fit if pose_fit is not None else check.fitness(volume, pose, interpolate)
        patience = cfg.stop_patience if cfg.early_stop else iterations + 1
        params = SearchParams(cfg.max_advanced, cfg.lost_point_cost, cfg.drop_sigmas, scale,
                              cfg.min_search_size, cfg.stop_gain, patience)
        search = Search(self.buffers, volume, pose, np.full(6, init_size), fit, mass, check.points,
                        check.weights, params, interpolate)
        for k in range(iterations):
            n_particles = cfg.pst_sizes[k % len(cfg.pst_sizes)]
            rows = self.buffers.templates[n_particles][(k // len(cfg.pst_sizes)) % cfg.templates_per_size]
            with section("points"):
                points = frame_points.sample(cfg.pixel_strides[k % len(cfg.pixel_strides)], k)
                weights = point_weights(points[:, 2], self.point_filter)
            with section("score coarse grid" if interpolate else "score"):
                going = search.iterate(k, rows, points, weights)
            if not going:
                break  # the swarm stopped gaining: converged (or stuck)
            TAICHI_LOCK.handover()  # the mapping worker's next Taichi call may run here
        return search.result()
