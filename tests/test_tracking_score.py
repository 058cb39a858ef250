"""The particle scoring kernel against a NumPy reference built on the nearest-voxel query."""

import numpy as np
import pytest
import torch

from scenes import SMALL, colour_image, plane_depth, sphere_depth
from taichi_remix.geometry import backproject, make_pose, quat_to_matrix, se3_exp
from taichi_remix.tracking.pst import build_template

pytestmark = pytest.mark.usefixtures("taichi_backend")

TRUE_POSE = se3_exp(np.array([0.02, -0.01, 0.0, 0.01, 0.02, 0.0]))


def particle_poses(pose, rows, search_size):
    """Camera-to-world poses [N, 4, 4] of template ``rows`` [N, 6] scaled by ``search_size`` [6], in NumPy:
    the translation added, the unit quaternion with the rotation part as vector part left-multiplied."""
    step = np.asarray(rows, np.float64) * np.asarray(search_size, np.float64)
    qv = step[:, 3:]
    w = np.sqrt(np.clip(1.0 - np.sum(qv * qv, axis=1, keepdims=True), 0.0, None))
    R = quat_to_matrix(np.concatenate([qv, w], axis=1)) @ pose[:3, :3]
    return make_pose(R, pose[:3, 3] + step[:, :3])


def penalise_lost_points(fitness, mass, n_ref, lost_cost):
    """The lost-point penalised fitness (``score.penalised``) in NumPy: the mass a particle sees less than
    ``n_ref`` counts as that mass of points at |TSDF| = 1, times ``lost_cost``."""
    mass = np.asarray(mass, np.float64)
    lost = lost_cost * np.maximum(n_ref - mass, 0)
    with np.errstate(invalid="ignore"):
        penalised = (fitness * mass + lost) / np.maximum(mass + lost, 1e-12)
        return np.where(mass > 0, penalised, np.inf).astype(np.float32)


def step_of(volume, points, pose, rows, size, max_advanced, lost_cost=1.0, weights=None, drop_sigmas=0.0):
    """One iteration of the device search (scale 1, no size floor)."""
    from taichi_remix.tracking.search import SearchParams, search_step

    params = SearchParams(max_advanced, lost_cost, drop_sigmas, scale=1.0, min_size=0.0, stop_gain=0.0,
                          patience=1)
    return search_step(volume, points, pose, rows, size, params, weights=weights)


def scene_depth(pose):
    depth = sphere_depth(SMALL, pose, [0.0, 0.0, 1.0], 0.25)
    depth[depth == 0] = plane_depth(SMALL, pose, [0, 0, 1], 1.5)[depth == 0]
    return depth


@pytest.fixture()
def volume():
    from taichi_remix.volume.sparse import SparseVolume

    vol = SparseVolume(0.01, 0.03, 40.0, extent=(20.0, 20.0, 20.0), with_color=False)
    for k in range(3):
        pose = se3_exp(np.array([0.01 * k, 0.0, 0.0, 0.0, 0.01 * k, 0.0]))
        vol.integrate(scene_depth(pose), colour_image(SMALL), SMALL, pose)
    return vol


def test_scores_match_numpy_reference(volume):
    from taichi_remix.tracking.score import score_particles
    from taichi_remix.volume.query import nearest

    points = backproject(scene_depth(TRUE_POSE), SMALL)[::7]
    rows = build_template(64, 0)
    size = np.array([0.02, 0.02, 0.02, 0.01, 0.01, 0.01])
    fitness, counts, _ = score_particles(volume, points, TRUE_POSE, rows, size)
    for k, T in enumerate(particle_poses(TRUE_POSE, rows, size)):
        world = torch.tensor(points @ T[:3, :3].T + T[:3, 3], dtype=torch.float32)
        tsdf, valid = nearest(volume, world)
        assert counts[k] == int(valid.sum())
        assert fitness[k] == pytest.approx(float(tsdf[valid].abs().mean()), abs=1e-5)
    # The true pose (row 0) is among the best fits, and fitness grows with the size of the perturbation.
    assert fitness[0] < 0.1 and fitness[0] <= np.percentile(fitness, 5)
    means = [float(np.mean(score_particles(volume, points, TRUE_POSE, rows, size * f)[0])) for f in (0.5, 1, 2)]
    assert fitness[0] < means[0] < means[1] < means[2]


def test_a_particle_that_sees_nothing_never_wins(volume):
    from taichi_remix.tracking.score import score_particles

    points = backproject(scene_depth(TRUE_POSE), SMALL)[::7]
    far_away = np.array([[0, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0, 0]], np.float32)
    fitness, counts, _ = score_particles(volume, points, TRUE_POSE, far_away, np.array([100.0, 0, 0, 0, 0, 0]))
    assert counts[1] == 0 and np.isinf(fitness[1]) and counts[0] > 0


def test_particle_poses_compose_translation_and_left_rotation():
    row = np.array([[1.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    size = np.array([0.1, 0, 0, 0, 0, np.sin(0.05)])
    T = particle_poses(TRUE_POSE, row, size)[0]
    np.testing.assert_allclose(T[:3, 3], TRUE_POSE[:3, 3] + [0.1, 0, 0])
    dR = quat_to_matrix(np.array([0, 0, np.sin(0.05), np.cos(0.05)]))
    np.testing.assert_allclose(T[:3, :3], dR @ TRUE_POSE[:3, :3], atol=1e-12)


@pytest.mark.parametrize("scale,max_advanced,weighted", [(1.0, 200, False), (0.3, 200, False), (0.3, 5, False),
                                                         (3.0, 1000, False), (1.0, 200, True), (3.0, 1000, True)])
def test_advanced_set_matches_scoring_every_particle(volume, scale, max_advanced, weighted):
    from taichi_remix.tracking.score import score_particles
    from taichi_remix.tracking.search import CHUNK

    points = backproject(scene_depth(TRUE_POSE), SMALL)[::3]
    weights = None
    if weighted:  # near points count more, as with noise weights
        weights = (1.0 / points[:, 2] ** 2).astype(np.float32)
        weights /= weights.mean()
    rows = build_template(3 * CHUNK, 0)  # several chunks, so the stop after max_advanced is exercised
    size = scale * np.array([0.01, 0.01, 0.01, 0.005, 0.005, 0.005])
    start = TRUE_POSE @ se3_exp(np.array([0.004, 0.0, -0.003, 0.0, 0.002, 0.0]))
    fitness, counts, mass = score_particles(volume, points, start, rows, size, weights=weights)
    if not weighted:
        np.testing.assert_array_equal(mass, counts)
    penalised = penalise_lost_points(fitness, mass, mass[0], 0.7)
    expected = np.flatnonzero((penalised < penalised[0]) & (2 * mass >= mass[0]))[:max_advanced]
    step = step_of(volume, points, start, rows, size, max_advanced, 0.7, weights=weights)
    ref, idx, fit = step.ref, step.chosen, step.fitness
    assert len(expected) > 0, "the case must have improving particles"
    assert ref == pytest.approx(float(fitness[0]), rel=1e-6)
    np.testing.assert_array_equal(idx, expected)
    np.testing.assert_allclose(fit, penalised[expected], rtol=1e-5)


@pytest.mark.parametrize("scale,weighted", [(1.0, False), (0.3, False), (3.0, False), (1.0, True), (3.0, True)])
def test_the_paired_drop_keeps_the_step_of_the_exact_advanced_set(volume, scale, weighted):
    from taichi_remix.tracking.score import score_particles
    from taichi_remix.tracking.search import CHUNK

    points = backproject(scene_depth(TRUE_POSE), SMALL)[::3]
    weights = None
    if weighted:
        weights = (1.0 / points[:, 2] ** 2).astype(np.float32)
        weights /= weights.mean()
    rows = build_template(3 * CHUNK, 0)
    size = scale * np.array([0.01, 0.01, 0.01, 0.005, 0.005, 0.005])
    start = TRUE_POSE @ se3_exp(np.array([0.004, 0.0, -0.003, 0.0, 0.002, 0.0]))
    fitness, _, mass = score_particles(volume, points, start, rows, size, weights=weights)
    penalised = penalise_lost_points(fitness, mass, mass[0], 1.0)
    expected = np.flatnonzero((penalised < penalised[0]) & (2 * mass >= mass[0]))
    step = step_of(volume, points, start, rows, size, len(rows), 1.0, weights=weights, drop_sigmas=3.0)
    ref, idx, fit = step.ref, step.chosen, step.fitness
    assert len(expected) > 0, "the case must have improving particles"
    assert ref == pytest.approx(float(fitness[0]), rel=1e-6)
    assert set(idx) <= set(expected)  # nothing worse than the current pose gets in
    np.testing.assert_allclose(fit, penalised[idx], rtol=1e-4)  # a kept particle is scored to its last point

    def step(chosen):
        gain = penalised[0] - penalised[chosen]
        return (gain[:, None] * rows[chosen]).sum(axis=0) / gain.sum() * size

    gains = penalised[0] - penalised[expected]
    missed = np.setdiff1d(expected, idx)
    assert gains[np.isin(expected, missed)].sum() <= 0.05 * gains.sum()  # only near-ties are dropped
    exact, paired = step(expected), step(idx)
    assert np.linalg.norm(paired - exact) <= 0.05 * np.linalg.norm(exact)


def test_when_the_current_pose_sees_nothing_any_particle_that_sees_something_advances(volume):
    points = backproject(scene_depth(TRUE_POSE), SMALL)[::7]
    rows = np.array([[0, 0, 0, 0, 0, 0], [-1.0, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0, 0]], np.float32)
    away = TRUE_POSE.copy()
    away[0, 3] += 5.0  # the current pose looks past the volume; row 1 brings it back
    step = step_of(volume, points, away, rows, np.array([5.0, 0, 0, 0, 0, 0]), 200)
    ref, idx, fit = step.ref, step.chosen, step.fitness
    assert np.isinf(ref) and list(idx) == [1] and fit[0] < 0.2


@pytest.mark.parametrize("weighted", [False, True])
def test_the_step_moves_by_the_gain_weighted_mean_step_and_sets_the_search_size(volume, weighted):
    from taichi_remix.tracking.score import score_particles
    from taichi_remix.tracking.search import SearchParams, search_step

    points = backproject(scene_depth(TRUE_POSE), SMALL)[::5]
    weights = None
    if weighted:
        weights = (1.0 / points[:, 2] ** 2).astype(np.float32)
        weights /= weights.mean()
    rows = build_template(512, 1)
    size = np.array([0.01, 0.01, 0.01, 0.005, 0.005, 0.005])
    start = TRUE_POSE @ se3_exp(np.array([0.004, 0.0, -0.003, 0.0, 0.002, 0.0]))
    fitness, _, mass = score_particles(volume, points, start, rows, size, weights=weights)
    penalised = penalise_lost_points(fitness, mass, mass[0], 1.0)
    chosen = np.flatnonzero((penalised < penalised[0]) & (2 * mass >= mass[0]))[:50]
    assert len(chosen) > 1, "the case must have improving particles"
    params = SearchParams(50, 1.0, 0.0, scale=0.5, min_size=0.001, stop_gain=0.01, patience=2)
    step = search_step(volume, points, start, rows, size, params, weights=weights)
    np.testing.assert_array_equal(step.chosen, chosen)
    gain = (fitness[0] - penalised[chosen]).astype(np.float64)
    mean_row = (gain[:, None] * rows[chosen]).sum(axis=0) / gain.sum()
    np.testing.assert_allclose(step.pose, particle_poses(start, mean_row[None], size)[0], atol=2e-6)
    moved = np.abs(mean_row * size)
    expected_size = 0.5 * float(np.mean(penalised[chosen])) * moved / np.linalg.norm(moved) + 0.001
    np.testing.assert_allclose(step.size, expected_size, rtol=1e-4)
    # At the truth, particles half a metre away: none improves, the pose stays and the search size halves.
    away = np.array([[0, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0, 0], [0, -1.0, 0, 0, 0, 0]], np.float32)
    still = search_step(volume, points, TRUE_POSE, away, np.full(6, 0.5), params, weights=weights)
    assert len(still.chosen) == 0
    np.testing.assert_allclose(still.pose, TRUE_POSE, atol=1e-12)
    np.testing.assert_allclose(still.size, np.full(6, 0.25))
