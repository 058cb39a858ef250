"""Particle swarm templates: shape, the identity row, even coverage of the ball, determinism, caching."""

import numpy as np
import pytest

from taichi_remix.tracking.pst import build_template, load_template, templates, uniform_ball


def nearest_distances(a, b):
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    return d.min(axis=1)


def test_template_rows_lie_in_the_unit_ball_with_identity_first():
    t = build_template(256, 0)
    assert t.shape == (256, 6) and t.dtype == np.float32
    np.testing.assert_array_equal(t[0], 0.0)
    assert np.linalg.norm(t, axis=1).max() <= 1.0 + 1e-6
    assert len(np.unique(t, axis=0)) == 256


def test_template_spreads_rows_evenly_unlike_random_points():
    probes = uniform_ball(2000, np.random.default_rng(5))
    t = build_template(256, 0)
    random = uniform_ball(256, np.random.default_rng(6))

    def spacing(points):
        d = np.sqrt(((points[:, None] - points[None]) ** 2).sum(-1))
        return np.sort(d, axis=1)[:, 1]

    # No clusters: every row is about as far from its neighbour as the median row (random sets clump).
    assert spacing(t).min() > 0.9 * np.median(spacing(t))
    assert spacing(t).min() > 2.0 * spacing(random).min()
    # And no larger holes than a random set leaves.
    assert nearest_distances(probes, t).max() < nearest_distances(probes, random).max()


def test_templates_are_deterministic_and_differ_by_index():
    np.testing.assert_array_equal(build_template(64, 1), build_template(64, 1))
    assert not np.allclose(build_template(64, 1), build_template(64, 2))


def test_templates_are_cached_on_disk(tmp_path):
    first = load_template(128, 0, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npy"))
    assert len(files) == 1
    np.testing.assert_array_equal(np.load(files[0]), first)
    files[0].write_bytes(b"damaged")  # a damaged entry is rebuilt
    np.testing.assert_array_equal(load_template(128, 0, cache_dir=tmp_path), first)
    schedule = templates((32, 16), per_size=2, cache_dir=tmp_path)
    assert [len(v) for v in schedule.values()] == [2, 2] and schedule[32][0].shape == (32, 6)


def test_empty_template_is_rejected():
    with pytest.raises(ValueError):
        build_template(0, 0)
