"""The mapping step on the CPU: ours against the PyTorch reference step, measured in the same process.

A synthetic room is fused into the coarse grid at its ground-truth poses and every 5th frame enters
the keyframe database, as in a run. Then two mappers with the same seed and initial weights take
steps on ``mapping.rays_per_step`` keyframe rays x (surface + uniform) samples, in alternating rounds
so that both see the same machine load: ``reference`` is the PyTorch hash grid (``residual.hash_kernel
=torch``), ``ours`` the run's default. Prints the median ms per step, the ratio, the losses after the
last step of each (they agree to float rounding) and peak memory; ``--profile`` adds the torch
profiler's top operators of one step of each.

    python bench/mapping_step.py --threads 2
    python bench/mapping_step.py --preset lite --rounds 5 --profile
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


if __name__ == "__main__":
    main()
