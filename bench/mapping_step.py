"""The mapping step on the CPU: ours against the PyTorch reference step, measured in the same process.

A synthetic room is fused into the coarse grid at its ground-truth poses and every 5th frame enters
the keyframe database, as in a run. Then two mappers with the same seed and initial weights take
steps on ``mapping.rays_per_step`` keyframe rays x (surface + uniform) samples, in alternating rounds
so that both see the same machine load: ``reference`` is the PyTorch hash grid (``residual.hash_kernel
=torch``), ``ours`` the run's default. Prints the median ms per step, the ratio, the losses after the
last step of each (they agree to float rounding) and peak memory; ``--profile`` adds the torch
profiler's top operators of one step of each.

``--beside-frontend MS`` then times our step on one torch thread (as the worker runs it beside tracking)
alone and beside a stand-in for the frontend: a thread that holds the Taichi lock and launches Taichi
kernels of about MS milliseconds back to back, handing the lock over every ``--handover-every`` kernels
(as the tracker does between its search iterations). Taichi holds the GIL while a kernel runs, so the step
then waits for the GIL after each of its torch operations and for the lock at each of its Taichi calls:
the ratio to the step alone, beside the ratio the cores alone would give, says how much the GIL and the
lock cost the worker.

    python bench/mapping_step.py --threads 2
    python bench/mapping_step.py --preset lite --rounds 5 --profile
    python bench/mapping_step.py --preset lite --rounds 2 --beside-frontend 3
"""

import argparse
import statistics
from types import SimpleNamespace

from common import rss_mib, synthetic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--preset", default="full", help="full or lite (lite: 21 + 11 samples per ray)")
    ap.add_argument("--threads", type=int, default=2, help="Taichi and torch threads")
    ap.add_argument("--rounds", type=int, default=6, help="alternating rounds")
    ap.add_argument("--steps", type=int, default=4, help="steps per variant per round")
    ap.add_argument("--profile", action="store_true", help="print the top operators of one step of each")
    ap.add_argument("--beside-frontend", type=float, default=0.0, metavar="MS",
                    help="also time our step on 1 thread beside a stand-in frontend of MS ms Taichi kernels")
    ap.add_argument("--handover-every", type=int, default=5, help="kernels of the stand-in between lock handovers")
    args = ap.parse_args()

    from taichi_remix.backend import init_backend

    init_backend("cpu", threads=args.threads)
    import torch

    from taichi_remix.config_files import load_config
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.mapping.field import MixedField
    from taichi_remix.mapping.keyframes import KeyframeDatabase
    from taichi_remix.pose_store import PoseStore
    from taichi_remix.mapping.mapper import Mapper
    from taichi_remix.volume.coarse import CoarseGrid

    seq = synthetic(SimpleNamespace(scene="room", frames=args.frames, width=args.width, height=args.height,
                                    noise="none", seed=0))
    base = load_config(preset=args.preset, config="synthetic")
    coarse = CoarseGrid(base.coarse)
    poses = PoseStore(base.mapping.keyframe_every)
    db = KeyframeDatabase(poses, base.mapping.keyframe_pixel_fraction, base.system.seed)
    frames = list(open_sequence(seq))
    for f in frames:
        if poses.is_keyframe(f.index):
            coarse.integrate(f.index, f.depth, f.rgb, f.intrinsics, f.gt_pose)
            db.add(f.depth, f.rgb, f.intrinsics, poses.add(f.index, f.gt_pose))

    mappers = {}
    for name, kernel in (("reference", "torch"), ("ours", base.residual.hash_kernel)):
        cfg = load_config(preset=args.preset, config="synthetic", overrides=[f"residual.hash_kernel={kernel}"])
        torch.manual_seed(0)
        field = MixedField.from_config(cfg, coarse, frames[0].gt_pose[:3, 3])
        mappers[name] = Mapper(field, db, cfg.mapping, seed=0, threads=args.threads)
        mappers[name].step()  # compile and warm the caches
    ms = {name: [] for name in mappers}
    for _ in range(args.rounds):
        for name, mapper in mappers.items():
            for _ in range(args.steps):
                mapper.step()
                ms[name].append(mapper.step_ms[-1])

    m = base.mapping
    print(f"{len(db)} keyframes of {len(frames)} frames {args.width}x{args.height}; step: {m.rays_per_step} rays x "
          f"{m.surface_samples + m.uniform_samples} samples ({args.preset}), {args.threads} threads; "
          f"{args.rounds} alternating rounds of {args.steps} steps")
    print(f"{'variant':10s} {'hash grid':>9s} {'median ms':>10s} {'min ms':>7s} {'ratio':>6s} {'loss':>9s}")
    ref = statistics.median(ms["reference"])
    for name, mapper in mappers.items():
        kernel = "torch" if name == "reference" else base.residual.hash_kernel
        med = statistics.median(ms[name])
        print(f"{name:10s} {kernel:>9s} {med:10.0f} {min(ms[name]):7.0f} {med / ref:6.2f} {mapper.last['total']:9.5f}")
    print(f"peak RSS {rss_mib():.0f} MiB")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        for name, mapper in mappers.items():
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                mapper.step()
            print(f"\n{name}: one step\n" + prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
    if args.beside_frontend > 0:
        beside_frontend(mappers["ours"], args)


def _stand_in_kernel(target_ms: float):
    """A compute-bound Taichi kernel of about ``target_ms`` milliseconds on the current threads."""
    import time

    import taichi as ti

    out = ti.field(ti.f32, shape=4096)

    @ti.kernel
    def spin(n: ti.i32):
        for i in range(4096):
            s = 0.0
            for j in range(n):
                s = ti.sin(s + j * 1e-4)
            out[i] = s

    def timed(n: int) -> float:
        spin(n)
        ti.sync()
        t0 = time.perf_counter()
        spin(n)
        ti.sync()
        return 1e3 * (time.perf_counter() - t0)

    n = 64
    while True:
        ms = timed(n)
        if ms >= 0.8 * target_ms or n >= 1 << 24:
            return spin, n, ms
        n = int(n * min(8.0, target_ms / max(ms, 1e-3))) + 1


def beside_frontend(mapper, args) -> None:
    """Our step on one torch thread alone, then beside a thread that launches Taichi kernels under the
    Taichi lock (the frontend's pattern), alternating; prints both medians and the ratio."""
    import threading
    import time

    from taichi_remix.backend import TAICHI_LOCK

    spin, n, kernel_ms = _stand_in_kernel(args.beside_frontend)
    mapper.threads = 1
    alone, beside, launched = [], [], []

    def frontend(stop: threading.Event) -> None:
        count, t0 = 0, time.perf_counter()
        with TAICHI_LOCK:
            while not stop.is_set():
                for _ in range(args.handover_every):
                    spin(n)
                    count += 1
                TAICHI_LOCK.handover()
        launched.append(count / (time.perf_counter() - t0))

    for _ in range(args.rounds):
        for _ in range(args.steps):
            mapper.step()
            alone.append(mapper.step_ms[-1])
        stop = threading.Event()
        thread = threading.Thread(target=frontend, args=(stop,))
        thread.start()
        try:
            for _ in range(args.steps):
                mapper.step()
                beside.append(mapper.step_ms[-1])
        finally:
            stop.set()
            thread.join()
    a, b = statistics.median(alone), statistics.median(beside)
    print(f"\nour step on 1 torch thread, {args.rounds} alternating rounds of {args.steps} steps; stand-in frontend: "
          f"{kernel_ms:.1f} ms Taichi kernels on {args.threads} threads, the lock handed over every "
          f"{args.handover_every} ({statistics.median(launched):.0f} kernels/s while the step ran)")
    print(f"  alone {a:.0f} ms, beside the frontend {b:.0f} ms: {b / a:.1f}x (the cores alone: at most "
          f"{(args.threads + 1) / 2:.1f}x for {args.threads} + 1 busy threads on 2 cores)")


if __name__ == "__main__":
    main()
