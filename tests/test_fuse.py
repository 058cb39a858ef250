"""``taichi-remix fuse --poses gt`` end to end: the run folder and the surface against the truth."""

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from mesh_files import check_mesh_file
from taichi_remix.cli.main import cli
from taichi_remix.config_files import load_config
from taichi_remix.eval.mesh_metrics import mesh_metrics, surface_samples
from taichi_remix.synth import generate, rebuild_scene

VOXEL = 0.02


@pytest.fixture(scope="module")
def fused(tmp_path_factory, taichi_backend):
    seq = generate(tmp_path_factory.mktemp("seq") / "room", frames=20, width=160, height=120)
    run = tmp_path_factory.mktemp("run") / "out"
    result = CliRunner().invoke(cli, ["--arch", "cpu", "fuse", str(seq), "--poses", "gt", "--out", str(run),
                                      "--residual", "off", "--set", f"moving_volume.voxel_size={VOXEL}"], catch_exceptions=False)
    assert result.exit_code == 0, result.output + result.stderr
    return seq, run, result


def surface_errors(seq, mesh_path, spacing):
    """(accuracy: |analytic SDF| of mesh samples, completion: seen truth -> mesh samples), in metres.

    Completion uses samples twice as dense, so that their spacing adds under ``spacing / 4`` to it.
    """
    mesh = trimesh.load(mesh_path, process=False)
    accuracy = float(np.abs(rebuild_scene(seq).sdf(surface_samples(mesh, spacing))).mean())
    truth = surface_samples(trimesh.load(seq / "gt_points.ply"), 0.01)
    return accuracy, mesh_metrics(surface_samples(mesh, spacing / 2, seed=1), truth)


def test_run_folder_holds_meshes_config_and_timings(fused):
    seq, run, result = fused
    for name in ("mesh.ply", "mesh_coarse.ply", "config.yaml", "timings.csv"):
        assert (run / name).is_file(), name
    cfg = load_config(config=run / "config.yaml")
    assert cfg.moving_volume.voxel_size == VOXEL
    # --arch cpu with neither --preset nor --config: the lite preset beneath the sequence's config (exact
    # renders: the synthetic config without a sensor noise model)
    assert cfg.sensor.depth_sigma == (0.0, 0.0, 0.0)
    assert cfg == load_config(preset="lite", config="synthetic_exact",
                              overrides=[f"moving_volume.voxel_size={VOXEL}", "residual.enabled=false"])
    assert len((run / "timings.csv").read_text().splitlines()) == 21
    assert "fused 20 frames" in result.stdout
    mesh = trimesh.load(run / "mesh.ply", process=False)
    assert len(mesh.faces) > 10_000 and mesh.visual.vertex_colors[:, :3].std() > 10
    for name in ("mesh.ply", "mesh_coarse.ply"):
        check_mesh_file(run / name)


def test_fine_mesh_is_within_a_fraction_of_a_voxel_of_the_truth(fused):
    seq, run, _ = fused
    accuracy, completion = surface_errors(seq, run / "mesh.ply", 0.008)
    print(f"fine mesh at {VOXEL * 100:.0f} cm: accuracy {accuracy * 1e3:.2f} mm, "
          f"completion {completion.completion * 1e3:.2f} mm, ratio@5cm {completion.completion_ratio_5cm:.3f}")
    assert accuracy < 1.5 * VOXEL and completion.completion < 1.5 * VOXEL  # the bound
    assert accuracy < 0.2 * VOXEL and completion.completion < 0.25 * VOXEL  # what the method achieves
    assert completion.completion_ratio_5cm > 0.99


def test_coarse_mesh_is_within_its_voxel_of_the_truth(fused):
    seq, run, _ = fused
    coarse_voxel = load_config(config=run / "config.yaml").coarse.voxel_size
    accuracy, completion = surface_errors(seq, run / "mesh_coarse.ply", 0.02)
    print(f"coarse mesh at {coarse_voxel * 100:.0f} cm: accuracy {accuracy * 1e3:.1f} mm, "
          f"completion {completion.completion * 1e3:.1f} mm")
    assert accuracy < 1.5 * coarse_voxel and completion.completion < 1.5 * coarse_voxel


def test_fuse_without_ground_truth_is_a_one_line_error(tmp_path, shared_data):
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(shared_data / "3dmatch_seq01_nvblox", seq)
    for pose in seq.glob("seq-01/*.pose.txt"):
        pose.unlink()
    result = CliRunner().invoke(cli, ["fuse", str(seq), "--poses", "gt", "--out", str(tmp_path / "run")])
    assert result.exit_code == 2
    assert result.stderr.strip().splitlines() == [
        f"taichi-remix: error: {seq}: --poses gt needs ground-truth poses, and this sequence has none"]
