"""Tracking loss: 20 frames without depth are reported, not fused, bridged, and tracking recovers after them."""

import json

import numpy as np
from click.testing import CliRunner
from small_runs import SMALL_SEARCH
from taichi_remix.cli.main import cli

from taichi_remix.io.images import write_depth_png
from taichi_remix.io.trajectory import read_tum
from taichi_remix.synth import generate


BLANK = range(20, 40)


def test_blank_depth_frames_are_reported_and_tracking_recovers(tmp_path, taichi_release_backend):
    seq = generate(tmp_path / "seq", frames=60, width=160, height=120, noise="kinect")
    depth_files = sorted((seq / "depth").glob("*.png"))
    for i in BLANK:
        write_depth_png(depth_files[i], np.zeros((120, 160), np.float32), 5000.0)
    run = tmp_path / "run"
    result = CliRunner().invoke(cli, ["--arch", "cpu", "fuse", str(seq), "--out", str(run), "--residual", "off",
                                      "--no-eval", *SMALL_SEARCH], catch_exceptions=False)
    assert result.exit_code == 0, result.output + result.stderr
    assert "20 frame(s) could not be tracked and were not fused (frames 20-39" in result.stderr
    assert "LOST since frame 20" in result.stderr  # the progress line while it lasts
    assert json.loads((run / "metrics.json").read_text())["run"]["flagged_frames"] == {"count": 20,
                                                                                      "ranges": [[20, 39]]}
    rows = [line.split(",") for line in (run / "tracking.csv").read_text().splitlines()[1:]]
    assert [int(r[4]) for r in rows] == [0 if i in BLANK else 1 for i in range(60)]

    _, poses = read_tum(run / "traj.txt")
    _, truth = read_tum(seq / "groundtruth.txt")
    error = np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert error[40:].max() < 0.05  # tracking found the camera again after a 20-frame gap
    assert error[BLANK].max() < 0.05  # the gap is interpolated, not held at the last good pose
    travelled = np.linalg.norm(truth[40, :3, 3] - truth[19, :3, 3])
    assert travelled > 0.15  # the camera moved far more than the errors while depth was missing
