"""Running the installed ``taichi-remix`` console script in a subprocess and watching its progress lines."""

import os
import re
import select
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest


def console_script() -> str:
    """The ``taichi-remix`` executable installed beside this Python."""
    exe = shutil.which("taichi-remix", path=str(Path(sys.executable).parent))
    assert exe, "console script taichi-remix is not installed beside this Python"
    return exe


def start_until(args: list[str], frames: int, total: int, timeout: float = 600) -> tuple[subprocess.Popen, bytes]:
    """Start ``args`` (a ``fuse`` run of ``total`` frames) and return the process, and what it wrote on
    stderr so far, once its progress lines count at least ``frames`` frames done."""
    env = {**os.environ, "TAICHI_REMIX_PROGRESS_SECONDS": "0"}  # stderr is a pipe: a progress line per frame
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    seen, deadline = b"", time.monotonic() + timeout
    while max(map(int, re.findall(rb" (\d+)/%d " % total, seen)), default=0) < frames:
        ready, _, _ = select.select([proc.stderr], [], [], max(0.0, deadline - time.monotonic()))
        chunk = os.read(proc.stderr.fileno(), 4096) if ready else b""
        if not chunk:
            proc.kill()
            pytest.fail(f"never {frames} frames before the deadline or the end: {seen.decode(errors='replace')}")
        seen += chunk
    return proc, seen
