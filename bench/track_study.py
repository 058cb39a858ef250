"""Tracking study: ATE and ms/frame of tracker variants over several sequences, beside Open3D's
frame-to-model odometry on the same frames.

Each cell is one ``bench/track.py --worker`` run in its own process (the explicit pipeline: tracking
and fusion; Open3D's ``t.pipelines.slam.Model`` at our truncation), so a variant is a list of config
overrides and the figures are the ones ``bench/track.py`` prints. Sequences are synthetic scenes
(generated once and cached, see ``common.synthetic``) given as ``scene:seed:noise:WxH:frames``, or
folders (``FOLDER@N``: its first N frames).

    python bench/track_study.py                                  # the default study (about 30 min)
    python bench/track_study.py --seq room:0:kinect:320x240:60 --variant lite --variant "cv=tracking.constant_velocity=true"
    python bench/track_study.py --json study.json

A variant is ``name=key=value[,key=value...]`` (or a name of :data:`VARIANTS`); a value may be a list,
``s16=tracking.pixel_strides=[32,16,16]``.
"""

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

from common import require_open3d, shared_data, synthetic

HERE = Path(__file__).parent
VARIANTS = {
    "default": [],
    "refine5": ["tracking.refine_iterations=5"],
    "no-coarse": ["tracking.coarse_iterations=0"],
    "lost0.5": ["tracking.lost_point_cost=0.5"],
    "normals": ["tracking.min_normal_cos=0.3"],
    "edges": ["tracking.edge_jump=0.05"],
    "cut3m": ["tracking.max_depth=3.0"],
    "const-vel": ["tracking.constant_velocity=true"],
    "no-noise-w": ["tracking.noise_weights=false"],
    "no-photometric": ["tracking.photometric_weight=0"],
    "photometric1": ["tracking.photometric_weight=1"],
    "exact-scores": ["tracking.drop_sigmas=0"],
}
SEQUENCES = ["room:0:kinect:320x240:120", "room:2:kinect:320x240:120", "apartment:0:kinect:320x240:120",
             "apartment:2:kinect:320x240:120", "hall:0:none:320x240:120", "hall:0:kinect:320x240:120",
             str(shared_data() / "3dmatch_seq01_nvblox") + "@3"]


def resolve(spec: str) -> tuple[str, str, int]:
    """(label, folder, frames) of a sequence spec (``FOLDER[@FRAMES]`` or a synthetic scene spec)."""
    folder, _, n = spec.partition("@")
    if Path(folder).is_dir():
        return Path(folder).name + (f"@{n}" if n else ""), folder, int(n or 0)
    scene, seed, noise, size, frames = spec.split(":")
    w, h = (int(v) for v in size.split("x"))
    args = SimpleNamespace(scene=scene, seed=int(seed), noise=noise, width=w, height=h, frames=int(frames))
    return spec, synthetic(args), int(frames)


def run_cell(worker: str, folder: str, frames: int, sets: list[str], preset: str, threads: int) -> dict:
    cmd = [sys.executable, str(HERE / "track.py"), "--worker", worker, "--seq", folder, "--threads", str(threads),
           "--preset", preset, "--out", tempfile.mkdtemp(prefix="track-study-"), "--o3d-blocks", "10000",
           "--frames", str(frames or 10**9)]
    from taichi_remix.config_files import dataset_config_for
    from taichi_remix.io.sequence import detect_layout

    config = dataset_config_for(detect_layout(folder), Path(folder))
    cmd += ["--config", config] if config else []
    for item in sets:
        cmd += ["--set", item]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "TAICHI_REMIX_THREADS": str(threads)}
    out = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    if out.returncode:
        return {"error": f"exit {out.returncode}"}
    r = json.loads(out.stdout.strip().splitlines()[-1])
    return {"ate_cm": r["ate_cm"], "track_ms": r["track_ms"]["median"], "failed": r["failures"]}


def parse_variant(text: str) -> tuple[str, list[str]]:
    if text in VARIANTS:
        return text, VARIANTS[text]
    name, _, sets = text.partition("=")
    return name, [s for s in re.split(r",(?=[\w.]+=)", sets) if s]  # commas inside a value (a list) stay


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seq", action="append", help="sequence spec or folder (repeatable; default: the study's)")
    parser.add_argument("--variant", action="append", help="variant name or name=key=value,... (repeatable)")
    parser.add_argument("--preset", default="lite", choices=["full", "lite"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-open3d", action="store_true", help="skip the Open3D row")
    parser.add_argument("--json", help="write the table to this JSON file")
    args = parser.parse_args()
    if not args.no_open3d:
        require_open3d()
    variants = [parse_variant(v) for v in (args.variant or list(VARIANTS))]
    rows = {}
    for spec in args.seq or SEQUENCES:
        label, folder, frames = resolve(spec)
        cells = {name: run_cell("taichi", folder, frames, sets, args.preset, args.threads) for name, sets in variants}
        if not args.no_open3d:
            cells["Open3D"] = run_cell("open3d", folder, frames, [], args.preset, args.threads)
        rows[label] = cells
        line = "  ".join(f"{n} {fmt(c)}" for n, c in cells.items())
        print(f"{label}: {line}", file=sys.stderr, flush=True)
    names = [n for n, _ in variants] + ([] if args.no_open3d else ["Open3D"])
    print(f"ATE cm (tracking ms/frame, median), preset {args.preset}, {args.threads} threads; "
          f"variants: " + "; ".join(f"{n} = {' '.join(s) or 'the defaults'}" for n, s in variants))
    print(f"{'sequence':<34}" + "".join(f"{n:>16}" for n in names))
    for label, cells in rows.items():
        print(f"{label:<34}" + "".join(f"{fmt(cells[n]):>16}" for n in names))
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": args.preset, "variants": dict(variants), "rows": rows},
                                              indent=1) + "\n", encoding="utf-8")


def fmt(cell: dict) -> str:
    if "error" in cell:
        return cell["error"]
    ate = "n/a" if cell["ate_cm"] is None else f"{cell['ate_cm']:.2f}"
    flag = f"!{cell['failed']}" if cell.get("failed") else ""
    return f"{ate}{flag} ({cell['track_ms']:.0f})"


if __name__ == "__main__":
    main()
