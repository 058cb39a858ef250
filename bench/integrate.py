"""Integration and ray-cast time and peak memory: taichi-remix's sparse volume vs Open3D's VoxelBlockGrid.

Both fuse the same frames at the same voxel size, truncation (3 voxels) and thread count; each runs in
its own subprocess so that peak memory (max RSS) is its own. Prints the per-frame times of each and
their ratios (Taichi / Open3D: below 1 is faster). Per-frame times of one process vary by up to 40 % from
the next process's on this 2-core machine, for both systems; ``--rounds N`` runs the pair N times in turn and
prints every round's ratios and the medians over the rounds (the table shows the medians).

    python bench/integrate.py                      # 640x480 synthetic room, 1 cm, 30 frames
    python bench/integrate.py --voxel 0.02 --seq path/to/sequence
    python bench/integrate.py --kernels             # also Taichi's kernel profiler table of our run
    python bench/integrate.py --rounds 3            # three processes of each, in turn: median ratios
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import require_open3d


def frames_of(seq_path: str, n: int):
    from taichi_remix.io.sequence import open_sequence

    return [f for f in open_sequence(seq_path, max_frames=n) if f.gt_pose is not None]


def run_taichi(frames, voxel: float, threads: int) -> dict:
    from taichi_remix.backend import init_backend

    init_backend("cpu", threads=threads)
    from taichi_remix.volume.raycast import raycast
    from taichi_remix.volume.sparse import SparseVolume

    vol = SparseVolume(voxel, 3 * voxel, 40.0, extent=(160.0,) * 3, with_color=True)
    warm = frames[0]
    vol.integrate(warm.depth, warm.rgb, warm.intrinsics, warm.gt_pose)  # compile (or load cached kernels)
    raycast(vol, warm.intrinsics, warm.gt_pose)
    vol.clear()
    profiling = os.environ.get("TAICHI_REMIX_KERNEL_PROFILER") == "1"
    if profiling:
        import taichi as ti

        ti.profiler.clear_kernel_profiler_info()  # the measured frames only
    integ, cast = [], []
    for f in frames:
        t0 = time.perf_counter()
        vol.integrate(f.depth, f.rgb, f.intrinsics, f.gt_pose)
        integ.append(time.perf_counter() - t0)
    for f in frames[::3]:
        t0 = time.perf_counter()
        raycast(vol, f.intrinsics, f.gt_pose, near=0.1, far=6.0)
        cast.append(time.perf_counter() - t0)
    if profiling:
        ti.profiler.print_kernel_profiler_info()  # on stdout, before the JSON line: the parent prints it
    return {"integrate_ms": 1e3 * float(np.median(integ)), "raycast_ms": 1e3 * float(np.median(cast)),
            "blocks": vol.memory().blocks, "volume_mib": vol.memory().bytes / 2**20}


def run_open3d(frames, voxel: float, threads: int) -> dict:
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32),
                                        ((1), (1), (3)), voxel, 8, 100_000, device)
    K = o3c.Tensor(frames[0].intrinsics.K, o3c.Dtype.Float64)
    scale = 1000.0

    def images(f):
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(f.depth * scale).astype(np.uint16)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.rgb)))
        return depth, color, o3c.Tensor(np.linalg.inv(f.gt_pose), o3c.Dtype.Float64)

    prepared = [images(f) for f in frames]
    integ, cast = [], []
    for f, (depth, color, extrinsic) in zip(frames, prepared):
        t0 = time.perf_counter()
        blocks = vbg.compute_unique_block_coordinates(depth, K, extrinsic, scale, 6.0, 3.0)
        vbg.integrate(blocks, depth, color, K, extrinsic, scale, 6.0, 3.0)
        integ.append(time.perf_counter() - t0)
    for f in frames[::3]:
        depth, _, extrinsic = images(f)
        blocks = vbg.compute_unique_block_coordinates(depth, K, extrinsic, scale, 6.0, 3.0)
        t0 = time.perf_counter()
        vbg.ray_cast(blocks, K, extrinsic, f.intrinsics.width, f.intrinsics.height,
                     ["depth", "normal", "color"], scale, 0.1, 6.0, 1.0)
        cast.append(time.perf_counter() - t0)
    n_blocks = int(vbg.hashmap().size())
    return {"integrate_ms": 1e3 * float(np.median(integ)), "raycast_ms": 1e3 * float(np.median(cast)),
            "blocks": n_blocks, "volume_mib": n_blocks * 512 * 20 / 2**20}


def child(args) -> None:
    frames = frames_of(args.seq, args.frames)
    result = (run_taichi if args.only == "taichi" else run_open3d)(frames, args.voxel, args.threads)
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["frames"] = len(frames)
    result["size"] = f"{frames[0].intrinsics.width}x{frames[0].intrinsics.height}"
    print(json.dumps(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seq", help="RGB-D sequence with ground-truth poses (default: synthetic room)")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--voxel", type=float, default=0.01)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--kernels", action="store_true", help="also print Taichi's kernel profiler table of our run")
    parser.add_argument("--rounds", type=int, default=1, help="runs of each system, in turn (medians reported)")
    parser.add_argument("--only", choices=["taichi", "open3d"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.only:
        child(args)
        return
    require_open3d()
    with tempfile.TemporaryDirectory() as tmp:
        if args.seq is None:
            from taichi_remix.synth import generate

            args.seq = str(generate(Path(tmp) / "room", frames=args.frames, width=640, height=480))
        env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
        runs, kernel_table = {"taichi": [], "open3d": []}, ""
        for r in range(args.rounds):
            for name in ("taichi", "open3d"):
                cmd = [sys.executable, __file__, "--only", name, "--seq", args.seq, "--frames", str(args.frames),
                       "--voxel", str(args.voxel), "--threads", str(args.threads)]
                profile = name == "taichi" and args.kernels and r == 0
                out = subprocess.run(cmd, capture_output=True, text=True,
                                     env={**env, "TAICHI_REMIX_KERNEL_PROFILER": "1"} if profile else env)
                if out.returncode:
                    sys.exit(f"{name} run failed:\n{out.stderr[-2000:]}")
                lines = out.stdout.strip().splitlines()
                runs[name].append(json.loads(lines[-1]))
                if profile:
                    kernel_table = "\n".join(line for line in lines[:-1] if not line.startswith("[Taichi]"))
    t, o = ({key: float(np.median([run[key] for run in runs[name]])) for key in runs[name][0] if key != "size"}
            for name in ("taichi", "open3d"))
    over = f", then over {args.rounds} rounds" if args.rounds > 1 else ""
    print(f"{int(t['frames'])} frames of {runs['taichi'][0]['size']} from {args.seq}, voxel {args.voxel * 100:g} cm, "
          f"{args.threads} threads (times are medians per frame{over})")
    print(f"{'':>20} {'taichi-remix':>14} {'Open3D':>10} {'ratio':>8}")
    for key, label in [("integrate_ms", "integrate ms/frame"), ("raycast_ms", "ray cast ms/frame"),
                       ("blocks", "blocks"), ("volume_mib", "voxel data MiB"), ("peak_rss_mib", "peak RSS MiB")]:
        print(f"{label:>20} {t[key]:>14.1f} {o[key]:>10.1f} {t[key] / o[key]:>8.2f}")
    if args.rounds > 1:
        for key, label in [("integrate_ms", "integrate"), ("raycast_ms", "ray cast")]:
            ratios = [a[key] / b[key] for a, b in zip(runs["taichi"], runs["open3d"])]
            print(f"{label} ratio per round: " + " ".join(f"{x:.2f}" for x in ratios)
                  + f" (median {np.median(ratios):.2f})")
    if kernel_table:
        print("Taichi kernels of the taichi-remix run (the profiler syncs after each launch):")
        print(kernel_table)


if __name__ == "__main__":
    main()
