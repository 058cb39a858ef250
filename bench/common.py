"""Helpers shared by the benchmarks: the cached synthetic sequences and peak memory."""

import os
import resource
import shutil
import sys
import tempfile
from pathlib import Path


def rss_mib() -> float:
    """Peak resident memory of this process so far (ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def synthetic(args) -> str:
    """The cached synthetic sequence of these parameters (generated on first use)."""
    from taichi_remix.synth import generate
    from taichi_remix.synth.generate import GENERATOR_VERSION

    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "taichi-remix" / "bench"
    key = (f"{args.scene}-{args.frames}f-{args.width}x{args.height}-{args.noise}-seed{args.seed}"
           f"-v{GENERATOR_VERSION}")
    path = base / key
    if (path / "groundtruth.txt").is_file():
        return str(path)
    base.mkdir(parents=True, exist_ok=True)
    print(f"generating {args.frames} synthetic frames into {path} (cached for later runs)", file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=base))
    try:
        generate(tmp, scene=args.scene, frames=args.frames, width=args.width, height=args.height,
                 noise=args.noise, seed=args.seed)
        tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return str(path)
