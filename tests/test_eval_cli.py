"""``taichi-remix fuse`` writes the whole run folder and evaluates it; ``taichi-remix eval`` recomputes the
same figures from the folder; the ATE agrees with evo on the same files."""

import json

from click.testing import CliRunner
from evo.core import metrics, sync
from evo.tools import file_interface
from small_runs import SMALL_MAPPING, SMALL_SEARCH
from taichi_remix.cli.main import cli

from taichi_remix.config_files import load_config
from taichi_remix.run_folder import config_hash
from taichi_remix.synth import generate


RUN_FILES = ("config.yaml", "run.json", "mesh.ply", "mesh_coarse.ply", "traj.txt", "traj_frontend.txt",
             "metrics.json", "trajectory.png", "mesh_error.ply", "timings.csv", "tracking.csv", "mapping.csv")
PICTURES = ("trajectory.png", "mesh_error.ply")


def evo_ate(gt_path, est_path):
    """``evo_ape tum GT EST -a``: translation RMSE after SE(3) Umeyama alignment."""
    ref, est = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt_path)),
                                           file_interface.read_tum_trajectory_file(str(est_path)))
    est.align(ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_statistic(metrics.StatisticsType.rmse)


def test_fuse_writes_and_evaluates_the_run_folder_and_eval_recomputes_it(tmp_path, taichi_release_backend):
    seq = generate(tmp_path / "seq", frames=12, width=160, height=120, noise="kinect")
    run = tmp_path / "run"
    result = CliRunner().invoke(cli, ["--arch", "cpu", "fuse", str(seq), "--out", str(run), *SMALL_MAPPING,
                                      *SMALL_SEARCH], catch_exceptions=False)
    assert result.exit_code == 0, result.output + result.stderr
    for name in RUN_FILES:
        assert (run / name).is_file(), name
    views = sorted((run / "views").glob("frame_*.png"))
    assert [v.name for v in views] == ["frame_000000.png", "frame_000010.png"]  # every 10th frame
    assert not [p for p in run.rglob(".*")]  # no temporary file left behind

    fused = json.loads((run / "metrics.json").read_text())
    for name in ("traj.txt", "traj_frontend.txt"):
        ours = fused["trajectory"][name]["ate"]["rmse_m"]
        assert abs(ours - evo_ate(seq / "groundtruth.txt", run / name)) < 1e-4
        assert ours < 0.02
    assert "ATE RMSE traj.txt" in result.stdout and "render mesh.ply" in result.stdout
    mesh = fused["mesh"]["mesh.ply"]  # the mixed field after 11 mapping steps: accurate, not yet complete
    assert mesh["accuracy_m"] < 0.03 and mesh["completion_ratio_5cm"] > 0.6 and 0 < mesh["f1"] <= 1
    assert fused["rendering"]["mesh.ply"]["psnr_db"] > 18 and fused["rendering"]["mesh.ply"]["frames"] == [0, 10]
    info = fused["run"]
    assert info["frames"] == 12 and info["total_fps"] > 0 and info["tracking_fps"] >= info["total_fps"]
    assert info["mapping_fps"] > 0 and info["peak_rss_mib"] > 100
    assert info["peak_gpu_mib"] is None  # on the CPU
    assert info["config_hash"] == config_hash(load_config(config=run / "config.yaml"))

    for name in PICTURES:
        (run / name).unlink()
    result = CliRunner().invoke(cli, ["--arch", "cpu", "eval", str(run)], catch_exceptions=False)
    assert result.exit_code == 0, result.output + result.stderr
    again = json.loads((run / "metrics.json").read_text())
    for key in ("trajectory", "mesh", "rendering", "run", "sequence"):
        assert again[key] == fused[key], key
    for name in PICTURES:
        assert (run / name).is_file(), name


def test_eval_of_a_folder_that_is_not_a_run_is_a_one_line_error(tmp_path):
    (tmp_path / "notrun").mkdir()
    result = CliRunner().invoke(cli, ["eval", str(tmp_path / "notrun")])
    assert result.exit_code == 2
    assert "not a run folder written by taichi-remix fuse" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
