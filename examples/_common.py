"""What the example scripts share: the output folder, running ``taichi-remix``, and the final summary."""

import argparse
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUNS = REPO / "runs" / "examples"


def parser(doc: str, frames: int, width: int, height: int | None) -> argparse.ArgumentParser:
    """The options every example takes (its docstring is the description); no --height when ``height`` is
    None (the width then sets the size)."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=frames, help="frames of the sequence (default %(default)s)")
    p.add_argument("--width", type=int, default=width, help="image width (default %(default)s)")
    if height is not None:
        p.add_argument("--height", type=int, default=height, help="image height (default %(default)s)")
    p.add_argument("--out", type=Path, default=RUNS, help="folder of the sequence and the run (default %(default)s)")
    p.add_argument("--rebuild", action="store_true", help="write the sequence again even if it is there")
    return p


def taichi_remix(*args: object) -> None:
    """Run the ``taichi-remix`` command (as ``python -m taichi_remix``), echoing it; exit if it fails."""
    words = [str(a) for a in args]
    print("$ taichi-remix " + " ".join(shlex.quote(w) for w in words), flush=True)
    code = subprocess.run([sys.executable, "-m", "taichi_remix", *words], check=False, cwd=REPO).returncode
    if code:
        sys.exit(code)


def build_sequence(seq: Path, rebuild: bool, write: Callable[[Path], None]) -> None:
    """Write the sequence ``seq`` with ``write(folder)`` unless it is there; a half-written one never is."""
    if seq.is_dir() and not rebuild:
        print(f"using the sequence in {seq} (--rebuild writes it again)")
        return
    partial = seq.with_name(seq.name + ".partial")
    for old in (partial, seq):
        if old.exists():
            shutil.rmtree(old)
    seq.parent.mkdir(parents=True, exist_ok=True)
    write(partial)
    os.replace(partial, seq)


def fuse_and_evaluate(seq: Path, run: Path, started: float) -> None:
    """``taichi-remix fuse SEQ --out RUN --preset lite --force`` (a rerun replaces the run), then
    ``taichi-remix eval RUN`` (which prints the
    metrics it writes to RUN/metrics.json), then the list of files in RUN."""
    taichi_remix("fuse", seq, "--out", run, "--preset", "lite", "--no-eval", "--force")
    taichi_remix("eval", run)
    print(f"\n{run} holds:")
    for path in sorted(p for p in run.rglob("*") if p.is_file()):
        print(f"  {path.relative_to(run)}  ({path.stat().st_size / 1024:.0f} KiB)")
    print(f"\ndone in {time.perf_counter() - started:.0f} s")
