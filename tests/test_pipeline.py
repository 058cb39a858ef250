"""``taichi-remix fuse`` with tracking (the explicit pipeline) end to end on a synthetic sequence."""

import numpy as np
import pytest
from click.testing import CliRunner
from small_runs import SMALL_SEARCH
from taichi_remix.cli.main import cli

from taichi_remix.eval.ate import ate_from_files
from taichi_remix.io.trajectory import read_tum
from taichi_remix.synth import generate


def test_tracked_run_writes_the_trajectory_and_stays_on_ground_truth(tmp_path, taichi_backend):
    seq = generate(tmp_path / "seq", frames=25, width=160, height=120)
    run = tmp_path / "run"
    result = CliRunner().invoke(cli, ["--arch", "cpu", "fuse", str(seq), "--out", str(run), "--residual", "off", "--no-eval",
                                      *SMALL_SEARCH],
                                catch_exceptions=False)
    assert result.exit_code == 0, result.output + result.stderr
    stamps, poses = read_tum(run / "traj.txt")
    gt_stamps, gt_poses = read_tum(seq / "groundtruth.txt")
    np.testing.assert_allclose(stamps, gt_stamps, atol=1e-6)  # one pose per input frame, input timestamps
    np.testing.assert_allclose(poses[0], gt_poses[0], atol=1e-8)  # the first frame sits at its ground truth
    error = ate_from_files(run / "traj.txt", seq / "groundtruth.txt")
    print(f"tracked ATE {100 * error.rmse:.2f} cm, max {100 * error.max:.2f} cm over {error.matched} frames")
    assert error.rmse < 0.01 and error.max < 0.02
    assert f"ATE RMSE {100 * error.rmse:.2f} cm" in result.stdout
    rows = (run / "tracking.csv").read_text().splitlines()
    assert len(rows) == 26 and all(r.split(",")[4] == "1" for r in rows[1:])
    for name in ("mesh.ply", "mesh_coarse.ply", "config.yaml", "timings.csv"):
        assert (run / name).is_file()


@pytest.mark.slow
def test_200_noisy_frames_are_tracked_within_2cm(tmp_path, taichi_release_backend):
    """The issue's acceptance run: 200 frames at 320x240 with Kinect-like noise, default (full) tracking."""
    from taichi_remix.config_files import load_config
    from taichi_remix.eval.ate import ate
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.pipeline import ExplicitPipeline

    seq = open_sequence(generate(tmp_path / "seq", frames=200, width=320, height=240, noise="kinect"))
    pipeline = ExplicitPipeline.from_config(load_config(config="synthetic"))
    pipeline.run(seq)
    gt = np.array([f.gt_pose for f in seq])
    error = ate(pipeline.timestamps, pipeline.poses, pipeline.timestamps, gt)
    print(f"ATE {100 * error.rmse:.2f} cm (max {100 * error.max:.2f} cm), flagged {pipeline.flagged()}")
    assert not pipeline.flagged()
    assert error.rmse < 0.02
