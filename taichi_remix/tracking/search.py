"""The randomized search of a frame's pose, iterated on the run's device (the update rule of
:class:`.tracker.Tracker`, ROSEFusion's, RemixFusion appendix).

An iteration is three kinds of launch with nothing read back in between:
- ``_reference`` scores the current pose on the iteration's points (and records their paired values);
- ``_score_chunk`` scores a chunk of the template's particles (:mod:`.score`); a chunk launched once the
  advanced set is full does nothing;
- ``_advance``, one thread, takes the first ``max_advanced`` particles in template order that beat the
  current pose while seeing at least half its mass, moves the pose by their fitness-gain weighted mean
  step (or halves the search size when none did), sets the new search size, judges the new pose on the
  frame's fixed check points, keeps the best pose so far and decides convergence.

Everything the step reads and writes lives in one float64 state array on the run's device
(:func:`..backend.torch_device`), passed to the kernels as an ndarray; once the search has converged every
launch does nothing. On the CPU the host reads that array in place at no cost, so it stops launching
chunks once the set is full and iterations once the search converged; on a GPU one chunk is the whole
template and the state is read once, at the end.
"""


from dataclasses import dataclass

import numpy as np
import taichi as ti
import torch

from ..backend import torch_device
from ..volume.sparse import SparseVolume
from .score import (PAIRED, PLAIN, RECORD, kernel_points, penalised, perturbed_pose, quat_rotation,
                    score_particles, score_points)

CHUNK = 1024
"""Particles per scoring launch on the CPU (the host's test for a full advanced set runs between them)."""

# The state array: the current pose (R row-major, then t), its search size, the best pose on the check points
# and its size; then the scalars, then the search's parameters (written once).
POSE, SIZE, BEST_POSE, BEST_SIZE = 0, 12, 18, 30
(BEST_FIT, CHECK_MASS, REF, REF_MASS, TOTAL_MASS, FOUND, SCORED, CHOSEN, GAINED, DONE,
 ITERATIONS) = range(36, 47)
MAX_ADVANCED, LOST_COST, DROP_SIGMAS, SCALE, MIN_SIZE, STOP_GAIN, PATIENCE = range(47, 54)
STATE_LEN = 54


@dataclass(frozen=True)
class SearchParams:
    """The numbers of the update rule (``TrackingConfig``'s, with the stage's scale coefficient)."""

    max_advanced: int
    lost_cost: float
    drop_sigmas: float
    scale: float
    """``s_c``: the search size is ``scale * f_mean * s_hat + min_size``."""
    min_size: float
    stop_gain: float
    patience: int
    """Converged once this many iterations in a row gained less than ``stop_gain``."""


@ti.func
def _pose(state: ti.template(), at: ti.template(), dtype: ti.template()):
    R = ti.Matrix([[state[at + 3 * i + j] for j in range(3)] for i in range(3)], dtype)
    t = ti.Vector([state[at + 9 + i] for i in range(3)], dtype)
    return R, t


@ti.func
def _vector(state: ti.template(), at: ti.template(), dtype: ti.template()):
    return ti.Vector([state[at + d] for d in range(6)], dtype)


@ti.kernel
def _reference(vol: ti.template(), points: ti.types.ndarray(), state: ti.types.ndarray(),
               ref_values: ti.types.ndarray(), interpolate: ti.template(), weighted: ti.template(),
               mode: ti.template()):
    for _thread in range(1):  # one thread
        if state[DONE] == 0:
            R, t = _pose(state, POSE, ti.f32)
            n, wsum, total, seen, _ = score_points(vol, points, R, t, ref_values, interpolate, weighted,
                                                   False, mode, 0.0, 0.0, 0.0, 0.0, 0.0)
            state[REF] = total / wsum if n > 0 else ti.math.inf
            state[REF_MASS] = wsum
            state[TOTAL_MASS] = seen
            state[FOUND] = 0
            state[SCORED] = 1


@ti.kernel
def _score_chunk(vol: ti.template(), points: ti.types.ndarray(), rows: ti.types.ndarray(),
                 state: ti.types.ndarray(), ref_values: ti.types.ndarray(), scores: ti.types.ndarray(),
                 first: ti.i32, n: ti.i32, interpolate: ti.template(), weighted: ti.template(),
                 mode: ti.template()):
    count = 0
    if state[DONE] == 0 and state[FOUND] < state[MAX_ADVANCED]:
        count = n
        state[SCORED] = first + n
    R0, t0 = _pose(state, POSE, ti.f32)
    size = _vector(state, SIZE, ti.f32)
    ref = ti.cast(state[REF], ti.f32)
    n_ref = ti.cast(state[REF_MASS], ti.f32)
    limit = ref * (1 + 1e-5) + 1e-6  # rounding must not drop a tie-breaker
    total_mass = ti.cast(state[TOTAL_MASS], ti.f32)
    lost_cost = ti.cast(state[LOST_COST], ti.f32)
    drop_sigmas = ti.cast(state[DROP_SIGMAS], ti.f32)
    for j in range(count):  # one thread per particle, a serial loop over the points
        k = first + j
        R, t = perturbed_pose(rows, k, size, R0, t0)
        c, wsum, total, _, dropped = score_points(vol, points, R, t, ref_values, interpolate, weighted, True,
                                                  mode, limit, n_ref, total_mass, lost_cost, drop_sigmas)
        fit = ti.math.inf
        if c > 0 and not dropped:
            fit = penalised(total, wsum, n_ref, lost_cost)
        scores[k, 0] = fit
        scores[k, 1] = wsum
        if fit < ref and 2 * wsum >= n_ref:
            ti.atomic_add(state[FOUND], 1)


@ti.kernel
def _advance(vol: ti.template(), check: ti.types.ndarray(), rows: ti.types.ndarray(),
             state: ti.types.ndarray(), scores: ti.types.ndarray(), chosen: ti.types.ndarray(), k: ti.i32,
             interpolate: ti.template(), weighted: ti.template()):
    for _thread in range(1):  # one thread: the step is serial
        if state[DONE] == 0:
            ref, n_ref = state[REF], state[REF_MASS]
            wanted = ti.cast(state[MAX_ADVANCED], ti.i32)
            found = 0
            gain_sum = ti.cast(0.0, ti.f64)
            fit_sum = ti.cast(0.0, ti.f64)
            step = ti.Vector.zero(ti.f64, 6)
            for j in range(1, ti.cast(state[SCORED], ti.i32)):  # template order
                if found < wanted and scores[j, 0] < ref and 2 * scores[j, 1] >= n_ref:
                    chosen[found] = j
                    gain = ref - scores[j, 0]
                    gain_sum += gain
                    fit_sum += scores[j, 0]
                    step += gain * ti.Vector([rows[j, d] for d in range(6)], ti.f64)
                    found += 1
            state[CHOSEN] = found
            size = _vector(state, SIZE, ti.f64)
            if found == 0:  # nothing improved: search closer
                for d in ti.static(range(6)):
                    state[SIZE + d] = ti.max(size[d] * 0.5, state[MIN_SIZE])
            else:
                move = step / gain_sum * size
                R0, t0 = _pose(state, POSE, ti.f64)
                R = quat_rotation(ti.Vector([move[3], move[4], move[5]])) @ R0
                t = t0 + ti.Vector([move[0], move[1], move[2]])
                spread = ti.abs(move)
                spread /= ti.max(spread.norm(), 1e-12)
                for i in ti.static(range(3)):
                    state[POSE + 9 + i] = t[i]
                    for c in ti.static(range(3)):
                        state[POSE + 3 * i + c] = R[i, c]
                for d in ti.static(range(6)):
                    state[SIZE + d] = state[SCALE] * (fit_sum / found) * spread[d] + state[MIN_SIZE]
                n, wsum, total, _, _ = score_points(vol, check, ti.cast(R, ti.f32), ti.cast(t, ti.f32), check,
                                                    interpolate, weighted, False, PLAIN, 0.0, 0.0, 0.0, 0.0,
                                                    0.0)
                fit = ti.cast(ti.math.inf, ti.f64)
                if n > 0:
                    fit = penalised(total, wsum, ti.cast(state[CHECK_MASS], ti.f32),
                                    ti.cast(state[LOST_COST], ti.f32))
                if fit < state[BEST_FIT]:
                    if fit < (1.0 - state[STOP_GAIN]) * state[BEST_FIT]:
                        state[GAINED] = k
                    state[BEST_FIT] = fit
                    for i in ti.static(range(12)):
                        state[BEST_POSE + i] = state[POSE + i]
                    for d in ti.static(range(6)):
                        state[BEST_SIZE + d] = state[SIZE + d]
            if k - state[GAINED] >= state[PATIENCE]:
                state[DONE] = 1  # the swarm stopped gaining: converged (or stuck)
            state[ITERATIONS] = k + 1


class SearchBuffers:
    """A tracker's device-resident search inputs and outputs: its templates, the particles' scores and
    the advanced set's indices."""

    def __init__(self, templates: dict[int, list[np.ndarray]], max_advanced: int):
        self.device = torch_device()
        self.templates = {n: [torch.from_numpy(np.ascontiguousarray(t, np.float32)).to(self.device)
                              for t in ts] for n, ts in templates.items()}
        self.scores = torch.empty((max(templates), 2), dtype=torch.float32, device=self.device)
        """[particles, 2]: each scored particle's penalised fitness and mass."""
        self.chosen = torch.zeros(max(max_advanced, 1), dtype=torch.int32, device=self.device)
        """The last step's advanced set (row indices in template order; the state's CHOSEN of them)."""
        self.in_place = self.device.type == "cpu"
        """The host reads the state where the kernels wrote it, so it can skip launches that would do
        nothing."""
        self.chunk = CHUNK if self.in_place else max(templates)


class Search:
    """One randomized search from a pose, on the device, advanced an iteration at a time."""

    def __init__(self, buffers: SearchBuffers, volume: SparseVolume, pose: np.ndarray, size: np.ndarray,
                 fit: float, mass: float, check_points: np.ndarray, check_weights: np.ndarray | None,
                 params: SearchParams, interpolate: bool):
        """From ``pose`` with search ``size``, whose fitness and mass on the check points
        (``check_points`` [M, 3] with ``check_weights``) are ``fit`` and ``mass``; lookups are trilinear
        when ``interpolate``."""
        self.buffers, self.volume, self.params, self.interpolate = buffers, volume, params, interpolate
        self.weighted = check_weights is not None
        state = np.zeros(STATE_LEN, np.float64)
        pose = np.asarray(pose, np.float64)
        for at in (POSE, BEST_POSE):
            state[at:at + 9] = pose[:3, :3].ravel()
            state[at + 9:at + 12] = pose[:3, 3]
        state[SIZE:SIZE + 6] = state[BEST_SIZE:BEST_SIZE + 6] = size
        state[[BEST_FIT, CHECK_MASS, GAINED]] = fit, mass, -1
        state[[MAX_ADVANCED, LOST_COST, DROP_SIGMAS, SCALE, MIN_SIZE, STOP_GAIN, PATIENCE]] = (
            params.max_advanced, params.lost_cost, params.drop_sigmas, params.scale, params.min_size,
            params.stop_gain, params.patience)
        self.host = state
        self.state = self._to_device(state)
        self.check = self._to_device(kernel_points(check_points, check_weights))

    def _to_device(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.buffers.device, non_blocking=True)

    def iterate(self, k: int, rows: torch.Tensor, points_cam: np.ndarray, weights: np.ndarray | None) -> bool:
        """Iteration ``k`` with template ``rows`` (of :class:`SearchBuffers`) on the iteration's points;
        False once the search is known to have converged (on the CPU; on a GPU, never)."""
        b, p = self.buffers, self.params
        points = kernel_points(points_cam, weights)
        mode = PLAIN
        if p.drop_sigmas > 0:  # a fixed random order: every prefix of the points is a fair sample
            points = points[np.random.default_rng(len(points)).permutation(len(points))]
            mode = PAIRED
        points = self._to_device(points)
        ref_values = torch.empty(len(points) if mode == PAIRED else 1, dtype=torch.float32, device=b.device)
        _reference(self.volume, points, self.state, ref_values, self.interpolate, self.weighted,
                   RECORD if mode == PAIRED else PLAIN)
        for first in range(1, len(rows), b.chunk):
            _score_chunk(self.volume, points, rows, self.state, ref_values, b.scores, first,
                         min(b.chunk, len(rows) - first), self.interpolate, self.weighted, mode)
            if b.in_place and self.host[FOUND] >= p.max_advanced:
                break
        _advance(self.volume, self.check, rows, self.state, b.scores, b.chosen, k, self.interpolate,
                 self.weighted)
        return not (b.in_place and self.host[DONE])

    def read(self) -> np.ndarray:
        """The state on the host (a transfer on a GPU)."""
        return self.host if self.buffers.in_place else self.state.cpu().numpy()

    def result(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The pose that fits the check points best, its search size and the iterations run."""
        state = self.read()
        return _pose_matrix(state, BEST_POSE), state[BEST_SIZE:BEST_SIZE + 6].copy(), int(state[ITERATIONS])


def _pose_matrix(state: np.ndarray, at: int) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = state[at:at + 9].reshape(3, 3)
    pose[:3, 3] = state[at + 9:at + 12]
    return pose


@dataclass(frozen=True)
class Step:
    """What one iteration of the search did (:func:`search_step`)."""

    ref: float
    """The current pose's fitness on the iteration's points."""
    chosen: np.ndarray
    """The advanced set: row indices in template order."""
    fitness: np.ndarray
    """Their lost-point penalised fitness."""
    pose: np.ndarray
    """The pose after the step."""
    size: np.ndarray
    """The search size after the step."""


def search_step(volume: SparseVolume, points_cam: np.ndarray, pose: np.ndarray, rows: np.ndarray,
                search_size: np.ndarray, params: SearchParams, interpolate: bool = False,
                weights: np.ndarray | None = None) -> Step:
    """One iteration of the search from ``pose`` with template ``rows`` [N, 6] (row 0 = 0) scaled by
    ``search_size`` on the camera-frame ``points_cam`` [M, 3] (also its check points), as the tracker runs
    it."""
    buffers = SearchBuffers({len(rows): [rows]}, params.max_advanced)
    fit, _, mass = score_particles(volume, points_cam, pose, np.zeros((1, 6), np.float32), np.zeros(6),
                                   interpolate, weights)
    search = Search(buffers, volume, pose, np.asarray(search_size, np.float64), float(fit[0]), float(mass[0]),
                    points_cam, weights, params, interpolate)
    search.iterate(0, buffers.templates[len(rows)][0], points_cam, weights)
    state = search.read()
    chosen = buffers.chosen.cpu().numpy()[:int(state[CHOSEN])].astype(np.int64)
    return Step(float(state[REF]), chosen, buffers.scores.cpu().numpy()[chosen, 0],
                _pose_matrix(state, POSE), state[SIZE:SIZE + 6].copy())
