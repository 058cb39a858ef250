"""The randomized search of a frame's pose, iterated on the run's device (the update rule of
:class:`.tracker.Tracker`, ROSEFusion's, RemixFusion appendix).

An iteration is three tasks with nothing read back in between:
- the reference scores the current pose on the iteration's points (and records their paired values);
- the particles of the template are scored (:mod:`.score`), one thread each;
- the step, one thread, takes the first ``max_advanced`` particles in template order that beat the
  current pose while seeing at least half its mass, moves the pose by their fitness-gain weighted mean
  step (or halves the search size when none did), sets the new search size, judges the new pose on the
  frame's fixed check points, keeps the best pose so far and decides convergence.

Everything they read and write lives in one float64 state array on the run's device
(:func:`..backend.torch_device`), passed to the kernels as an ndarray; once the search has converged every
task does nothing. On a GPU an iteration is one launch (``_iteration``) and the state is read once, at the
end. On the CPU the host reads that array in place at no cost, so each task is a launch of its own, the
particles in chunks of ``CHUNK``: the host stops launching chunks once the advanced set is full (scoring
the whole 10240-particle template instead took the apartment's scoring from 34-38 to 46-51 ms a frame)
and iterations once the search converged."""


from dataclasses import dataclass

import numpy as np
import taichi as ti
import torch

from ..backend import torch_device
from ..geometry import make_pose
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


@ti.func
def _reference_task(vol: ti.template(), points: ti.template(), state: ti.template(),
                    ref_values: ti.template(), interpolate: ti.template(), weighted: ti.template(),
                    mode: ti.template()):
    """The current pose on the iteration's points (one thread); their paired values recorded for ``mode``."""
    if state[DONE] == 0:
        R, t = _pose(state, POSE, ti.f32)
        n, wsum, total, seen, _ = score_points(vol, points, R, t, ref_values, interpolate, weighted, False,
                                               ti.static(RECORD if mode == PAIRED else PLAIN), 0.0, 0.0, 0.0,
                                               0.0, 0.0)
        state[REF] = total / wsum if n > 0 else ti.math.inf
        state[REF_MASS] = wsum
        state[TOTAL_MASS] = seen
        state[FOUND] = 0
        state[SCORED] = 1


@ti.func
def _particles_to_score(state: ti.template(), first, n):
    """``n`` (the particles from ``first`` on) while the search runs and its advanced set is not full,
    else 0."""
    count = 0
    if state[DONE] == 0 and state[FOUND] < state[MAX_ADVANCED]:
        count = n
        state[SCORED] = first + n
    return count


@ti.func
def _particle_task(vol: ti.template(), points: ti.template(), rows: ti.template(), state: ti.template(),
                   ref_values: ti.template(), scores: ti.template(), k, interpolate: ti.template(),
                   weighted: ti.template(), mode: ti.template()):
    """Particle ``k``'s penalised fitness and mass into ``scores``; the advanced set's count grows when it
    beats the current pose while seeing at least half its mass."""
    R0, t0 = _pose(state, POSE, ti.f32)
    ref = ti.cast(state[REF], ti.f32)
    n_ref = ti.cast(state[REF_MASS], ti.f32)
    limit = ref * (1 + 1e-5) + 1e-6  # rounding must not drop a tie-breaker
    lost_cost = ti.cast(state[LOST_COST], ti.f32)
    R, t = perturbed_pose(rows, k, _vector(state, SIZE, ti.f32), R0, t0)
    c, wsum, total, _, dropped = score_points(vol, points, R, t, ref_values, interpolate, weighted, True,
                                              mode, limit, n_ref, ti.cast(state[TOTAL_MASS], ti.f32),
                                              lost_cost, ti.cast(state[DROP_SIGMAS], ti.f32))
    fit = ti.math.inf
    if c > 0 and not dropped:
        fit = penalised(total, wsum, n_ref, lost_cost)
    scores[k, 0] = fit
    scores[k, 1] = wsum
    if fit < ref and 2 * wsum >= n_ref:
        ti.atomic_add(state[FOUND], 1)


@ti.func
def _advance_task(vol: ti.template(), check: ti.template(), rows: ti.template(), state: ti.template(),
                  scores: ti.template(), chosen: ti.template(), k, interpolate: ti.template(),
                  weighted: ti.template()):
    """The step of iteration ``k`` (one thread): the advanced set, the move, the new search size, the check
    points' verdict on the new pose, the best pose so far and convergence."""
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


@ti.kernel
def _reference(vol: ti.template(), points: ti.types.ndarray(), state: ti.types.ndarray(),
               ref_values: ti.types.ndarray(), interpolate: ti.template(), weighted: ti.template(),
               mode: ti.template()):
    for _thread in range(1):
        _reference_task(vol, points, state, ref_values, interpolate, weighted, mode)


@ti.kernel
def _score_chunk(vol: ti.template(), points: ti.types.ndarray(), rows: ti.types.ndarray(),
                 state: ti.types.ndarray(), ref_values: ti.types.ndarray(), scores: ti.types.ndarray(),
                 first: ti.i32, n: ti.i32, interpolate: ti.template(), weighted: ti.template(),
                 mode: ti.template()):
    count = _particles_to_score(state, first, n)
    for j in range(count):  # one thread per particle, a serial loop over the points
        _particle_task(vol, points, rows, state, ref_values, scores, first + j, interpolate, weighted, mode)


@ti.kernel
def _advance(vol: ti.template(), check: ti.types.ndarray(), rows: ti.types.ndarray(),
             state: ti.types.ndarray(), scores: ti.types.ndarray(), chosen: ti.types.ndarray(), k: ti.i32,
             interpolate: ti.template(), weighted: ti.template()):
    for _thread in range(1):
        _advance_task(vol, check, rows, state, scores, chosen, k, interpolate, weighted)


@ti.kernel
def _iteration(vol: ti.template(), points: ti.types.ndarray(), rows: ti.types.ndarray(),
               state: ti.types.ndarray(), ref_values: ti.types.ndarray(), scores: ti.types.ndarray(),
               chosen: ti.types.ndarray(), check: ti.types.ndarray(), k: ti.i32, interpolate: ti.template(),
               weighted: ti.template(), mode: ti.template()):
    """A whole iteration in one launch (the GPU's schedule): its loops run in order."""
    for _thread in range(1):
        _reference_task(vol, points, state, ref_values, interpolate, weighted, mode)
    count = _particles_to_score(state, 1, rows.shape[0] - 1)
    for j in range(count):
        _particle_task(vol, points, rows, state, ref_values, scores, 1 + j, interpolate, weighted, mode)
    for _thread in range(1):
        _advance_task(vol, check, rows, state, scores, chosen, k, interpolate, weighted)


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
        nothing (the CPU's schedule; else an iteration is one launch)."""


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
        if not b.in_place:
            _iteration(self.volume, points, rows, self.state, ref_values, b.scores, b.chosen, self.check, k,
                       self.interpolate, self.weighted, mode)
            return True
        _reference(self.volume, points, self.state, ref_values, self.interpolate, self.weighted, mode)
        for first in range(1, len(rows), CHUNK):
            _score_chunk(self.volume, points, rows, self.state, ref_values, b.scores, first,
                         min(CHUNK, len(rows) - first), self.interpolate, self.weighted, mode)
            if self.host[FOUND] >= p.max_advanced:
                break
        _advance(self.volume, self.check, rows, self.state, b.scores, b.chosen, k, self.interpolate,
                 self.weighted)
        return not self.host[DONE]

    def read(self) -> np.ndarray:
        """The state on the host (a transfer on a GPU)."""
        return self.host if self.buffers.in_place else self.state.cpu().numpy()

    def result(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The pose that fits the check points best, its search size and the iterations run."""
        state = self.read()
        return _pose_matrix(state, BEST_POSE), state[BEST_SIZE:BEST_SIZE + 6].copy(), int(state[ITERATIONS])


def _pose_matrix(state: np.ndarray, at: int) -> np.ndarray:
    return make_pose(state[at:at + 9].reshape(3, 3), state[at + 9:at + 12])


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
