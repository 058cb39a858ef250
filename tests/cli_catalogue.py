"""What the CLI catalogue of mistakes shares (``test_bad_input.py``: found when the sequence is opened;
``test_run_faults.py``: found while running): the tiny synthetic sequence, running ``fuse`` through the
real CLI, and the checks that an error is one line and a recovery one warning or notice.

Every case ends either in one line on stderr, ``taichi-remix: error: <file>: <problem>``, with exit code 2,
or in a documented recovery announced by a one-line warning or notice; none prints a traceback.
"""

from pathlib import Path

from click.testing import CliRunner
from taichi_remix.cli.main import cli

from taichi_remix.synth import generate

W, H, FRAMES = 48, 36, 4
STAMPS = [f"{1.0 + i / 30.0:.6f}" for i in range(FRAMES)]  # the generator's timestamps (30 fps)


def tiny_sequence(folder: Path) -> Path:
    """The catalogue's tiny synthetic TUM-layout sequence (W x H, FRAMES frames) written into ``folder``."""
    return generate(folder, frames=FRAMES, width=W, height=H)


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def fuse(seq: Path, out: Path, *extra):
    return invoke("--arch", "cpu", "fuse", seq, "--out", out, "--residual", "off", *extra)


def stderr_lines(stderr: str) -> list[str]:
    """The non-blank lines of stderr as a terminal shows them (a progress bar redraws itself after '\\r'),
    without the ``progress:`` lines that stand in for the bar when stderr is not a terminal."""
    shown = (line.rsplit("\r", 1)[-1].strip() for line in stderr.split("\n"))
    return [line for line in shown if line and not line.startswith("progress: ")]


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
