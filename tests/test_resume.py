"""Resume: a deterministic run killed with SIGKILL mid-sequence and resumed from its last checkpoint ends
where the uninterrupted run does (trajectory within 1e-6 m, the same meshes to float rounding)."""

import signal
import subprocess

import numpy as np
import trimesh
from processes import console_script, start_until
from scipy.spatial import cKDTree
from small_runs import SMALL_MAPPING, SMALL_SEARCH

from taichi_remix.io.trajectory import read_tum
from taichi_remix.synth import generate

FRAMES = 15
DETERMINISTIC = ["--set", "system.deterministic=true", "--set", "system.checkpoint_every=1"]  # every 5 frames


def command(*args) -> list[str]:
    return [console_script(), "--arch", "cpu", "fuse", *map(str, args), "--no-eval"]


def test_sigkilled_run_resumes_to_the_uninterrupted_result(tmp_path):
    seq = generate(tmp_path / "seq", frames=FRAMES, width=96, height=72, noise="kinect")
    settings = [*DETERMINISTIC, *SMALL_MAPPING, *SMALL_SEARCH]
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    done = subprocess.run(command(seq, "--out", reference, *settings), check=False, capture_output=True, timeout=600)
    assert done.returncode == 0, done.stderr.decode(errors="replace")

    proc, _ = start_until(command(seq, "--out", killed, *settings), 11, FRAMES)  # after the checkpoint at 10
    proc.send_signal(signal.SIGKILL)  # no handler, no cleanup: the checkpoint is all there is
    proc.wait(timeout=60)
    assert (killed / "checkpoint" / "state.pt").is_file() and not (killed / "traj.txt").exists()
    assert not [p for p in killed.rglob(".*")]  # no half-written file under its final name or a temporary

    resumed = subprocess.run(command("--resume", killed), check=False, capture_output=True, timeout=600)
    output = (resumed.stdout + resumed.stderr).decode(errors="replace")
    assert resumed.returncode == 0, output
    assert f"resuming {killed} at frame 10 of {FRAMES}" in output

    for name in ("traj.txt", "traj_frontend.txt"):
        (t_ref, ref), (t_res, res) = read_tum(reference / name), read_tum(killed / name)
        np.testing.assert_array_equal(t_res, t_ref)
        assert np.abs(res[:, :3, 3] - ref[:, :3, 3]).max() <= 1e-6, name
        assert np.abs(res[:, :3, :3] - ref[:, :3, :3]).max() <= 1e-6, name
    for name in ("mesh.ply", "mesh_coarse.ply"):
        a, b = (trimesh.load(d / name, process=False) for d in (reference, killed))
        assert len(a.faces) > 100 and abs(len(a.faces) - len(b.faces)) <= 0.001 * len(a.faces), name
        # The same surface up to float32 rounding: torch's CPU kernels are not bitwise reproducible
        # across processes (seen once in CI: 5e-7 m differences in the mixed mesh), Taichi's are.
        a_to_b, nearest = cKDTree(b.vertices).query(a.vertices)
        assert a_to_b.max() < 1e-5 and cKDTree(a.vertices).query(b.vertices)[0].max() < 1e-5, name
        colour = np.abs(a.visual.vertex_colors.astype(int) - b.visual.vertex_colors[nearest].astype(int))
        assert colour.max() <= 2, name
    assert (killed / "mapping.csv").read_text().count("\n") == (reference / "mapping.csv").read_text().count("\n")
