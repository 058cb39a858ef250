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
import re
import shutil
import signal
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from processes import console_script, start_until
from small_runs import SMALL_MAPPING, SMALL_SEARCH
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


def focal_length_absurd(seq):  # used to be accepted, and then nothing tracked
    (seq / "calibration.txt").write_text("1e300 39.375 23.5 17.5\n")
    return [], [str(seq / "calibration.txt"), "focal length fx=1e+300 is not 0.05-100 times the image's 48 px"]


def depth_scale_absurd(seq):  # used to divide by zero in float32 and write meshes of 0 faces
    return ["--depth-scale", "1e-50"], ["--depth-scale must be 0.001 to 1e+07 depth units per metre", "got 1e-50"]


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


def voxel_size_zero(seq):
    return ["--set", "moving_volume.voxel_size=0"], ["'moving_volume.voxel_size' = 0.0 is outside [0.001, 1]"]


def voxel_size_nan(seq):
    return ["--set", "moving_volume.voxel_size=.nan"], ["'moving_volume.voxel_size' = nan is outside"]


def voxel_size_too_fine_for_the_window(seq):  # used to size the moving volume's ring and segfault
    return (["--set", "moving_volume.voxel_size=0.001"],
            ["'moving_volume.voxel_size'", "8000 voxels along the 8 m window", "more than 2048"])


def keyframe_every_zero(seq):
    return ["--set", "mapping.keyframe_every=0"], ["'mapping.keyframe_every' = 0 is outside [1,"]


def negative_iterations(seq):
    return ["--set", "tracking.iterations=-5"], ["'tracking.iterations' = -5 is outside [1, 10000]", "--set"]


def template_sizes_and_strides_of_different_lengths(seq):
    return ["--set", "tracking.pixel_strides=[16,8]"], ["'tracking.pixel_strides' has 2 entries",
                                                        "tracking.pst_sizes 3"]


def config_file_value_out_of_range(seq):
    path = seq.parent / "mine.yaml"
    path.write_text("inherit_from: lite\nmapping:\n  near: 7.0\n")
    return ["--config", path], ["'mapping.near' = 7 is not below mapping.far = 6", str(path)]


def depth_range_empty(seq):
    return ["--set", "sensor.min_depth=5", "--set", "sensor.max_depth=4"], [
        "'sensor.min_depth' = 5 is not below sensor.max_depth = 4", "--set sensor.min_depth=5"]


def more_memory_than_the_machine_has(seq):  # 16 levels x 2^28 entries x 64 features: terabytes of hash tables
    return (["--residual", "on", "--set", "residual.hash_features=64", "--set", "residual.hash_log2_table_size=28"],
            ["'residual.hash_log2_table_size' = 28", "the run would need about", "GiB this machine has"])


OPEN_TIME_ERRORS = [
    missing_folder, file_instead_of_folder, unknown_layout, empty_sequence, missing_colour_image_listed,
    missing_depth_image_listed, corrupt_depth_png, truncated_colour_jpg, colour_and_depth_sizes_differ,
    eight_bit_depth, no_association_within_tolerance, malformed_ground_truth, intrinsics_missing,
    focal_length_not_positive, focal_length_absurd, depth_scale_absurd, principal_point_outside_image, principal_point_flag_outside_image,
    unknown_config_key, config_value_of_wrong_type, config_file_with_unknown_key, voxel_size_zero,
    voxel_size_nan, voxel_size_too_fine_for_the_window, keyframe_every_zero, negative_iterations,
    template_sizes_and_strides_of_different_lengths, config_file_value_out_of_range, depth_range_empty,
    more_memory_than_the_machine_has,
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


def test_timestamps_that_go_backwards_keep_the_file_order_with_one_warning(seq):
    from taichi_remix.io.sequence import open_sequence

    stamps = ["0.033", "0.034", "0.033", "0.032"]  # a clock reset every frame (time since the previous one)
    for name in ("rgb.txt", "depth.txt"):
        rewrite_list(seq / name, lambda lines: [f"{t} {line.split()[1]}" for t, line in zip(stamps, lines)])
    (seq / "groundtruth.txt").unlink()  # its times no longer match
    result = invoke("info", seq)
    lines = stderr_lines(result.stderr)
    assert result.exit_code == 0 and len(lines) == 2, result.stderr  # one warning per list file
    for line, name in zip(lines, ("rgb.txt", "depth.txt")):
        assert line.startswith(f"warning: {seq / name}: timestamps go backwards (line 3") and \
            "file's order" in line and "--sort-timestamps" in line, line
    assert "frames        4" in result.stdout
    records = open_sequence(seq).records
    assert [r.rgb_path.name for r in records] == [f"{t}.png" for t in STAMPS]  # recording order
    assert [r.depth_path.name for r in records] == [f"{t}.png" for t in STAMPS]


def test_sort_timestamps_sorts_and_drops_duplicates_with_one_warning(seq):
    rewrite_list(seq / "rgb.txt", lambda lines: lines[::-1] + lines[:1])
    result = invoke("info", seq, "--sort-timestamps")
    assert_recovered(result, "warning", str(seq / "rgb.txt"), "out of order: sorted", "1 duplicated")
    assert "frames        4" in result.stdout


def test_timestamps_going_backwards_in_lists_of_different_lengths_is_a_one_line_error(seq, no_taichi):
    rewrite_list(seq / "rgb.txt", lambda lines: lines[::-1])
    rewrite_list(seq / "depth.txt", lambda lines: lines[:3])
    result = invoke("info", seq)
    assert_error(result.exit_code, result.stderr, str(seq / "rgb.txt"), "pair colour and depth line by line",
                 "4 images",
                 "depth.txt 3", "--sort-timestamps", alone=False)


@pytest.mark.parametrize("name", ["rgb.txt", "groundtruth.txt", "calibration.txt"])
def test_a_utf8_byte_order_mark_at_the_start_of_a_text_file_is_ignored(seq, name):
    path = seq / name
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())  # what Windows editors write
    result = invoke("info", seq)
    assert result.exit_code == 0 and not stderr_lines(result.stderr), result.stderr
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


@pytest.mark.forked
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


@pytest.mark.forked
def test_an_unreadable_frame_mid_run_is_skipped_with_a_warning(seq, tmp_path):
    truncate(seq / "depth" / f"{STAMPS[-1]}.png")  # past the frames checked when the sequence opens
    result = fuse(seq, tmp_path / "run", "--no-eval")
    lines = stderr_lines(result.stderr)
    assert result.exit_code == 0 and "Traceback" not in result.stderr, result.stderr
    assert all(line.startswith("warning: ") for line in lines), result.stderr
    assert any(f"depth/{STAMPS[-1]}.png" in line and "frame 3 skipped" in line for line in lines), result.stderr
    assert len(data_lines(tmp_path / "run" / "traj.txt")) == 4  # it keeps its place in the trajectory


@pytest.mark.forked
def test_unreadable_frames_beyond_the_limit_stop_the_run_keeping_the_frames_done(seq, tmp_path):
    truncate(seq / "depth" / f"{STAMPS[-1]}.png")
    result = fuse(seq, tmp_path / "run", "--no-eval", "--set", "system.max_unreadable_frames=0")
    assert_error(result.exit_code, result.stderr, f"depth/{STAMPS[-1]}.png", "not a readable image",
                 alone=False)
    assert "stopped after 3 of 4 frames" in result.stderr  # the frames done are kept, resumable
    assert len(data_lines(tmp_path / "run" / "traj.txt")) == 3
    assert (tmp_path / "run" / "checkpoint" / "state.pt").is_file()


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
            *SMALL_MAPPING, "--set", f"mapping.final_iterations={final}"]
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


@pytest.mark.forked
def test_resume_refuses_an_edited_config_and_follows_a_moved_sequence(seq, tmp_path):
    import json

    run = tmp_path / "run"
    every_frame = ["--set", "mapping.keyframe_every=1", "--set", "system.checkpoint_every=1"]
    assert fuse(seq, run, "--poses", "gt", "--no-eval", *every_frame).exit_code == 0
    config = run / "config.yaml"
    original = config.read_text()
    config.write_text(original.replace("max_lead_frames: 30", "max_lead_frames: 31"))
    result = invoke("--arch", "cpu", "fuse", "--resume", run, "--no-eval")
    assert_error(result.exit_code, result.stderr, str(config), "system.max_lead_frames", "started with",
                 alone=False)
    config.write_text(original)
    moved = Path(shutil.move(seq, tmp_path / "moved"))
    result = invoke("--arch", "cpu", "fuse", "--resume", run, moved, "--no-eval")
    assert result.exit_code == 0, result.stderr
    assert json.loads((run / "run.json").read_text())["sequence"]["path"] == str(moved.resolve())
    assert invoke("--arch", "cpu", "eval", run).exit_code == 0  # finds the frames where they are now


@pytest.mark.forked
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


@pytest.mark.forked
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


@pytest.mark.forked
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
