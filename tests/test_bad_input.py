"""The bad-input catalogue: mistakes in a sequence, a config, the output folder or the machine, each run
through the real CLI.

Every case ends either in one line on stderr, ``taichi-remix: error: <file>: <problem>``, with exit code 2,
or in a documented recovery announced by a one-line warning or notice; none prints a traceback. The
mistakes found when the sequence is opened fail before Taichi starts (the ``no_taichi`` fixture checks it);
the cases that need frames processed run ``fuse`` on a tiny synthetic sequence with the residual off, each
in its own process (Taichi initialises once per process), some through the console script itself.
"""

import errno
import os
import shutil
import signal
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from processes import console_script, start_until
from taichi_remix.cli.main import cli

from taichi_remix.synth import generate

W, H, FRAMES = 48, 36, 4
STAMPS = [f"{1.0 + i / 30.0:.6f}" for i in range(FRAMES)]  # the generator's timestamps (30 fps)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("synth") / "seq", frames=FRAMES, width=W, height=H)


@pytest.fixture
def seq(synthetic, tmp_path) -> Path:
    """A fresh copy of the tiny synthetic TUM-layout sequence, to break."""
    return Path(shutil.copytree(synthetic, tmp_path / "seq"))


@pytest.fixture
def no_taichi(monkeypatch):
    """Fail the test if the command starts Taichi: these mistakes are found before any work starts."""
    def refuse(*args, **kwargs):
        raise AssertionError("the command started Taichi before reporting the mistake")

    monkeypatch.setattr("taichi_remix.backend.init_backend", refuse)


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def fuse(seq: Path, out: Path, *extra):
    return invoke("--arch", "cpu", "fuse", seq, "--out", out, "--residual", "off", *extra)


def stderr_lines(stderr: str) -> list[str]:
    """The non-blank lines of stderr as a terminal shows them (a progress bar redraws itself after '\\r')."""
    shown = (line.rsplit("\r", 1)[-1].strip() for line in stderr.split("\n"))
    return [line for line in shown if line]


def assert_error(code: int, stderr: str, *words: str, alone: bool = True) -> None:
    """Exit code 2, no traceback, stderr ending in one error line that holds every word; ``alone``: that
    line is all of stderr, else one-line warnings and notices may come before it."""
    lines = stderr_lines(stderr)
    assert code == 2 and "Traceback" not in stderr and lines, stderr
    assert lines[-1].startswith("taichi-remix: error: "), stderr
    if alone:
        assert len(lines) == 1, stderr
    else:
        assert all(line.startswith(("warning: ", "notice: ")) for line in lines[:-1]), stderr
    for word in words:
        assert word in lines[-1], lines[-1]


def assert_recovered(result, kind: str, *words: str) -> str:
    """Exit code 0 and, on stderr, one line: a ``kind`` ("warning" or "notice") holding every word."""
    lines = stderr_lines(result.stderr)
    assert result.exit_code == 0 and "Traceback" not in result.stderr, result.stderr
    assert len(lines) == 1 and lines[0].startswith(f"{kind}: "), result.stderr
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def data_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def rewrite_list(path: Path, edit) -> None:
    """Replace the data lines of a TUM list file by ``edit(lines)``."""
    path.write_text("\n".join(edit(data_lines(path))) + "\n")


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


# ------------------------------------------------------------------ found when the sequence is opened
# Each case breaks the copy and returns (extra fuse arguments, words the error line must hold).

def missing_folder(seq):
    shutil.rmtree(seq)
    return [], [str(seq), "sequence folder not found"]


def file_instead_of_folder(seq):
    shutil.rmtree(seq)
    seq.write_text("not a sequence")
    return [], [str(seq), "is a file"]


def unknown_layout(seq):
    for name in ("rgb.txt", "depth.txt"):
        (seq / name).unlink()
    (seq / "rgb").rename(seq / "colour")
    return [], [str(seq), "unknown layout", "rgb.txt"]


def empty_sequence(seq):
    for name in ("rgb.txt", "depth.txt"):
        rewrite_list(seq / name, lambda lines: ["# nothing recorded"])
    return [], [str(seq), "no frames found"]


def missing_colour_image_listed(seq):
    (seq / "rgb" / f"{STAMPS[1]}.png").unlink()
    return [], [f"rgb/{STAMPS[1]}.png", "image file not found (listed in rgb.txt)"]


def missing_depth_image_listed(seq):
    (seq / "depth" / f"{STAMPS[2]}.png").unlink()
    return [], [f"depth/{STAMPS[2]}.png", "image file not found (listed in depth.txt)"]


def corrupt_depth_png(seq):
    truncate(seq / "depth" / f"{STAMPS[1]}.png")
    return [], [f"depth/{STAMPS[1]}.png", "not a readable image"]


def truncated_colour_jpg(seq):
    # libjpeg would decode it with a grey lower half and a message of its own on stderr.
    png = seq / "rgb" / f"{STAMPS[1]}.png"
    assert cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)))
    truncate(png.with_suffix(".jpg"))
    rewrite_list(seq / "rgb.txt", lambda lines: [line.replace(png.name, png.with_suffix(".jpg").name)
                                                  for line in lines])
    return [], [f"rgb/{STAMPS[1]}.jpg", "truncated JPEG"]


def colour_and_depth_sizes_differ(seq):
    path = seq / "rgb" / f"{STAMPS[1]}.png"
    assert cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (W + 2, H)))
    return [], [f"rgb/{STAMPS[1]}.png", f"colour image is {W + 2}x{H}", f"is {W}x{H}"]


def eight_bit_depth(seq):
    path = seq / "depth" / f"{STAMPS[1]}.png"
    assert cv2.imwrite(str(path), (cv2.imread(str(path), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))
    return [], [f"depth/{STAMPS[1]}.png", "must be 16-bit", "8-bit"]


def no_association_within_tolerance(seq):
    rewrite_list(seq / "depth.txt", lambda lines: [f"{float(t) + 1.0:.6f} {name}"
                                                    for t, name in (line.split() for line in lines)])
    return [], [str(seq / "rgb.txt"), "no rgb frame has a depth frame", "within 0.02 s"]


def malformed_ground_truth(seq):
    with open(seq / "groundtruth.txt", "a") as f:
        f.write("1.2 0.1 0.2 three 0 0 0 1\n")
    return [], [str(seq / "groundtruth.txt"), f"line {FRAMES + 2}", "not a row of numbers"]


def intrinsics_missing(seq):
    (seq / "calibration.txt").unlink()
    return [], [str(seq), "no intrinsics", "calibration.txt", "--intrinsics"]


def focal_length_not_positive(seq):
    (seq / "calibration.txt").write_text("0 39.375 23.5 17.5\n")
    return [], [str(seq / "calibration.txt"), "focal lengths must be positive"]


def principal_point_outside_image(seq):
    (seq / "calibration.txt").write_text(f"39.375 39.375 {W + 10} 17.5\n")
    return [], [str(seq / "calibration.txt"), "principal point", f"outside the {W}x{H} image"]


def principal_point_flag_outside_image(seq):
    return ["--intrinsics", f"39.375,39.375,23.5,{H}"], ["--intrinsics", "principal point"]


def unknown_config_key(seq):
    return ["--set", "tracking.iteratons=3"], ["unknown config key 'tracking.iteratons'", "--set"]


def config_value_of_wrong_type(seq):
    return ["--set", "tracking.iterations=many"], ["'tracking.iterations' expects int, got str 'many'"]


def config_file_with_unknown_key(seq):
    path = seq.parent / "mine.yaml"
    path.write_text("inherit_from: lite\ntracking:\n  particles: 100\n")
    return ["--config", path], [str(path), "unknown config key 'tracking.particles'"]


OPEN_TIME_ERRORS = [
    missing_folder, file_instead_of_folder, unknown_layout, empty_sequence, missing_colour_image_listed,
    missing_depth_image_listed, corrupt_depth_png, truncated_colour_jpg, colour_and_depth_sizes_differ,
    eight_bit_depth, no_association_within_tolerance, malformed_ground_truth, intrinsics_missing,
    focal_length_not_positive, principal_point_outside_image, principal_point_flag_outside_image,
    unknown_config_key, config_value_of_wrong_type, config_file_with_unknown_key,
]


@pytest.mark.parametrize("case", OPEN_TIME_ERRORS, ids=lambda case: case.__name__)
def test_mistake_found_at_open_time_is_one_line_before_taichi_starts(case, seq, tmp_path, no_taichi):
    extra, words = case(seq)
    result = fuse(seq, tmp_path / "run", *extra)
    assert_error(result.exit_code, result.stderr, *words)
    assert not (tmp_path / "run").exists()


def test_all_depth_zero_in_a_short_sequence_fails_at_open_time(seq, tmp_path, no_taichi):
    for t in STAMPS:
        assert cv2.imwrite(str(seq / "depth" / f"{t}.png"), np.zeros((H, W), np.uint16))
    result = fuse(seq, tmp_path / "run", "--max-frames", 3)  # the frames the open-time check reads
    assert_error(result.exit_code, result.stderr, str(seq), "none of the 3 depth images has a valid pixel",
                 alone=False)


# ------------------------------------------------------ recovered at open time (shown with `info`, which
# opens a sequence exactly as fuse does but runs nothing after it)

def test_nan_and_inf_in_float_depth_are_missing_with_one_warning(seq):
    for t in STAMPS:
        png = seq / "depth" / f"{t}.png"
        depth = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
        depth[0, :3] = np.nan, np.inf, -np.inf
        assert cv2.imwrite(str(png.with_suffix(".tiff")), depth)
        png.unlink()
    rewrite_list(seq / "depth.txt", lambda lines: [line.replace(".png", ".tiff") for line in lines])
    result = invoke("info", seq)
    assert_recovered(result, "warning", f"depth/{STAMPS[0]}.tiff", "3 NaN/inf depth values", "missing")
    assert "frames        4" in result.stdout


@pytest.mark.parametrize("scale", [100.0, 1e6], ids=["median-above-20m", "median-below-5cm"])
def test_clearly_wrong_depth_scale_warns_and_names_the_flag(seq, scale):
    result = invoke("info", seq, "--depth-scale", scale)
    line = assert_recovered(result, "warning", str(seq), "median depth", "implausible", "--depth-scale")
    median = float(line.split("median depth ")[1].split()[0])
    assert median > 20 if scale < 5000 else median < 0.05
    assert invoke("info", seq).stderr == ""  # the right scale: no warning


def test_unsorted_and_duplicate_timestamps_are_sorted_with_one_warning(seq):
    rewrite_list(seq / "rgb.txt", lambda lines: lines[::-1] + lines[:1])
    result = invoke("info", seq)
    assert_recovered(result, "warning", str(seq / "rgb.txt"), "out of order: sorted", "1 duplicated")
    assert "frames        4" in result.stdout


def test_association_gap_above_tolerance_drops_the_frame_with_one_warning(seq):
    rewrite_list(seq / "depth.txt", lambda lines: [f"{float(line.split()[0]) + 0.025:.6f} {line.split()[1]}"
                                                    if k == 2 else line for k, line in enumerate(lines)])
    result = invoke("info", seq)
    assert_recovered(result, "warning", str(seq / "rgb.txt"), "1 rgb frame(s) without a depth frame within "
                     "0.02 s dropped")
    assert "frames        3" in result.stdout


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


@pytest.mark.forked
@pytest.mark.parametrize("target", ["existing", "new"])
def test_output_folder_not_writable(seq, tmp_path, monkeypatch, target):
    locked = tmp_path / "locked"
    make_read_only(locked, monkeypatch)
    out = locked if target == "existing" else locked / "run"
    result = fuse(seq, out, "--poses", "gt")
    assert_error(result.exit_code, result.stderr, "Permission denied",
                 str(locked) if target == "existing" else str(out), alone=False)


@pytest.mark.forked
def test_output_path_is_a_file(seq, tmp_path):
    (tmp_path / "run").write_text("my notes")
    result = fuse(seq, tmp_path / "run", "--poses", "gt")
    assert_error(result.exit_code, result.stderr, str(tmp_path / "run"), "not a folder", alone=False)
    assert (tmp_path / "run").read_text() == "my notes"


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


@pytest.mark.forked
def test_corrupt_depth_past_the_probed_frames_stops_the_run_in_one_line(seq, tmp_path):
    truncate(seq / "depth" / f"{STAMPS[-1]}.png")
    result = fuse(seq, tmp_path / "run", "--no-eval")
    assert_error(result.exit_code, result.stderr, f"depth/{STAMPS[-1]}.png", "not a readable image",
                 alone=False)


@pytest.mark.forked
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


@pytest.mark.forked
def test_all_depth_frames_zero_is_an_error(seq, tmp_path):
    for t in STAMPS:
        assert cv2.imwrite(str(seq / "depth" / f"{t}.png"), np.zeros((H, W), np.uint16))
    result = fuse(seq, tmp_path / "run", "--no-eval")
    assert_error(result.exit_code, result.stderr, str(seq), f"none of the {FRAMES} depth images has a valid pixel",
                 alone=False)


@pytest.mark.forked
def test_ground_truth_missing_runs_without_evaluation_and_says_so(seq, tmp_path):
    (seq / "groundtruth.txt").unlink()
    run = tmp_path / "run"
    result = fuse(seq, run)
    line = assert_recovered(result, "notice")
    assert "ground" in line and "truth" in line, line
    assert "ATE" not in result.stdout
    assert len(data_lines(run / "traj.txt")) == FRAMES and (run / "mesh.ply").is_file()


@pytest.mark.forked
def test_cuda_requested_without_a_gpu_falls_back_with_a_notice():
    result = invoke("--arch", "cuda", "backend")
    assert result.exit_code == 0 and "Traceback" not in result.stderr, result.stderr
    if "arch cuda" in result.stdout:  # a machine with a CUDA device: nothing to announce
        assert stderr_lines(result.stderr) == []
    else:
        assert "arch cpu (requested cuda)" in result.stdout
        assert_recovered(result, "notice", "arch=cuda", "no CUDA device", "CPU")


def test_ctrl_c_mid_run_leaves_partial_outputs_and_resumes(tmp_path):
    n = 12
    seq = generate(tmp_path / "seq", frames=n, width=W, height=H)
    run = tmp_path / "run"
    args = [console_script(), "--arch", "cpu", "fuse", str(seq), "--out", str(run), "--residual", "off",
            "--no-eval"]
    proc, seen = start_until(args, 2, n, timeout=240)  # the progress bar: two frames done
    proc.send_signal(signal.SIGINT)
    _, rest = proc.communicate(timeout=120)
    stderr = (seen + rest).decode(errors="replace")
    lines = stderr_lines(stderr)
    assert proc.returncode == 130 and "Traceback" not in stderr, stderr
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
