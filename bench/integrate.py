"""Integration and ray-cast time and peak memory: taichi-remix's sparse volume vs Open3D's VoxelBlockGrid.

Both fuse the same frames at the same voxel size, truncation (3 voxels) and thread count; each runs in
its own subprocess so that peak memory (max RSS) is its own. Prints the per-frame times of each and
their ratios (Taichi / Open3D: below 1 is faster). Per-frame times of one process vary by up to 40 % from
the next process's on this 2-core machine, for both systems; ``--rounds N`` runs the pair N times in turn and
prints every round's ratios and the medians over the rounds (the table shows the medians). A third
process then runs both systems frame by frame in alternating order and prints the median per-frame ratio:
both see the same state of the machine, which the separate processes do not (``--paired-rounds``).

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


class TaichiSystem:
    """taichi-remix's sparse volume: fuse a frame, ray cast a view (kernels compiled or loaded first)."""

    def __init__(self, frames, voxel: float, threads: int):
        from taichi_remix.backend import init_backend

        init_backend("cpu", threads=threads)
        from taichi_remix.volume.raycast import raycast
        from taichi_remix.volume.sparse import SparseVolume

        self._raycast = raycast
        self.vol = SparseVolume(voxel, 3 * voxel, 40.0, extent=(160.0,) * 3, with_color=True)
        warm = frames[0]
        self.integrate(warm)
        self.cast(warm)
        self.vol.clear()

    def integrate(self, f) -> None:
        self.vol.integrate(f.depth, f.rgb, f.intrinsics, f.gt_pose)

    def cast(self, f) -> None:
        self._raycast(self.vol, f.intrinsics, f.gt_pose, near=0.1, far=6.0)

    def blocks(self) -> dict:
        return {"blocks": self.vol.memory().blocks, "volume_mib": self.vol.memory().bytes / 2**20}


class Open3DSystem:
    """Open3D's VoxelBlockGrid at the same voxel size and truncation (its images prepared beforehand)."""

    def __init__(self, frames, voxel: float, threads: int):
        import open3d as o3d
        import open3d.core as o3c

        self.o3d, self.o3c = o3d, o3c
        self.vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32,) * 3, ((1), (1), (3)),
                                                 voxel, 8, 100_000, o3c.Device("CPU:0"))
        self.K = o3c.Tensor(frames[0].intrinsics.K, o3c.Dtype.Float64)
        self.images = {id(f): self._images(f) for f in frames}

    def _images(self, f):
        o3d, o3c = self.o3d, self.o3c
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(f.depth * SCALE).astype(np.uint16)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(f.rgb)))
        return depth, color, o3c.Tensor(np.linalg.inv(f.gt_pose), o3c.Dtype.Float64)

    def integrate(self, f) -> None:
        depth, color, extrinsic = self.images[id(f)]
        blocks = self.vbg.compute_unique_block_coordinates(depth, self.K, extrinsic, SCALE, 6.0, 3.0)
        self.vbg.integrate(blocks, depth, color, self.K, extrinsic, SCALE, 6.0, 3.0)

    def cast_blocks(self, f):
        """The blocks a cast of ``f`` reads (the frame's own, as Open3D's dense-SLAM model does; not timed)."""
        depth, _, extrinsic = self.images[id(f)]
        return self.vbg.compute_unique_block_coordinates(depth, self.K, extrinsic, SCALE, 6.0, 3.0)

    def cast(self, f, blocks) -> None:
        _, _, extrinsic = self.images[id(f)]
        self.vbg.ray_cast(blocks, self.K, extrinsic, f.intrinsics.width, f.intrinsics.height,
                          ["depth", "normal", "color"], SCALE, 0.1, 6.0, 1.0)

    def blocks(self) -> dict:
        n = int(self.vbg.hashmap().size())
        return {"blocks": n, "volume_mib": n * 512 * 20 / 2**20}


SCALE = 1000.0
"""Open3D's depth scale: depth images in millimetres."""


def timed(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def run_alone(name: str, frames, voxel: float, threads: int) -> dict:
    """One system in this process: median ms per frame of integration, then of a cast of every third frame."""
    system = (TaichiSystem if name == "taichi" else Open3DSystem)(frames, voxel, threads)
    profiling = name == "taichi" and os.environ.get("TAICHI_REMIX_KERNEL_PROFILER") == "1"
    if profiling:
        import taichi as ti

        ti.profiler.clear_kernel_profiler_info()  # the measured frames only
    integ = [timed(system.integrate, f) for f in frames]
    if name == "taichi":
        cast = [timed(system.cast, f) for f in frames[::3]]
    else:
        cast = [timed(system.cast, f, system.cast_blocks(f)) for f in frames[::3]]
    if profiling:
        ti.profiler.print_kernel_profiler_info()  # on stdout, before the JSON line: the parent prints it
    return {"integrate_ms": 1e3 * float(np.median(integ)), "raycast_ms": 1e3 * float(np.median(cast)),
            **system.blocks()}


def run_paired(frames, voxel: float, threads: int, rounds: int) -> dict:
    """Both systems in this process, frame by frame in alternating order, so that both see the same state of
    a machine whose speed drifts by tens of percent from minute to minute: per-frame ratios (ours / Open3D).
    Each call is followed by a short sleep, untimed, so that neither system's idle threads still spin
    (OpenMP's) while the other runs."""
    systems = [TaichiSystem(frames, voxel, threads), Open3DSystem(frames, voxel, threads)]
    ratios = {"integrate": [], "raycast": []}
    for r in range(rounds):
        if r:
            systems[0].vol.clear()
            systems[1] = Open3DSystem(frames, voxel, threads)
        for i, f in enumerate(frames):
            t = [0.0, 0.0]
            for j in ((0, 1) if (i + r) % 2 == 0 else (1, 0)):
                t[j] = timed(systems[j].integrate, f)
                time.sleep(PAUSE)
            ratios["integrate"].append(t[0] / t[1])
        for i, f in enumerate(frames[::3]):
            blocks = systems[1].cast_blocks(f)
            t = [0.0, 0.0]
            for j in ((0, 1) if (i + r) % 2 == 0 else (1, 0)):
                t[j] = timed(systems[0].cast, f) if j == 0 else timed(systems[1].cast, f, blocks)
                time.sleep(PAUSE)
            ratios["raycast"].append(t[0] / t[1])
    return {key: [float(np.percentile(v, q)) for q in (25, 50, 75)] + [len(v)] for key, v in ratios.items()}


PAUSE = 0.005
"""Seconds of rest after each timed call of the paired mode (GOMP's threads spin for well under that)."""


def child(args) -> None:
    frames = frames_of(args.seq, args.frames)
    if args.only == "paired":
        result = run_paired(frames, args.voxel, args.threads, args.rounds)
    else:
        result = run_alone(args.only, frames, args.voxel, args.threads)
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
    parser.add_argument("--paired-rounds", type=int, default=2,
                        help="passes over the frames of the paired run (both systems in one process, 0: none)")
    parser.add_argument("--only", choices=["taichi", "open3d", "paired"], help=argparse.SUPPRESS)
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

        def run(name: str, rounds: int, extra_env: dict | None = None) -> list[str]:
            cmd = [sys.executable, __file__, "--only", name, "--seq", args.seq, "--frames", str(args.frames),
                   "--voxel", str(args.voxel), "--threads", str(args.threads), "--rounds", str(rounds)]
            out = subprocess.run(cmd, capture_output=True, text=True, env={**env, **(extra_env or {})})
            if out.returncode:
                sys.exit(f"{name} run failed:\n{out.stderr[-2000:]}")
            return out.stdout.strip().splitlines()

        runs, kernel_table = {"taichi": [], "open3d": []}, ""
        for r in range(args.rounds):
            for name in ("taichi", "open3d"):
                profile = name == "taichi" and args.kernels and r == 0
                lines = run(name, 1, {"TAICHI_REMIX_KERNEL_PROFILER": "1"} if profile else None)
                runs[name].append(json.loads(lines[-1]))
                if profile:
                    kernel_table = "\n".join(line for line in lines[:-1] if not line.startswith("[Taichi]"))
        paired = json.loads(run("paired", args.paired_rounds)[-1]) if args.paired_rounds else None
    t, o = ({key: float(np.median([run[key] for run in runs[name]])) for key in runs[name][0] if key != "size"}
            for name in ("taichi", "open3d"))
    over = f", then over {args.rounds} rounds" if args.rounds > 1 else ""
    print(f"{int(t['frames'])} frames of {runs['taichi'][0]['size']} from {args.seq}, voxel {args.voxel * 100:g} cm, "
          f"{args.threads} threads (each system alone in its process; times are medians per frame{over})")
    print(f"{'':>20} {'taichi-remix':>14} {'Open3D':>10} {'ratio':>8}")
    for key, label in [("integrate_ms", "integrate ms/frame"), ("raycast_ms", "ray cast ms/frame"),
                       ("blocks", "blocks"), ("volume_mib", "voxel data MiB"), ("peak_rss_mib", "peak RSS MiB")]:
        print(f"{label:>20} {t[key]:>14.1f} {o[key]:>10.1f} {t[key] / o[key]:>8.2f}")
    if args.rounds > 1:
        for key, label in [("integrate_ms", "integrate"), ("raycast_ms", "ray cast")]:
            ratios = [a[key] / b[key] for a, b in zip(runs["taichi"], runs["open3d"])]
            print(f"{label} ratio per round: " + " ".join(f"{x:.2f}" for x in ratios)
                  + f" (median {np.median(ratios):.2f})")
    if paired:
        print(f"paired in one process, frame by frame in alternating order ({args.paired_rounds} passes): "
              "ratio per frame, median [25th-75th percentile]")
        for key, label in [("integrate", "integrate"), ("raycast", "ray cast")]:
            q25, q50, q75, n = paired[key]
            print(f"{label:>20} {q50:>8.2f} [{q25:.2f}-{q75:.2f}] over {n} frames")
    if kernel_table:
        print("Taichi kernels of the taichi-remix run (the profiler syncs after each launch):")
        print(kernel_table)


if __name__ == "__main__":
    main()
