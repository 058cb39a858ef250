"""Camera tracking time, accuracy and peak memory: taichi-remix's tracker vs Open3D's frame-to-model odometry.

Both track the same frames, the first placed at its ground truth: taichi-remix runs its explicit pipeline
(randomized search against the moving volume, then fusion); Open3D runs its own dense-SLAM model
(``t.pipelines.slam.Model``, as in ``examples/python/t_reconstruction_system/dense_slam.py``): ray-cast
the VoxelBlockGrid at the previous pose, multi-scale point-to-plane RGB-D odometry against it, integrate.
Same voxel size and thread count; Open3D runs twice, at its own default truncation (8 voxels, the
headline row) and at ours (the config's moving volume); each runs in its own
subprocess so that peak memory (max RSS) is its own. Per-frame times leave out the first frame (placed,
not tracked) and the next two (kernel compilation); "track" is the tracking alone (Open3D: ray cast +
odometry), "total" the whole per-frame step including fusion. ATE is the RMSE after rigid alignment.
Prints both side by side with their ratios (taichi / Open3D: below 1 is faster / more accurate), writes
both trajectories (TUM format) and the ground truth to ``--out``.

    python bench/track.py                                   # 300 frames of a 640x480 synthetic room, Kinect noise
    python bench/track.py --frames 30 --width 320 --height 240
    python bench/track.py --seq path/to/sequence --frames 500 --json track.json --out traj/
    python bench/track.py --preset lite --set tracking.iterations=8

Open3D's peak RSS includes its hash map's pre-allocated capacity (``--o3d-blocks``, grown by rehashing
when exceeded): about 6 MiB per 1000 blocks of 8^3 voxels. Without ``--seq`` the synthetic sequence
is generated once and cached in ``$XDG_CACHE_HOME/taichi-remix/bench/`` (``~/.cache`` by default),
keyed by its parameters.
"""

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import require_open3d, rss_mib, synthetic

SKIP = 2
"""Tracked frames left out of the time statistics (kernels compile on the first tracked frame)."""
DEPTH_SCALE = 1000.0  # Open3D input depth: uint16 millimetres
DEPTH_MIN, DEPTH_MAX = 0.1, 6.0  # Open3D ray-cast / odometry / integration depth range, metres
BLOCK_RESOLUTION = 8
OPEN3D_TRUNC = 8.0
"""Open3D's own default truncation in voxels (``slam.Model``'s ``trunc_voxel_multiplier``): its headline row."""


def load_cfg(args):
    from taichi_remix.config_files import load_config

    return load_config(preset=args.preset, config=args.config, overrides=args.set)


def stats(ms: list[float]) -> dict:
    """Median and mean of the per-frame times after the warm-up frames."""
    kept = ms[SKIP:]
    if not kept:
        return {"median": float("nan"), "mean": float("nan"), "n": 0}
    return {"median": float(np.median(kept)), "mean": float(np.mean(kept)), "n": len(kept)}


def progress(name: str, i: int, n: int, track_ms: float) -> None:
    if i % 25 == 0 or i == n - 1:
        print(f"  {name}: frame {i + 1}/{n}, track {track_ms:.0f} ms", file=sys.stderr, flush=True)


def run_taichi(args, cfg, seq) -> dict:
    """ExplicitPipeline over the frames; per-frame tracking ms (its own) and process() wall clock."""
    from taichi_remix.backend import init_backend

    init_backend("cpu", threads=args.threads)
    from taichi_remix.pipeline import ExplicitPipeline

    pipe = ExplicitPipeline.from_config(cfg)
    rss_start = rss_mib()
    track, total = [], []
    for i, frame in enumerate(seq):
        t0 = time.perf_counter()
        tracked = pipe.process(frame)
        elapsed = 1e3 * (time.perf_counter() - t0)
        if i > 0:
            track.append(tracked.track_ms)
            total.append(elapsed)
        progress("taichi-remix", i, len(seq), tracked.track_ms)
    return {"stamps": pipe.timestamps.tolist(), "poses": pipe.poses, "track_ms": track, "total_ms": total,
            "failures": len(pipe.flagged()), "rss_start_mib": rss_start}


def run_open3d(args, cfg, seq) -> dict:
    """Open3D's dense-SLAM model: ray cast at the previous pose, point-to-plane odometry, integrate."""
    import open3d as o3d
    import open3d.core as o3c

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    if hasattr(o3d.utility, "set_max_threads"):  # TBB: OMP_NUM_THREADS alone does not bound it
        o3d.utility.set_max_threads(args.threads)
    device = o3c.Device("CPU:0")
    voxel = cfg.moving_volume.voxel_size
    trunc = args.trunc_voxels or cfg.moving_volume.trunc_voxels
    intr = seq.intrinsics
    K = o3c.Tensor(np.asarray(intr.K, dtype=np.float64))
    criteria = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(n) for n in (6, 3, 1)]
    method = o3d.t.pipelines.odometry.Method.PointToPlane
    first = seq.records[0].gt_pose
    pose = np.array(first if first is not None else np.eye(4), dtype=np.float64)
    model = o3d.t.pipelines.slam.Model(voxel, BLOCK_RESOLUTION, args.o3d_blocks, o3c.Tensor(pose), device)
    input_frame = o3d.t.pipelines.slam.Frame(intr.height, intr.width, K, device)
    raycast_frame = o3d.t.pipelines.slam.Frame(intr.height, intr.width, K, device)
    rss_start = rss_mib()
    stamps, poses, track, total, fitness = [], [], [], [], []
    failures, errors = 0, []
    loop_start = time.perf_counter()
    for i, frame in enumerate(seq):
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(frame.depth * DEPTH_SCALE).astype(np.uint16)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.rgb)))
        t0 = time.perf_counter()
        input_frame.set_data_from_image("depth", depth)
        input_frame.set_data_from_image("color", color)
        ok = True
        if i > 0:
            try:
                model.synthesize_model_frame(raycast_frame, DEPTH_SCALE, DEPTH_MIN, DEPTH_MAX, trunc, False)
                result = model.track_frame_to_model(input_frame, raycast_frame, DEPTH_SCALE, DEPTH_MAX, 0.07,
                                                    method, criteria)
                delta = result.transformation.cpu().numpy()
                if not np.all(np.isfinite(delta)):
                    raise RuntimeError("non-finite odometry transformation")
                pose = pose @ delta
                fitness.append(float(result.fitness))
            except RuntimeError as e:  # Open3D reports failures (e.g. no correspondences) as RuntimeError
                ok = False
                failures += 1
                if len(errors) < 5:
                    text = " ".join(re.sub(r"\x1b\[[0-9;]*m", "", str(e)).split())
                    errors.append(f"frame {i}: {re.sub(r'^.*?[.]cpp:[0-9]+: ', '', text)[:200]}")
            t1 = time.perf_counter()
        if ok:  # a failed frame keeps the previous pose and is not fused (as taichi-remix does)
            model.update_frame_pose(i, o3c.Tensor(pose))
            model.integrate(input_frame, DEPTH_SCALE, DEPTH_MAX, trunc)
        t2 = time.perf_counter()
        if i > 0:
            track.append(1e3 * (t1 - t0))
            total.append(1e3 * (t2 - t0))
        stamps.append(frame.timestamp)
        poses.append(pose.copy())
        progress("Open3D", i, len(seq), track[-1] if track else 0.0)
    loop_s = time.perf_counter() - loop_start  # with the frames read from disk, as taichi-remix's wall time
    if args.mesh:  # the model's mesh, for bench/online.py's evaluation (not timed)
        import trimesh

        mesh = model.voxel_grid.extract_triangle_mesh(weight_threshold=args.o3d_mesh_weight).to_legacy()
        if len(mesh.triangles) == 0:
            print(f"Open3D's model holds no surface of weight {args.o3d_mesh_weight} yet: no {args.mesh}",
                  file=sys.stderr)
        else:
            colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8)
            trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), vertex_colors=colors,
                            process=False).export(args.mesh)
    return {"stamps": stamps, "poses": np.array(poses), "track_ms": track, "total_ms": total,
            "failures": failures, "errors": errors, "rss_start_mib": rss_start,
            "fitness_median": float(np.median(fitness)) if fitness else None,
            "blocks": int(model.get_hashmap().size()), "loop_s": loop_s}


def worker(args) -> None:
    from taichi_remix.eval.ate import ate
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.io.trajectory import write_tum

    cfg = load_cfg(args)
    seq = open_sequence(args.seq, max_frames=args.frames)
    run = run_taichi if args.worker == "taichi" else run_open3d
    t0 = time.perf_counter()
    r = run(args, cfg, seq)
    wall = time.perf_counter() - t0
    name = "taichi-remix" if args.worker == "taichi" else f"open3d-trunc{args.trunc_voxels or 'ours'}"
    Path(args.out).mkdir(parents=True, exist_ok=True)
    traj = Path(args.out) / f"{name}.txt"
    write_tum(traj, np.asarray(r["stamps"]), r["poses"])
    gt = [(rec.timestamp, rec.gt_pose) for rec in seq.records if rec.gt_pose is not None]
    ate_cm = None
    if len(gt) >= 3:
        res = ate(np.asarray(r["stamps"]), r["poses"], np.array([t for t, _ in gt]), np.array([p for _, p in gt]))
        ate_cm = 100 * res.rmse
    out = {k: v for k, v in r.items() if k not in ("stamps", "poses", "track_ms", "total_ms")}
    out.update(track_ms=stats(r["track_ms"]), total_ms=stats(r["total_ms"]), ate_cm=ate_cm,
               peak_rss_mib=rss_mib(), frames=len(seq), size=f"{seq.intrinsics.width}x{seq.intrinsics.height}",
               voxel=cfg.moving_volume.voxel_size,
               trunc_voxels=(args.trunc_voxels if args.worker == "open3d" and args.trunc_voxels
                             else cfg.moving_volume.trunc_voxels),
               wall_s=wall, trajectory=str(traj), per_frame_track_ms=r["track_ms"],
               per_frame_total_ms=r["total_ms"])
    print(json.dumps(out))


def fmt(v, spec: str = ".1f") -> str:
    return "n/a" if v is None or math.isnan(v) else format(v, spec)


def ratio_value(a, b) -> float | None:
    return None if a is None or b is None or not b or math.isnan(a) or math.isnan(b) else a / b


def ratio(a, b) -> str:
    r = ratio_value(a, b)
    return "n/a" if r is None else f"{r:.2f}"


def report(args, t: dict, o: dict, d: dict) -> None:
    """The table: taichi-remix, Open3D at its own truncation (``d``, the headline) and at ours (``o``)."""
    n = t["track_ms"]["n"]
    print(f"{t['frames']} frames of {t['size']} from {args.seq}; voxel {t['voxel'] * 100:g} cm, "
          f"truncation {t['trunc_voxels']:g} voxels, {args.threads} threads, config {args.config_name}, "
          f"preset {args.preset}")
    print(f"times per frame over the last {n} tracked frames (first frame placed at ground truth, "
          f"next {SKIP} left out): median (mean)")
    head = (f"{'':>20} {'track ms/frame':>18} {'total ms/frame':>18} {'ATE cm':>8} {'peak RSS MiB':>13} "
            f"{'failed':>7}")
    print(head)
    rows = (("taichi-remix", t), (f"Open3D trunc {d['trunc_voxels']:g}", d), (f"Open3D trunc {o['trunc_voxels']:g}", o))
    for label, r in rows:
        cells = [f"{fmt(r[k]['median'])} ({fmt(r[k]['mean'])})" for k in ("track_ms", "total_ms")]
        print(f"{label:>20} {cells[0]:>18} {cells[1]:>18} {fmt(r['ate_cm'], '.2f'):>8} "
              f"{r['peak_rss_mib']:>13.0f} {r['failures']:>7}")
    for label, r in rows[1:]:
        cells = [f"{ratio(t[k]['median'], r[k]['median'])} ({ratio(t[k]['mean'], r[k]['mean'])})"
                 for k in ("track_ms", "total_ms")]
        print(f"{'ratio to ' + label[7:]:>20} {cells[0]:>18} {cells[1]:>18} {ratio(t['ate_cm'], r['ate_cm']):>8} "
              f"{ratio(t['peak_rss_mib'], r['peak_rss_mib']):>13}")
    print(f"RSS before the first frame (imports, setup): taichi-remix {t['rss_start_mib']:.0f} MiB, "
          f"Open3D {o['rss_start_mib']:.0f} MiB; Open3D blocks {o['blocks']}, "
          f"median odometry fitness {fmt(o['fitness_median'], '.3f')}")
    for e in o.get("errors", []):
        print(f"Open3D tracking failure: {e}")
    print(f"trajectories (TUM): {Path(t['trajectory']).parent}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seq", help="RGB-D sequence with ground-truth poses (default: cached synthetic room)")
    parser.add_argument("--frames", type=int, default=300, help="frames to track (default 300)")
    parser.add_argument("--width", type=int, default=640, help="synthetic image width (default 640)")
    parser.add_argument("--height", type=int, default=480, help="synthetic image height (default 480)")
    parser.add_argument("--noise", default="kinect", help="synthetic depth noise: kinect or none (default kinect)")
    parser.add_argument("--scene", default="room", help="synthetic scene (default room)")
    parser.add_argument("--seed", type=int, default=0, help="synthetic sequence seed (default 0)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads of each system (default 2)")
    parser.add_argument("--preset", default="full", choices=["full", "lite"], help="taichi-remix preset")
    parser.add_argument("--config", help="taichi-remix config name or YAML (default: the one suiting the "
                        "sequence, synthetic for generated ones)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override section.key=value (repeatable)")
    parser.add_argument("--o3d-blocks", type=int, default=10_000,
                        help="initial voxel-block capacity of Open3D's hash map (grows by rehashing; the "
                        "pre-allocated capacity, 12 B x 512 voxels per block, dominates Open3D's RSS; "
                        "default 10000, the slam.Model default)")
    parser.add_argument("--json", help="write every figure (and per-frame times) to this JSON file")
    parser.add_argument("--out", help="folder for the trajectories (default: a new temporary folder)")
    parser.add_argument("--worker", choices=["taichi", "open3d"], help=argparse.SUPPRESS)
    parser.add_argument("--mesh", help=argparse.SUPPRESS)  # the Open3D worker writes its mesh there
    parser.add_argument("--o3d-mesh-weight", type=float, default=3.0, help=argparse.SUPPRESS)  # Open3D's default
    parser.add_argument("--trunc-voxels", type=float, default=0.0, help=argparse.SUPPRESS)  # Open3D's; 0: ours
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    require_open3d()

    args.seq = args.seq or synthetic(args)
    if args.config is None:
        from taichi_remix.config_files import dataset_config_for
        from taichi_remix.io.sequence import detect_layout

        args.config = dataset_config_for(detect_layout(args.seq), Path(args.seq))
    args.config_name = args.config or "none"
    args.out = str(Path(args.out or tempfile.mkdtemp(prefix="taichi-remix-track-")).resolve())
    Path(args.out).mkdir(parents=True, exist_ok=True)
    load_cfg(args)  # a bad --config / --set fails here, not in a worker
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "TAICHI_REMIX_THREADS": str(args.threads)}
    load = os.getloadavg()[0]
    if load > 0.5:
        print(f"warning: load average {load:.1f} before the run: other processes skew the times", file=sys.stderr)
    results = {}
    for key, name, trunc in (("taichi", "taichi", 0.0), ("open3d_default", "open3d", OPEN3D_TRUNC),
                             ("open3d", "open3d", 0.0)):
        cmd = [sys.executable, __file__, "--worker", name, "--seq", args.seq, "--frames", str(args.frames),
               "--threads", str(args.threads), "--preset", args.preset, "--out", args.out,
               "--o3d-blocks", str(args.o3d_blocks), "--trunc-voxels", str(trunc)]
        cmd += ["--config", args.config] if args.config else []
        for item in args.set:
            cmd += ["--set", item]
        print(f"running {name} ...", file=sys.stderr, flush=True)
        out = subprocess.run(cmd, check=False, stdout=subprocess.PIPE, text=True, env=env)  # stderr: progress, errors
        if out.returncode:
            sys.exit(f"{name} run failed (exit {out.returncode}); its messages are above")
        results[key] = json.loads(out.stdout.strip().splitlines()[-1])

    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.io.trajectory import write_tum

    gt = [(r.timestamp, r.gt_pose) for r in open_sequence(args.seq, max_frames=args.frames).records
          if r.gt_pose is not None]
    if gt:
        write_tum(Path(args.out) / "groundtruth.txt", np.array([s for s, _ in gt]), np.array([p for _, p in gt]))
    t, o, d = results["taichi"], results["open3d"], results["open3d_default"]
    report(args, t, o, d)
    if args.json:
        summary = {"seq": args.seq, "frames": t["frames"], "size": t["size"], "threads": args.threads,
                   "preset": args.preset, "config": args.config, "set": args.set, "skip_tracked": SKIP,
                   "load_average_before": load,
                   "open3d_setup": {"api": "t.pipelines.slam.Model", "block_resolution": BLOCK_RESOLUTION,
                                    "initial_block_capacity": args.o3d_blocks,
                                    "depth_scale": DEPTH_SCALE, "depth_min": DEPTH_MIN, "depth_max": DEPTH_MAX,
                                    "method": "PointToPlane", "iterations": [6, 3, 1], "depth_diff": 0.07},
                   "taichi-remix": t, "open3d": o, "open3d_default_trunc": d,
                   "ratio_taichi_over_open3d": {
                       "track_ms_median": ratio_value(t["track_ms"]["median"], o["track_ms"]["median"]),
                       "track_ms_mean": ratio_value(t["track_ms"]["mean"], o["track_ms"]["mean"]),
                       "total_ms_median": ratio_value(t["total_ms"]["median"], o["total_ms"]["median"]),
                       "total_ms_mean": ratio_value(t["total_ms"]["mean"], o["total_ms"]["mean"]),
                       "ate_cm": ratio_value(t["ate_cm"], o["ate_cm"]),
                       "peak_rss_mib": ratio_value(t["peak_rss_mib"], o["peak_rss_mib"])}}
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
