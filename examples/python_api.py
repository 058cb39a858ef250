"""Reconstruct a synthetic room through the Python API instead of the CLI, then fuse the same frames at
their ground-truth poses and compare.

    python examples/python_api.py [--frames 30 --width 160 --height 120] [--residual off]

Writes the sequence into runs/examples/python_api-seq (``taichi_remix.synth``), then the tracked run's
mesh.ply and traj.txt into runs/examples/python_api, and prints the ATE, the tracking health and the
timings the run returned.
"""

import argparse
import time
from pathlib import Path

import numpy as np

import taichi_remix as tr
from taichi_remix.synth import generate

RUNS = Path(__file__).resolve().parents[1] / "runs" / "examples"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--residual", choices=["on", "off"], default="on", help="learn the mixed field (default on)")
    args = p.parse_args()
    started = time.perf_counter()
    out, seq_dir = RUNS / "python_api", RUNS / "python_api-seq"
    if not seq_dir.is_dir():
        generate(seq_dir, frames=args.frames, width=args.width, height=args.height, noise="none")

    seq = tr.open_sequence(seq_dir)
    cfg = tr.load_config("lite", "synthetic_exact", [f"residual.enabled={args.residual == 'on'}"])
    result = tr.Reconstruction(cfg).run(seq)  # tracked; Taichi starts on the first Reconstruction
    truth = tr.ate(result.timestamps, result.poses, seq.timestamps, np.array([r.gt_pose for r in seq.records]))
    print(f"tracked {len(result.timestamps)} frames in {result.wall_s:.1f} s ({result.frames_per_s:.2f} frames/s), "
          f"{len(result.flagged)} untracked, ATE {100 * truth.rmse:.2f} cm")

    out.mkdir(parents=True, exist_ok=True)
    result.mesh.save(out / "mesh.ply")
    tr.write_tum(out / "traj.txt", result.timestamps, result.poses)
    print(f"wrote {out / 'mesh.ply'} ({len(result.mesh.faces)} faces) and {out / 'traj.txt'}")

    at_truth = tr.Reconstruction(cfg, poses="gt").run(seq)  # the same frames fused at their true poses
    print(f"fused at the ground truth: {len(at_truth.mesh.faces)} faces in {at_truth.wall_s:.1f} s; "
          f"example done in {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
