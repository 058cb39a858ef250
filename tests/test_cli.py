"""The command line end to end: version, info on the real fixtures, synth + info, one-line errors."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from taichi_remix import __version__
from taichi_remix.cli.main import cli

REPO = Path(__file__).resolve().parents[1]


def invoke(*args: str):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def info_rows(output: str) -> dict[str, str]:
    return {m.group(1): m.group(2) for m in re.finditer(r"^(\w[\w ]*?)\s{2,}(.*)$", output, re.M)}


def assert_one_line_error(result, *words: str):
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("taichi-remix: error: "), result.stderr
    for word in words:
        assert word in lines[0], lines[0]


def test_version_and_help():
    result = invoke("--version")
    assert result.exit_code == 0 and __version__ in result.output
    result = invoke("--help")
    assert result.exit_code == 0 and "synth" in result.output and "info" in result.output
    for command in ("fuse", "eval", "info", "synth", "config"):  # plain text, no reStructuredText markup
        text = invoke(command, "--help").output
        assert "``" not in text and ":func:" not in text and ":class:" not in text, text
    text = invoke("fuse", "--help").output
    headings = [line for line in text.splitlines() if line.endswith(":") and not line.startswith(" ")]
    assert headings[-5:] == ["Input:", "Method:", "Output:", "Evaluation:", "Other options:"], headings
    rows = [text.index(f"\n  {option} ") for option in ("--max-frames", "--poses", "--out", "--gt-mesh")]
    assert rows == sorted(rows), rows


@pytest.mark.parametrize("sub", ["", "office0"])
def test_info_on_replica_fixture(shared_data, sub):
    result = invoke("info", shared_data / "replica_office0_nvblox" / sub)
    assert result.exit_code == 0, result.output
    rows = info_rows(result.stdout)
    assert rows["layout"] == "replica" and rows["frames"] == "4" and rows["resolution"] == "1200x680"
    assert rows["intrinsics"] == "fx=600 fy=600 cx=599.5 cy=339.5"
    assert rows["ground truth"].startswith("yes (4 of 4")


def test_info_on_3dmatch_fixture(shared_data):
    result = invoke("info", shared_data / "3dmatch_seq01_nvblox")
    assert result.exit_code == 0, result.output
    rows = info_rows(result.stdout)
    assert rows["layout"] == "3dmatch" and rows["frames"] == "5" and rows["resolution"] == "640x480"
    assert rows["intrinsics"] == "fx=570.342 fy=570.342 cx=320 cy=240"
    assert rows["ground truth"].startswith("yes (5 of 5")
    median = float(re.search(r"median ([\d.]+) m", rows["depth"]).group(1))
    assert 0.5 < median < 5.0


def test_synth_then_info(tmp_path):
    seq = tmp_path / "seq"
    result = invoke("synth", seq, "--frames", 6, "--width", 64, "--height", 48, "--noise", "kinect")
    assert result.exit_code == 0, result.output
    rows = info_rows(invoke("info", seq).stdout)
    assert rows["layout"] == "tum" and rows["frames"] == "6" and rows["resolution"] == "64x48"
    assert rows["ground truth"] == "yes (6 of 6 frames)"
    assert rows["intrinsics"] == "fx=52.5 fy=52.5 cx=31.5 cy=23.5"
    # --force replaces an earlier synthetic sequence, and only that.
    assert invoke("synth", seq, "--frames", 2, "--width", 32, "--height", 24, "--force").exit_code == 0
    assert info_rows(invoke("info", seq).stdout)["frames"] == "2"
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    assert_one_line_error(invoke("synth", other, "--frames", 2, "--force"), "only an earlier synthetic")
    assert (other / "notes.txt").exists()


def test_info_selection_flags(shared_data):
    result = invoke("info", shared_data / "3dmatch_seq01_nvblox", "--start", 1, "--stride", 2)
    assert info_rows(result.stdout)["frames"] == "2"


def test_user_mistakes_are_one_line_with_exit_code_2(tmp_path):
    assert_one_line_error(invoke("info", tmp_path / "absent"), "absent")
    (tmp_path / "empty").mkdir()
    assert_one_line_error(invoke("info", tmp_path / "empty"), "unknown layout")
    assert_one_line_error(invoke("info", tmp_path, "--stride", 0), "--stride")
    assert_one_line_error(invoke("info", tmp_path, "--intrinsics", "1,2,3"), "fx,fy,cx,cy")
    assert_one_line_error(invoke("synth", tmp_path / "s", "--scene", "castle"), "unknown scene 'castle'")
    assert_one_line_error(invoke("config", "--set", "tracking.iteratons=3"), "tracking.iteratons")
    assert_one_line_error(invoke("nonsense"), "nonsense")
    assert_one_line_error(invoke("--arch", "tpu", "backend"), "tpu")


def test_config_command_prints_resolved_values():
    result = invoke("config", "--preset", "lite", "--config", "building", "--set", "ba.mode=tba")
    assert result.exit_code == 0
    assert "  iterations: 11" in result.output and "  mode: tba" in result.output
    assert "  size: [14.0, 14.0, 6.0]" in result.output


def test_installed_console_script_never_prints_a_traceback(tmp_path):
    exe = shutil.which("taichi-remix", path=str(Path(sys.executable).parent))
    assert exe, "console script taichi-remix is not installed beside this Python"
    proc = subprocess.run([exe, "info", str(tmp_path / "nowhere")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_a_log_gets_progress_lines_and_quiet_runs_say_only_their_results(tmp_path):
    from taichi_remix.synth import generate

    seq = generate(tmp_path / "seq", frames=4, width=48, height=36)
    fuse = ("--arch", "cpu", "fuse", seq, "--residual", "off", "--poses", "gt", "--no-eval", "--out")
    result = invoke(*fuse, tmp_path / "run")  # stderr is not a terminal here: lines, not a redrawn bar
    assert result.exit_code == 0 and "\r" not in result.stderr, result.stderr
    assert re.search(r"^progress: fuse 4/4 frames, [\d.]+ frames/s", result.stderr, re.M), result.stderr
    quiet = invoke("-q", *fuse, tmp_path / "quiet")
    assert quiet.exit_code == 0 and quiet.stderr == "", quiet.stderr
    assert "wrote " in quiet.stdout
    assert_one_line_error(invoke("-q", "-v", "backend"), "contradict")


def test_stdout_holds_results_only_and_verbose_shows_taichi_starting(tmp_path):
    exe = shutil.which("taichi-remix", path=str(Path(sys.executable).parent))
    env = {**os.environ, "TAICHI_REMIX_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run([exe, "-v", "--arch", "cpu", "--threads", "1", "backend"], capture_output=True, text=True,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    assert len(proc.stdout.splitlines()) == 1 and proc.stdout.startswith("arch cpu"), proc.stdout  # no banner
    assert re.search(r"^debug: taichi 1\.\d+\.\d+: \[Taichi\] Starting on arch=", proc.stderr, re.M), proc.stderr


def test_nn_and_cli_install_inside_the_package_only(tmp_path):
    code = ("import importlib.util as u, taichi_remix.nn, taichi_remix.cli.main; "
            "print(u.find_spec('nn'), u.find_spec('cli'))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["None", "None"]


def test_ci_runs_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    commands = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
    test_command = next(c for c in commands if "pytest" in c)
    assert test_command in (REPO / ".ci" / "run").read_text()


def test_every_package_folder_is_listed_for_installation():
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "taichi_remix").rglob("__init__.py")}
    folders |= {"taichi_remix.nn", "taichi_remix.cli"}
    assert folders == listed
