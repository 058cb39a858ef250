"""End to end on the CPU: ``taichi-remix fuse`` (lite and full, mapping and BA on) against Open3D's
frame-to-model pipeline, on the same frames in the same run.

Each system runs in its own process with the same thread count: ``fuse --preset P --no-eval`` (the
command a user runs, with its mapping process, warm-up and final mapping pass), and Open3D's dense-SLAM
model as ``bench/track.py`` runs it (ray cast, point-to-plane odometry, integration at our voxel size),
which also writes its mesh, twice: at its own default truncation (8 voxels; the headline row the ratios
divide by) and at ours. Every run folder is then scored by ``taichi-remix eval`` with the same culling, so
the trajectories and meshes are measured alike: against the sequence's gt_mesh.ply, or on real frames
without one against a TSDF that Open3D fuses at the reference poses (``--reference fused``; 1 cm voxels,
every observed voxel kept). That reference is Open3D's own integrator at its own truncation, so it
favours Open3D's mesh; ``--reference points`` scores against the depth pixels themselves instead, placed
at the reference poses, one per 1 cm cube. Then every run and the reference read a copy of the sequence whose depth
stops at ``--max-depth`` (6 m: where both systems cut), so the reference holds what the systems could
fuse and the culling keeps what they saw. Prints wall time per frame (taichi-remix: from the first frame
to the end of the final mapping pass, i.e. before meshing; Open3D: its per-frame total), the ratio to
Open3D at its defaults, ATE, the mesh's accuracy, completion and F1 at 5 cm, and peak memory. Our wall time
includes reading the frames (a thread decodes them beside the run), Open3D's per-frame total does not, so
a last line gives Open3D's loop with its frames read from disk (by our reader, then converted to Open3D
images: about 1 ms a 640x480 frame that Open3D's own reader would not spend), and our ratios to that.

    python bench/online.py                                  # 300 frames of a 640x480 room, Kinect noise
    python bench/online.py --frames 60 --width 320 --height 240 --presets lite
    python bench/online.py --seq ../shared/data/3dmatch_seq01_nvblox --frames 3 --presets lite
    python bench/online.py --seq ../shared/data/3dmatch_seq01_nvblox --frames 3 --presets lite --reference points
    python bench/online.py --presets lite --set mapping.final_iterations=50    # a config variant
    python bench/online.py --rounds 3          # then two more timing rounds, and the median ratios

On a short sequence the warm-up (100 steps in lite, 200 in full) and the final pass (100 steps) dominate
taichi-remix's time per frame; they are paid once per run.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import depth_cut, fused_reference, points_reference, require_open3d, synthetic
from track import OPEN3D_TRUNC

BENCH = Path(__file__).resolve().parent


def _run(cmd: list[str], env: dict) -> float:
    """Run a command (its output to our stderr); its wall seconds."""
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=sys.stderr)
    return time.perf_counter() - t0


def _evaluate(folder: Path, seq: str, reference: Path | None, env: dict) -> dict:
    gt_mesh = ["--gt-mesh", str(reference)] if reference else []
    _run([sys.executable, "-m", "taichi_remix", "eval", str(folder), "--gt", seq, "--render-every", "1000000"]
         + gt_mesh, env)
    return json.loads((folder / "metrics.json").read_text())


def _open3d(seq: str, args, config: str, folder: Path, mesh_weight: float, trunc_voxels: float,
            env: dict) -> dict:
    """Open3D's frame-to-model run of ``bench/track.py`` (its JSON summary) at ``trunc_voxels`` (0: ours),
    its trajectory and run record in ``folder`` for ``eval``."""
    track = subprocess.run([sys.executable, str(BENCH / "track.py"), "--worker", "open3d", "--seq", seq,
                            "--frames", str(args.frames), "--threads", str(args.threads), "--preset", "full",
                            "--config", config, "--out", str(folder), "--mesh", str(folder / "mesh.ply"),
                            "--o3d-blocks", "10000", "--o3d-mesh-weight", str(mesh_weight),
                            "--trunc-voxels", str(trunc_voxels)],
                           check=True, env=env, capture_output=True, text=True)
    o3d = json.loads(track.stdout.strip().splitlines()[-1])
    os.replace(o3d["trajectory"], folder / "traj.txt")
    from taichi_remix.run_folder import RunFolder

    options = {"dataset": None, "intrinsics": None, "depth_scale": None, "start": 0, "stride": 1,
               "max_frames": args.frames, "tolerance": 0.02}
    RunFolder(folder).write_record(Path(seq), options, command="open3d frame-to-model")  # for eval
    return o3d


def _row(name: str, ms: float, metrics: dict, rss: float, ref_ms: float | None) -> str:
    mesh = metrics.get("mesh", {}).get("mesh.ply", {})
    ate = metrics.get("trajectory", {}).get("traj.txt", {}).get("ate", {}).get("rmse_m")

    def cm(v):
        return f"{100 * v:.2f}" if v is not None else "n/a"

    ratio = f"{ms / ref_ms:.2f}" if ref_ms else "1.00"
    return (f"{name:14s} {ms:10.0f} {ratio:>6s} {cm(ate):>7s} {cm(mesh.get('accuracy_m')):>8s} "
            f"{cm(mesh.get('completion_m')):>9s} {mesh.get('f1', float('nan')):6.3f} {rss:9.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", help="RGB-D sequence with ground truth (default: a cached synthetic room)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--noise", default="kinect")
    ap.add_argument("--scene", default="room")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--presets", nargs="+", default=["lite", "full"], choices=["lite", "full"])
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a config override of every taichi-remix run (repeatable)")
    ap.add_argument("--out", help="folder for the run folders (default: a new temporary folder)")
    ap.add_argument("--reference", choices=["auto", "fused", "points"], default="auto",
                    help="surface the meshes are scored against: the sequence's gt_mesh.ply (auto, when it has "
                         "one), a TSDF fused at the reference poses (fused; auto without gt_mesh.ply) or the "
                         "depth pixels placed at the reference poses, 1 cm apart (points: shaped by no method)")
    ap.add_argument("--max-depth", type=float, default=6.0,
                    help="with a fused reference: depth cut-off of the sequence copy all systems read (metres)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="timing rounds: after the scored one, Open3D (at its defaults) and each preset run again "
                         "in turn, unscored, and each round's ratios and their medians are printed (a shared "
                         "machine's speed drifts between runs)")
    args = ap.parse_args()
    require_open3d()

    seq = args.seq or synthetic(args)
    out = Path(args.out or tempfile.mkdtemp(prefix="taichi-remix-online-")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "TAICHI_REMIX_THREADS": str(args.threads)}
    if os.getloadavg()[0] > 0.5:
        print(f"warning: load average {os.getloadavg()[0]:.1f} before the run: other processes skew the times",
              file=sys.stderr)

    from taichi_remix.config_files import dataset_config_for
    from taichi_remix.io.sequence import detect_layout

    reference = None
    if args.reference == "points":
        seq = depth_cut(seq, args.frames, args.max_depth, out / "sequence")
        reference = points_reference(seq, args.frames, out / "reference_points.ply")
    elif args.reference == "fused" or not (Path(seq) / "gt_mesh.ply").is_file():
        seq = depth_cut(seq, args.frames, args.max_depth, out / "sequence")
        reference = fused_reference(seq, args.frames, out / "reference.ply", max_depth=args.max_depth)
    config = dataset_config_for(detect_layout(seq), Path(seq)) or "full"  # Open3D at our voxel size
    # Open3D keeps voxels of weight > 3 (its default), none of a model of 3 frames: short ones keep all
    o3d_weight = 3.0 if args.frames > 10 else 0.5
    rows, o3d_ms, o3d_loop_ms, ours = [], None, None, {}
    for label, trunc in ((f"Open3D tr {OPEN3D_TRUNC:g}", OPEN3D_TRUNC), ("Open3D tr ours", 0.0)):
        o3d_dir = out / ("open3d" if trunc else "open3d-our-trunc")
        o3d_dir.mkdir(exist_ok=True)
        o3d = _open3d(seq, args, config, o3d_dir, o3d_weight, trunc, env)
        ms = _open3d_ms(o3d)
        rows.append(_row(label, ms, _evaluate(o3d_dir, seq, reference, env), o3d["peak_rss_mib"], o3d_ms))
        o3d_ms = o3d_ms or ms  # the headline: Open3D at its own default truncation
        o3d_loop_ms = o3d_loop_ms or 1e3 * o3d["loop_s"] / o3d["frames"]

    for preset in args.presets:
        folder = out / preset
        _fuse(seq, args, preset, folder, env)
        metrics = _evaluate(folder, seq, reference, env)  # keeps the run entry fuse wrote: wall time, frames, memory
        run = metrics["run"]
        ms = 1e3 * run["wall_s"] / run["frames"]
        rows.append(_row(f"taichi {preset}", ms, metrics, run["peak_rss_mib"], o3d_ms))
        ours[preset] = ms

    rounds = {"Open3D": [o3d_ms], **{preset: [ms] for preset, ms in ours.items()}}
    for r in range(1, args.rounds):
        o3d_dir = out / f"round{r}" / "open3d"
        o3d_dir.mkdir(parents=True)
        rounds["Open3D"].append(_open3d_ms(_open3d(seq, args, config, o3d_dir, o3d_weight, OPEN3D_TRUNC, env)))
        for preset in args.presets:
            folder = out / f"round{r}" / preset
            _fuse(seq, args, preset, folder, env)
            run = json.loads((folder / "metrics.json").read_text())["run"]
            rounds[preset].append(1e3 * run["wall_s"] / run["frames"])

    kind = "the depth pixels at" if args.reference == "points" else "a TSDF fused at"
    against = (f"{kind} the reference poses ({reference}; depth cut at {args.max_depth:g} m)"
               if reference else "gt_mesh.ply")
    print(f"{o3d['frames']} frames of {seq}; {args.threads} threads; meshes against {against}, culled by every "
          f"5th frame, F1 at 5 cm; Open3D's mesh: voxels of weight > {o3d_weight:g}")
    print(f"{'system':14s} {'ms/frame':>10s} {'ratio':>6s} {'ATE cm':>7s} {'acc cm':>8s} {'comp cm':>9s} "
          f"{'F1':>6s} {'RSS MiB':>9s}")
    print("\n".join(rows))
    # taichi-remix's wall time includes reading the frames (a thread decodes them beside the run); Open3D's
    # per-frame total above does not: its loop with the frames read from disk, for the same measure
    print(f"Open3D tr {OPEN3D_TRUNC:g} with its frames read in the loop: {o3d_loop_ms:.0f} ms/frame; ratio to it: "
          + ", ".join(f"{preset} {ms / o3d_loop_ms:.2f}" for preset, ms in ours.items()))
    if args.rounds > 1:
        print(f"{args.rounds} timing rounds (Open3D tr {OPEN3D_TRUNC:g}, then each preset, in turn), ms/frame: Open3D "
              + " ".join(f"{ms:.0f}" for ms in rounds["Open3D"]))
        for preset in args.presets:
            ratios = [ms / ref for ms, ref in zip(rounds[preset], rounds["Open3D"])]
            print(f"  {preset}: " + " ".join(f"{ms:.0f}" for ms in rounds[preset]) + "; ratios "
                  + " ".join(f"{q:.2f}" for q in ratios) + f"; median {float(np.median(ratios)):.2f}")
    print(f"run folders: {out}")


def _open3d_ms(o3d: dict) -> float:
    """Open3D's mean per-frame total (ms) from ``bench/track.py``'s summary."""
    return o3d["total_ms"]["mean"] if o3d["total_ms"]["n"] else float(np.mean(o3d["per_frame_total_ms"]))


def _fuse(seq: str, args, preset: str, folder: Path, env: dict) -> None:
    """``taichi-remix fuse --preset P --no-eval`` of the bench's frames into ``folder`` (its metrics.json holds
    the run's wall time)."""
    _run([sys.executable, "-m", "taichi_remix", "--threads", str(args.threads), "fuse", seq, "--out", str(folder),
          "--preset", preset, "--no-eval", "--max-frames", str(args.frames), "--force",
          *(item for o in args.set for item in ("--set", o))], env)


if __name__ == "__main__":
    main()
