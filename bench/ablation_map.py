"""Ablation of the map (the paper's Fig. 12): coarse only vs mixed vs network only, at two budgets.

On a synthetic room sequence at ground-truth poses: the coarse grid fuses every keyframe; the mixed
field (coarse base + residual) and the network-only field (the same residual network, no coarse base)
are trained for the same number of mapping steps on the same keyframe rays; each is meshed at 2 cm by
`taichi_remix.mapping.mesh.mixed_mesh` over the coarse grid's near-surface region (the network-only field
too, so all three are meshed over the same region) and compared with the sequence's ``gt_points.ply``:
accuracy, completion (cm) and completion ratio at 5 cm. Also prints the milliseconds of one mapping step
at ``--rays`` rays x (surface + uniform) samples.

    python bench/ablation_map.py --frames 20 --budgets 30 100 --threads 1
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import trimesh


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seq", type=Path, default=None, help="a synthetic sequence (default: generate one)")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--budgets", type=int, nargs=2, default=(30, 100), help="mapping steps, two budgets")
    ap.add_argument("--rays", type=int, default=1024, help="keyframe rays per step")
    ap.add_argument("--spacing", type=float, default=0.02, help="mesh grid step in metres")
    ap.add_argument("--threads", type=int, default=None, help="torch threads for mapping and meshing")
    ap.add_argument("--time-steps", type=int, default=5, help="steps timed at 2048 rays (0: skip)")
    args = ap.parse_args()

    from taichi_remix.backend import init_backend

    backend = init_backend("cpu")
    from taichi_remix.config_files import load_config
    from taichi_remix.eval.mesh_metrics import mesh_metrics, surface_samples
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.mapping.field import MixedField
    from taichi_remix.mapping.keyframes import KeyframeDatabase
    from taichi_remix.pose_store import PoseStore
    from taichi_remix.mapping.mapper import Mapper
    from taichi_remix.mapping.mesh import mixed_mesh
    from taichi_remix.synth import generate, rebuild_scene
    from taichi_remix.volume.coarse import CoarseGrid

    seq = args.seq
    if seq is None:
        seq = generate(Path(tempfile.mkdtemp()) / "room", frames=args.frames, width=args.width,
                       height=args.height)
    cfg = load_config(config="synthetic", overrides=[f"mapping.rays_per_step={args.rays}"])
    coarse = CoarseGrid(cfg.coarse)
    poses = PoseStore(cfg.mapping.keyframe_every)
    db = KeyframeDatabase(poses, cfg.mapping.keyframe_pixel_fraction, cfg.system.seed)
    frames = list(open_sequence(str(seq)))
    for f in frames:
        if poses.is_keyframe(f.index):
            coarse.integrate(f.index, f.depth, f.rgb, f.intrinsics, f.gt_pose)
            db.add(f.depth, f.rgb, f.intrinsics, poses.add(f.index, f.gt_pose))
    centre = frames[0].gt_pose[:3, 3]
    truth = surface_samples(trimesh.load(seq / "gt_points.ply"), 0.01)
    scene = rebuild_scene(seq)
    print(f"{len(frames)} frames {args.width}x{args.height}, {len(db)} keyframes, {db.size} rays; "
          f"backend {backend.threads} threads, mapping/meshing torch threads {args.threads or backend.threads}")

    if args.time_steps:
        field = MixedField.from_config(cfg, coarse, centre)
        timing_cfg = load_config(config="synthetic").mapping
        mapper = Mapper(field, db, timing_cfg, threads=args.threads)
        for _ in range(args.time_steps + 1):
            mapper.step()
        samples = timing_cfg.surface_samples + timing_cfg.uniform_samples
        print(f"mapping step, {timing_cfg.rays_per_step} rays x {samples} samples: median "
              f"{np.median(mapper.step_ms[1:]):.0f} ms (min {min(mapper.step_ms[1:]):.0f}) over "
              f"{args.time_steps} steps")

    def evaluate(name, field, steps, train_s):
        t0 = time.perf_counter()
        mesh = mixed_mesh(field, args.spacing, threads=args.threads)
        mesh_s = time.perf_counter() - t0
        if not len(mesh.faces):
            print(f"{name:14s} {steps:6d}  (empty mesh)")
            return
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        points = surface_samples(tm, 0.01)
        m = mesh_metrics(points, truth)
        sdf_acc = float(np.abs(scene.sdf(points)).mean())
        print(f"{name:14s} {steps:6d} {100 * m.accuracy:9.2f} {100 * sdf_acc:9.2f} {100 * m.completion:11.2f} "
              f"{100 * m.completion_ratio_5cm:10.1f} {train_s:8.1f} {mesh_s:7.1f}", flush=True)

    print("acc: to gt_points.ply (the surface seen); |sdf|: to the analytic scene (any surface)")
    print(f"{'map':14s} {'steps':>6s} {'acc [cm]':>9s} {'|sdf| [cm]':>9s} {'comp [cm]':>11s} {'ratio5 [%]':>10s} "
          f"{'train s':>8s} {'mesh s':>7s}")
    evaluate("coarse only", MixedField(coarse, None, cfg.residual.trunc), 0, 0.0)
    for name, network_only in (("mixed", False), ("network only", True)):
        torch.manual_seed(0)
        field = MixedField.from_config(cfg, coarse, centre, network_only=network_only)
        mapper = Mapper(field, db, cfg.mapping, seed=0, threads=args.threads)
        done, t_train = 0, 0.0
        for budget in sorted(args.budgets):
            t0 = time.perf_counter()
            while done < budget:
                mapper.step()
                done += 1
            t_train += time.perf_counter() - t0
            evaluate(name, field, done, t_train)


if __name__ == "__main__":
    main()
