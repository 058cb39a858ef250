"""The Python API: ``import taichi_remix as tr; tr.Reconstruction(tr.load_config(...)).run(tr.open_sequence(...))``."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from small_runs import SMALL_MAPPING, SMALL_SEARCH

import taichi_remix as tr
from taichi_remix.errors import UserError
from taichi_remix.synth import generate, rebuild_scene

FRAMES = 8
SMALL = [item for item in SMALL_SEARCH if item != "--set"]  # the same overrides as key=value items


@pytest.fixture(scope="module")
def seq_path(tmp_path_factory):
    return generate(tmp_path_factory.mktemp("api") / "seq", frames=FRAMES, width=64, height=48)


def small_config(**extra):
    return tr.load_config("lite", "synthetic_exact", [*SMALL, "residual.enabled=false",
                                                      *(f"{k.replace('__', '.')}={v}" for k, v in extra.items())])


def test_importing_the_package_loads_neither_taichi_nor_torch():
    code = ("import sys, taichi_remix as tr; tr.PoseSource; "
            "assert not {'taichi', 'torch'} & set(sys.modules), sorted({'taichi', 'torch'} & set(sys.modules))")
    subprocess.run([sys.executable, "-c", code], check=True)
    with pytest.raises(AttributeError, match="no attribute 'track'"):
        tr.track  # noqa: B018


def test_a_tracked_run_returns_its_trajectory_health_timings_and_meshes(seq_path, taichi_release_backend):
    seq = tr.open_sequence(seq_path)
    result = tr.Reconstruction(small_config()).run(seq)
    truth = np.array([r.gt_pose for r in seq.records])
    assert result.finished and len(result.poses) == len(result.tracking) == FRAMES and result.flagged == []
    np.testing.assert_array_equal(result.timestamps, seq.timestamps)
    assert tr.ate(result.timestamps, result.poses, seq.timestamps, truth).rmse < 0.01
    assert result.wall_s > 0 and 0 < result.tracking_s <= result.wall_s and result.mapping_s == 0
    assert result.reconstruction.mesh_source == "fine" and result.frames_per_s > 0
    mesh = result.mesh
    assert mesh is result.mesh and len(mesh.faces) > 1000 and mesh.normals is not None  # extracted once
    error = np.abs(rebuild_scene(seq_path).sdf(mesh.vertices))
    assert np.median(error) < 0.004 and error.mean() < 0.008  # measured 2.6 and 5.2 mm (2 cm voxels, 64x48)
    assert len(result.coarse_mesh.faces) > 0


@pytest.mark.slow
def test_fifty_reconstructions_are_created_and_freed_in_one_process(seq_path, taichi_release_backend):
    """Taichi cannot free sparse fields: a process died on its fourth reconstruction until a collected
    volume's fields went to the next volume of the same layout (taichi_remix/volume/storage.py); a
    dropped reconstruction needs no ``gc.collect()`` from its user."""
    seq = tr.open_sequence(seq_path, max_frames=2)
    frames = [seq[i] for i in range(len(seq))]
    cfg = small_config()
    fields, poses = set(), []
    for _ in range(50):
        rec = tr.Reconstruction(cfg)
        for frame in frames:
            rec.process(frame)
        fields.add(id(rec.frontend.fusion.coarse.volume.fields))
        poses.append(rec.poses)
        del rec
    assert len(fields) <= 2  # the first reconstruction's fields, reused by each one after
    np.testing.assert_allclose(poses[-1], poses[0], atol=1e-6)  # reused fields start clear: the same run


def test_given_poses_are_fused_at_and_a_frame_without_one_is_not(seq_path, taichi_release_backend):
    seq = tr.open_sequence(seq_path)
    given = np.array([r.gt_pose for r in seq.records])
    given[0, :3, 3] += 0.5  # a pose no tracker would find: the run must use it as given
    given[3] = np.nan  # no pose for frame 3
    result = tr.Reconstruction(small_config(), poses=given).run(seq)
    assert result.flagged == [3] and not result.tracking[3].ok
    keep = [i for i in range(FRAMES) if i != 3]
    np.testing.assert_allclose(result.frontend_poses[keep], given[keep])
    stopped = tr.Reconstruction(small_config(), poses="gt").run(seq, should_stop=lambda: True)
    assert not stopped.finished and len(stopped.poses) == 1


@pytest.mark.parametrize("value, words", [("odometry", "unknown pose source 'odometry'"),
                                          (np.eye(4), "must be an [N, 4, 4] array, got shape (4, 4)")])
def test_a_bad_pose_source_is_a_one_line_error(value, words):
    with pytest.raises(UserError) as err:
        tr.PoseSource.of(value)
    assert words in str(err.value)
    with pytest.raises(UserError, match="given poses need the poses"):
        tr.PoseSource("given")


def test_a_pose_source_the_sequence_cannot_serve_is_refused_before_any_frame(seq_path, tmp_path):
    import shutil

    bare = Path(shutil.copytree(seq_path, tmp_path / "bare"))
    (bare / "groundtruth.txt").unlink()
    with pytest.raises(UserError, match="--poses gt needs ground-truth poses") as err:
        tr.PoseSource.of("gt").check(tr.open_sequence(bare))
    assert str(err.value).startswith(str(bare))
    seq = tr.open_sequence(seq_path)
    tr.PoseSource.of("gt").check(seq)
    tr.PoseSource.of(np.stack([np.eye(4)] * 2 + [np.full((4, 4), np.nan)] * (FRAMES - 2))).check(seq)
    with pytest.raises(UserError, match=f"hold no finite pose for any of the sequence's {FRAMES} frames"):
        tr.PoseSource.of(np.full((FRAMES, 4, 4), np.nan)).check(seq)


def test_the_readme_api_example_runs_as_written(tmp_path, monkeypatch, taichi_release_backend):
    """The README's Python API block, verbatim, on a small sequence at its path; only the config it loads
    is shrunk (the tests' few small swarm templates and mapping steps)."""
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = re.search(r"## Python API\n.*?```python\n(.*?)```", readme, re.S).group(1)
    generate(tmp_path / "runs" / "demo-seq", frames=FRAMES, width=64, height=48)
    load_config = tr.load_config
    small = [item for item in SMALL_MAPPING if item != "--set"]
    monkeypatch.setattr(tr, "load_config", lambda preset, *a: load_config(preset, "synthetic_exact", [*SMALL, *small]))
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    rows = [line for line in (tmp_path / "traj.txt").read_text().splitlines() if not line.startswith("#")]
    assert len(rows) == FRAMES
    for name in ("mesh.ply", "mesh_coarse.ply"):
        assert len(trimesh.load(tmp_path / name).faces) > 100, name
