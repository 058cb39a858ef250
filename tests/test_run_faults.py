"""The bad-input catalogue, part two: what goes wrong while a run runs, each through the real CLI: the output
folder, a full disk, frames that cannot be read, signals, resume, far depth (shared helpers:
``cli_catalogue.py``; part one, mistakes found when the sequence is opened, is ``test_bad_input.py``).

The cases run ``fuse`` on a tiny synthetic sequence with the residual off, each in its own process (Taichi
initialises once per process), some through the console script itself.
"""

import collections
import errno
import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_catalogue import (W, H, FRAMES, STAMPS, invoke, fuse,
                           stderr_lines, assert_error, assert_recovered, data_lines, rewrite_list, truncate)
from processes import console_script, start_until
from small_runs import SMALL_MAPPING, SMALL_SEARCH

from taichi_remix.synth import generate


# ---------------------------------------------------------------- found while running (own process each)

def make_read_only(folder: Path, monkeypatch) -> None:
    """chmod the folder read-only; root ignores that, so there the refusal is simulated at the system calls
    that create files and folders (as the kernel would answer: EACCES)."""
    folder.mkdir()
    folder.chmod(0o555)
    if os.geteuid() != 0:
        return
    inside = os.path.abspath(folder) + os.sep

    def guard(real):
        def call(path, *args, **kwargs):
            if os.path.abspath(os.fspath(path)).startswith(inside):
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), os.fspath(path))
            return real(path, *args, **kwargs)
        return call

    monkeypatch.setattr(os, "open", guard(os.open))
    monkeypatch.setattr(os, "mkdir", guard(os.mkdir))


@pytest.mark.own_process
@pytest.mark.parametrize("target", ["existing", "new"])
def test_output_folder_not_writable(seq, tmp_path, monkeypatch, target):
    locked = tmp_path / "locked"
    make_read_only(locked, monkeypatch)
    out = locked if target == "existing" else locked / "run"
    result = fuse(seq, out, "--poses", "gt")
    assert_error(result.exit_code, result.stderr, "Permission denied",
                 str(locked) if target == "existing" else str(out), alone=False)


@pytest.mark.own_process
def test_output_path_is_a_file(seq, tmp_path):
    (tmp_path / "run").write_text("my notes")
    result = fuse(seq, tmp_path / "run", "--poses", "gt")
    assert_error(result.exit_code, result.stderr, str(tmp_path / "run"), "not a folder", alone=False)
    assert (tmp_path / "run").read_text() == "my notes"


# ------------------------------------------------------------------ a run folder belongs to one run

def test_a_folder_with_files_is_refused_and_left_alone(seq, tmp_path, no_taichi):
    notes = tmp_path / "mine"
    notes.mkdir()
    (notes / "notes.txt").write_text("keep me")
    result = fuse(seq, notes, "--poses", "gt")
    assert_error(result.exit_code, result.stderr, str(notes), "not empty", "--force")
    result = fuse(seq, notes, "--poses", "gt", "--force")  # --force replaces runs, nothing else
    assert_error(result.exit_code, result.stderr, str(notes), "no run.json", "only a run folder")
    assert sorted(p.name for p in notes.iterdir()) == ["notes.txt"]


def test_the_sequence_folder_is_never_the_output_folder(seq, no_taichi):
    before = sorted(p.relative_to(seq) for p in seq.rglob("*"))
    for extra in ([], ["--force"]):
        result = fuse(seq, seq, "--poses", "gt", *extra)
        assert_error(result.exit_code, result.stderr, str(seq), "the sequence's own folder")
    assert sorted(p.relative_to(seq) for p in seq.rglob("*")) == before


@pytest.mark.own_process
def test_a_finished_run_is_replaced_only_with_force(seq, tmp_path):
    run = tmp_path / "run"
    assert fuse(seq, run, "--poses", "gt", "--no-eval").exit_code == 0
    (run / "views").mkdir()
    (run / "views" / "stale.png").write_bytes(b"old picture")
    result = fuse(seq, run, "--poses", "gt", "--no-eval")
    assert_error(result.exit_code, result.stderr, str(run), "not empty", "--force", alone=False)
    assert (run / "views" / "stale.png").is_file()
    result = fuse(seq, run, "--poses", "gt", "--no-eval", "--force")
    assert result.exit_code == 0, result.stderr
    assert not (run / "views").exists() and (run / "traj.txt").is_file() and not (run / "run.lock").exists()


def test_a_folder_another_process_writes_is_refused(seq, tmp_path, no_taichi):
    from taichi_remix.run_folder import RunLock

    run = tmp_path / "run"
    run.mkdir()
    lock = RunLock(run)  # what a running fuse holds (flock: a second open file of the folder conflicts)
    try:
        result = fuse(seq, run, "--poses", "gt")
        assert_error(result.exit_code, result.stderr, str(run), "another taichi-remix process")
    finally:
        lock.release()
    assert not any(run.iterdir())


def test_disk_full_while_writing_the_mesh(seq, tmp_path):
    """The disk fills while mesh.ply is written: simulated with a 2 MiB file-size limit, under which the
    kernel refuses the write part-way (EFBIG) as it would on a full disk (ENOSPC)."""
    run = tmp_path / "run"
    cmd = ["bash", "-c", 'ulimit -f 2048 && exec "$0" "$@"', console_script(), "--arch", "cpu", "fuse",
           str(seq), "--out", str(run), "--residual", "off", "--poses", "gt"]
    proc = subprocess.run(cmd, check=False, capture_output=True, timeout=300)  # bytes: keep the '\r's
    assert_error(proc.returncode, proc.stderr.decode(), str(run / "mesh.ply"), os.strerror(errno.EFBIG),
                 alone=False)
    assert (run / "config.yaml").is_file()
    assert not (run / "mesh.ply").exists() and not [p.name for p in run.iterdir() if p.name.startswith(".")]


def test_disk_full_while_writing_a_checkpoint(seq, tmp_path):
    """The checkpoint (24 MB here) meets a 10 MiB file-size limit: torch.save's failure (a RuntimeError)
    becomes one line naming the file, and the trajectory of the frames done is written."""
    run = tmp_path / "run"
    cmd = ["bash", "-c", 'ulimit -f 10240 && exec "$0" "$@"', console_script(), "--arch", "cpu", "fuse",
           str(seq), "--out", str(run), "--residual", "off", "--poses", "gt", "--set", "mapping.keyframe_every=1",
           "--set", "system.checkpoint_every=1"]
    proc = subprocess.run(cmd, check=False, capture_output=True, timeout=300)
    assert_error(proc.returncode, proc.stderr.decode(), str(run / "checkpoint" / "state.pt"),
                 "could not write the checkpoint", alone=False)
    assert len(data_lines(run / "traj.txt")) == 1 and not (run / "checkpoint" / "state.pt").exists()
    assert not [p.name for p in run.rglob(".*")]  # no temporary left behind


@pytest.mark.own_process
def test_an_unreadable_frame_mid_run_is_skipped_with_a_warning(seq, tmp_path):
    truncate(seq / "depth" / f"{STAMPS[-1]}.png")  # past the frames checked when the sequence opens
    result = fuse(seq, tmp_path / "run", "--no-eval")
    lines = stderr_lines(result.stderr)
    assert result.exit_code == 0 and "Traceback" not in result.stderr, result.stderr
    assert all(line.startswith("warning: ") for line in lines), result.stderr
    assert any(f"depth/{STAMPS[-1]}.png" in line and "frame 3 skipped" in line for line in lines), result.stderr
    assert len(data_lines(tmp_path / "run" / "traj.txt")) == 4  # it keeps its place in the trajectory


@pytest.mark.own_process
def test_unreadable_frames_beyond_the_limit_stop_the_run_keeping_the_frames_done(seq, tmp_path):
    truncate(seq / "depth" / f"{STAMPS[-1]}.png")
    result = fuse(seq, tmp_path / "run", "--no-eval", "--set", "system.max_unreadable_frames=0")
    assert_error(result.exit_code, result.stderr, f"depth/{STAMPS[-1]}.png", "not a readable image",
                 alone=False)
    assert "stopped after 3 of 4 frames" in result.stderr  # the frames done are kept, resumable
    assert len(data_lines(tmp_path / "run" / "traj.txt")) == 3
    assert (tmp_path / "run" / "checkpoint" / "state.pt").is_file()


@pytest.mark.own_process
@pytest.mark.parametrize("index", [2, 0], ids=["middle-frame", "first-frame"])
def test_one_all_zero_depth_frame_is_skipped_with_a_warning(seq, tmp_path, index):
    path = seq / "depth" / f"{STAMPS[index]}.png"
    assert cv2.imwrite(str(path), np.zeros((H, W), np.uint16))
    run = tmp_path / "run"
    result = fuse(seq, run, "--no-eval")
    lines = stderr_lines(result.stderr)
    assert result.exit_code == 0 and "Traceback" not in result.stderr, result.stderr
    assert all(line.startswith(("warning: ", "notice: ")) for line in lines), result.stderr
    assert any(line.startswith("warning: ") and f"depth/{STAMPS[index]}.png" in line and "no valid depth" in line
               for line in lines), result.stderr
    assert len(data_lines(run / "traj.txt")) == FRAMES
    ok = [row.split(",")[4] for row in data_lines(run / "tracking.csv")[1:]]
    assert ok == ["0" if k == index else "1" for k in range(FRAMES)], ok


@pytest.mark.own_process
def test_all_depth_frames_zero_is_an_error(seq, tmp_path):
    for t in STAMPS:
        assert cv2.imwrite(str(seq / "depth" / f"{t}.png"), np.zeros((H, W), np.uint16))
    result = fuse(seq, tmp_path / "run", "--no-eval")
    assert_error(result.exit_code, result.stderr, str(seq), f"none of the {FRAMES} depth images has a valid pixel",
                 alone=False)


@pytest.mark.own_process
def test_ground_truth_missing_runs_without_evaluation_and_says_so(seq, tmp_path):
    (seq / "groundtruth.txt").unlink()
    run = tmp_path / "run"
    result = fuse(seq, run)
    line = assert_recovered(result, "notice")
    assert "ground" in line and "truth" in line, line
    assert "ATE" not in result.stdout
    assert len(data_lines(run / "traj.txt")) == FRAMES and (run / "mesh.ply").is_file()


@pytest.mark.own_process
def test_cuda_requested_without_a_gpu_falls_back_with_a_notice():
    result = invoke("--arch", "cuda", "backend")
    assert result.exit_code == 0 and "Traceback" not in result.stderr, result.stderr
    if "arch cuda" in result.stdout:  # a machine with a CUDA device: nothing to announce
        assert stderr_lines(result.stderr) == []
    else:
        assert "arch cpu (requested cuda)" in result.stdout
        assert_recovered(result, "notice", "arch=cuda", "no CUDA device", "CPU")


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_mid_run_leaves_partial_outputs_and_resumes(tmp_path, stop):
    n = 12
    seq = generate(tmp_path / "seq", frames=n, width=W, height=H)
    run = tmp_path / "run"
    args = [console_script(), "--arch", "cpu", "fuse", str(seq), "--out", str(run), "--residual", "off",
            "--no-eval"]
    proc, seen = start_until(args, 2, n, timeout=240)  # the progress bar: two frames done
    proc.send_signal(stop)
    _, rest = proc.communicate(timeout=120)
    stderr = (seen + rest).decode(errors="replace")
    lines = stderr_lines(stderr)
    assert proc.returncode == 128 + stop and "Traceback" not in stderr, stderr
    assert lines[-1].startswith("taichi-remix: interrupted"), stderr
    assert (run / "config.yaml").is_file()
    done = len(data_lines(run / "traj.txt")) if (run / "traj.txt").is_file() else 0
    assert 2 <= done < n, f"traj.txt holds {done} poses after the interrupt"
    partial = data_lines(run / "traj.txt")

    resume = [console_script(), "--arch", "cpu", "fuse", "--resume", str(run), "--no-eval"]
    resumed = subprocess.run(resume, check=False, capture_output=True, timeout=300)
    output = (resumed.stdout + resumed.stderr).decode(errors="replace")
    assert resumed.returncode == 0 and "Traceback" not in output, output
    assert "resum" in output.lower()
    final = data_lines(run / "traj.txt")
    assert len(final) == n and final[:done] == partial


def test_ctrl_c_in_the_final_mapping_pass_ends_it_and_writes_every_output(tmp_path):
    n, final = 6, 5000
    seq = generate(tmp_path / "seq", frames=n, width=W, height=H)
    run = tmp_path / "run"
    args = [console_script(), "--arch", "cpu", "fuse", str(seq), "--out", str(run), "--no-eval", *SMALL_SEARCH,
            *SMALL_MAPPING, "--set", f"mapping.final_iterations={final}",
            "--set", "mapping.background_steps=false"]  # each would shorten the final pass, whose bar we wait for
    proc, seen = start_until(args, 2, final, timeout=300)  # the final pass's bar: two steps done
    proc.send_signal(signal.SIGINT)
    out, rest = proc.communicate(timeout=120)
    stderr = (seen + rest).decode(errors="replace")
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr
    assert "during the final mapping pass" in stderr_lines(stderr)[-1], stderr
    for name in ("traj.txt", "mesh.ply", "mesh_coarse.ply", "mapping.csv", "metrics.json"):
        assert (run / name).is_file(), name
    steps = int(re.search(r"then (\d+) final steps", out.decode()).group(1))
    assert 2 <= steps < final


@pytest.mark.own_process
def test_resume_refuses_an_edited_config_and_follows_a_moved_sequence(seq, tmp_path):
    import json

    run = tmp_path / "run"
    every_frame = ["--set", "mapping.keyframe_every=1", "--set", "system.checkpoint_every=1"]
    assert fuse(seq, run, "--poses", "gt", "--no-eval", *every_frame).exit_code == 0
    config = run / "config.yaml"
    original = config.read_text()
    config.write_text(original.replace("max_lead_frames: 120", "max_lead_frames: 121"))
    result = invoke("--arch", "cpu", "fuse", "--resume", run, "--no-eval")
    assert_error(result.exit_code, result.stderr, str(config), "system.max_lead_frames", "started with",
                 alone=False)
    config.write_text(original)
    moved = Path(shutil.move(seq, tmp_path / "moved"))
    result = invoke("--arch", "cpu", "fuse", "--resume", run, moved, "--no-eval")
    assert result.exit_code == 0, result.stderr
    assert json.loads((run / "run.json").read_text())["sequence"]["path"] == str(moved.resolve())
    assert invoke("--arch", "cpu", "eval", run).exit_code == 0  # finds the frames where they are now


@pytest.mark.own_process
def test_resume_refuses_a_checkpoint_frames_or_version_not_of_its_run(seq, synthetic, tmp_path, monkeypatch):
    every_frame = ["--poses", "gt", "--no-eval", "--set", "mapping.keyframe_every=1", "--set",
                   "system.checkpoint_every=1"]
    mine, other = tmp_path / "mine", tmp_path / "other"
    assert fuse(seq, mine, *every_frame).exit_code == 0
    assert fuse(synthetic, other, *every_frame).exit_code == 0  # the same frames, another run
    checkpoint = mine / "checkpoint" / "state.pt"
    saved = checkpoint.read_bytes()
    shutil.copyfile(other / "checkpoint" / "state.pt", checkpoint)
    result = invoke("--arch", "cpu", "fuse", "--resume", mine, "--no-eval")
    assert_error(result.exit_code, result.stderr, str(checkpoint), "belongs to another run", alone=False)
    checkpoint.write_bytes(saved)

    longer = generate(tmp_path / "longer", frames=FRAMES + 1, width=W, height=H)
    result = invoke("--arch", "cpu", "fuse", "--resume", mine, longer, "--no-eval")
    assert_error(result.exit_code, result.stderr, str(longer), "not the frames the run", alone=False)

    monkeypatch.setattr("taichi_remix.slam.__version__", "99.0")
    result = invoke("--arch", "cpu", "fuse", "--resume", mine, "--no-eval")
    assert_error(result.exit_code, result.stderr, str(checkpoint), "this is 99.0", alone=False)
    assert checkpoint.read_bytes() == saved  # nothing was overwritten by the refused resumes


class _Payload:
    """Unpickled by an ordinary unpickler, this creates ``path``: what a crafted checkpoint could do."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return open, (str(self.path), "w")


@pytest.mark.own_process
def test_resume_refuses_a_crafted_checkpoint_without_running_it(seq, tmp_path):
    import torch

    from taichi_remix.slam import CHECKPOINT_VERSION

    run, marker = tmp_path / "run", tmp_path / "ran"
    assert fuse(seq, run, "--poses", "gt", "--no-eval", "--set", "mapping.keyframe_every=1", "--set",
                "system.checkpoint_every=1").exit_code == 0
    checkpoint = run / "checkpoint" / "state.pt"
    torch.save({"version": CHECKPOINT_VERSION, "reconstruction": _Payload(marker)}, checkpoint)
    result = invoke("--arch", "cpu", "fuse", "--resume", run, "--no-eval")
    assert_error(result.exit_code, result.stderr, str(checkpoint), "it would call io.open", alone=False)
    assert not marker.exists()
    torch.save({"version": 4, "queue": collections.deque([1])}, checkpoint)  # format 4 held deques
    result = invoke("--arch", "cpu", "fuse", "--resume", run, "--no-eval")
    assert_error(result.exit_code, result.stderr, str(checkpoint), "earlier taichi-remix", alone=False)
    torch.save({"version": CHECKPOINT_VERSION - 1, "package": "0", "reconstruction": {}}, checkpoint)  # plain types
    result = invoke("--arch", "cpu", "fuse", "--resume", run, "--no-eval")
    assert_error(result.exit_code, result.stderr, str(checkpoint),
                 f"earlier taichi-remix (format {CHECKPOINT_VERSION - 1}, this one reads {CHECKPOINT_VERSION})",
                 alone=False)


@pytest.mark.parametrize("options, words", [({"stride": "2"}, "'stride' must be a whole number >= 1, got '2'"),
                                            ({"stride": 1, "colour": "yes"}, "unknown sequence option(s) 'colour'"),
                                            ({"intrinsics": [1, 2]}, "'intrinsics' must be 4 numbers")])
def test_a_damaged_run_record_is_a_one_line_error(seq, tmp_path, options, words, no_taichi):
    import json

    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"sequence": {"path": str(seq), "options": options}}))
    for args in (["eval", run], ["fuse", "--resume", run]):
        result = invoke(*args)
        assert_error(result.exit_code, result.stderr, str(run / "run.json"), words)


def test_checkpoints_come_by_time_too_and_resume_without_one_starts_the_run_over(seq, tmp_path):
    def fuse_cli(*args):
        done = subprocess.run([console_script(), "--arch", "cpu", "fuse", *map(str, args), "--no-eval"],
                              check=False, capture_output=True, timeout=300)
        assert done.returncode == 0, done.stderr.decode(errors="replace")
        return done.stderr.decode(errors="replace")

    run, timed = tmp_path / "run", tmp_path / "timed"
    fuse_cli(seq, "--out", run, "--residual", "off", "--poses", "gt")  # 4 frames: no keyframe checkpoint
    assert not (run / "checkpoint").exists()
    for p in run.iterdir():  # what a run killed before its first checkpoint leaves
        if p.name not in ("config.yaml", "run.json"):
            p.unlink()
    assert "starting its run over" in fuse_cli("--resume", run)
    assert len(data_lines(run / "traj.txt")) == FRAMES
    fuse_cli(seq, "--out", timed, "--residual", "off", "--poses", "gt", "--set", "system.checkpoint_seconds=1e-9")
    assert (timed / "checkpoint" / "state.pt").is_file()


@pytest.mark.own_process
def test_a_recording_with_far_outliers_and_a_clock_reset_every_frame_runs_in_recording_order(tmp_path):
    """The traits of a user's RealSense D435 recording that used to crash the run or scramble it: about a
    tenth of the depth pixels read 10-41 m (millimetres, scale 1000), and every timestamp is the time
    since the previous frame, so the lists go backwards."""
    n = 6
    seq = generate(tmp_path / "seq", frames=n, width=W, height=H)
    rng = np.random.default_rng(0)
    names = [line.split()[1] for line in data_lines(seq / "depth.txt")]
    for name in names:
        depth_m = cv2.imread(str(seq / name), cv2.IMREAD_UNCHANGED) / 5000.0
        far = rng.random(depth_m.shape) < 0.1
        depth_m[far] = rng.uniform(10.0, 41.0, int(far.sum()))
        assert cv2.imwrite(str(seq / name), np.round(depth_m * 1000).astype(np.uint16))
    stamps = [f"{1 / 30 + d:.6f}" for d in rng.uniform(-0.002, 0.002, n)]
    for name in ("rgb.txt", "depth.txt"):
        rewrite_list(seq / name, lambda lines: [f"{t} {line.split()[1]}" for t, line in zip(stamps, lines)])
    (seq / "groundtruth.txt").unlink()
    run = tmp_path / "run"
    result = fuse(seq, run, "--depth-scale", 1000, "--no-eval")
    assert result.exit_code == 0 and "Traceback" not in result.stderr, result.stderr
    assert sorted(line.split()[0] for line in data_lines(run / "traj.txt")) == sorted(stamps)  # TUM: by time
    flags = [row.split(",")[4] for row in data_lines(run / "tracking.csv")[1:]]  # frames in processing order
    assert flags == ["1"] * n, flags  # every frame tracked (the reader keeps the file order: tested above)


@pytest.mark.own_process
@pytest.mark.parametrize("far_m, scale", [(40.0, 1000), (1000.0, 50)])
def test_depth_no_volume_can_hold_is_skipped_or_dropped_and_counted(tmp_path, far_m, scale):
    """A tenth of the pixels at 40 m or 1 km: with no depth cut (``sensor.max_depth=0``) the volumes skip
    what they cannot address and the run ends normally; with the default cut (10 m) the readings are
    dropped and counted per frame."""
    seq = generate(tmp_path / "seq", frames=FRAMES, width=W, height=H)
    rng = np.random.default_rng(1)
    far_pixels = []
    for name in (line.split()[1] for line in data_lines(seq / "depth.txt")):
        depth_m = cv2.imread(str(seq / name), cv2.IMREAD_UNCHANGED) / 5000.0
        far = rng.random(depth_m.shape) < 0.1
        depth_m[far] = far_m
        far_pixels.append(int(far.sum()))
        assert cv2.imwrite(str(seq / name), np.round(depth_m * scale).astype(np.uint16))
    uncut = fuse(seq, tmp_path / "uncut", "--depth-scale", scale, "--no-eval", "--set", "sensor.max_depth=0")
    assert uncut.exit_code == 0 and "Traceback" not in uncut.stderr, uncut.stderr
    assert len(data_lines(tmp_path / "uncut" / "traj.txt")) == FRAMES
    cut = fuse(seq, tmp_path / "cut", "--depth-scale", scale, "--no-eval")
    assert cut.exit_code == 0, cut.stderr
    rows = data_lines(tmp_path / "cut" / "tracking.csv")
    assert rows[0].split(",")[-1] == "out_of_range"
    assert [int(row.split(",")[-1]) for row in rows[1:]] == far_pixels
    import json

    counted = json.loads((tmp_path / "cut" / "metrics.json").read_text())["run"]["depth_out_of_range"]
    assert counted == {"readings": sum(far_pixels), "frames": FRAMES}
