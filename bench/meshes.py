"""The meshes a run can write, side by side: the mixed field, the fine TSDF and the coarse grid.

For each sequence one deterministic run of the method (residual on, BA as the preset says) at
ground-truth or tracked poses, with a fine fusion volume at the moving volume's voxel size fed the same
frames at the same poses beside it (what ``--residual off`` writes as mesh.ply). Each mesh is scored as
``taichi-remix eval`` scores a run folder: the ground-truth mesh and the reconstruction are culled by
what the views saw (every 5th frame), then accuracy, completion, completion ratio at 5 cm and F1 at
5 cm; also the share of pure black vertices and the memory of each representation (the mixed field:
coarse grid + hash tables and decoders). The mixed mesh is also shown untrimmed (``support=False`` of
`taichi_remix.mapping.mesh.mixed_mesh`), which is what the keyframe support test removes. Each run
goes in its own process (a process holds the volumes of about three runs).

    python bench/meshes.py                        # quick-start room (noise-free), Kinect apartment
    python bench/meshes.py --seq SEQ --poses gt tracked --preset lite
    python bench/meshes.py --set mapping.warmup_iterations=100   # a config variant, every run
"""

import argparse
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import rss_mib, synthetic  # noqa: E402

DEFAULT_SEQUENCES = (
    SimpleNamespace(scene="room", frames=60, width=320, height=240, noise="none", seed=0),
    SimpleNamespace(scene="apartment", frames=120, width=320, height=240, noise="kinect", seed=0),
)


def run(seq_path: str, poses: str, preset: str, overrides: list[str]):
    """(sequence, reconstruction, fine fusion, seconds) of one deterministic run."""
    from taichi_remix.config_files import dataset_config_for, load_config
    from taichi_remix.fusion import KnownPoseFusion
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.slam import Reconstruction

    seq = open_sequence(seq_path)
    cfg = load_config(preset, dataset_config_for(seq.layout, seq.path), ["system.deterministic=true", *overrides])
    recon = Reconstruction(cfg, poses)
    fine = KnownPoseFusion.from_config(cfg, fine=True)
    t0 = time.perf_counter()
    for frame in seq:
        report = recon.process(frame)
        if report.tracked.ok:
            fine.add(frame, report.tracked.pose)
    recon.finish()
    return seq, recon, fine, time.perf_counter() - t0


HEADER = (f"{'sequence':34s} {'poses':7s} {'mesh':16s} {'acc cm':>7s} {'comp cm':>7s} {'ratio5 %':>8s} "
          f"{'F1':>7s} {'black %':>7s} {'faces':>8s} {'MiB':>6s}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seq", nargs="+", default=None, help="sequences with gt_mesh.ply (default: two synthetic)")
    ap.add_argument("--poses", nargs="+", choices=("gt", "tracked"), default=("tracked",))
    ap.add_argument("--preset", default="lite")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a config override for every run (repeatable), e.g. mapping.warmup_iterations=100")
    ap.add_argument("--one", nargs=2, metavar=("SEQ", "POSES"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        measure(args.one[0], args.one[1], args.preset, args.set)
        return
    sequences = args.seq or [synthetic(s) for s in DEFAULT_SEQUENCES]
    print(f"{args.preset} preset{''.join(f', {o}' for o in args.set)}; each run in its own process; meshes culled "
          "and scored as `taichi-remix eval` does")
    print(HEADER, flush=True)
    for seq_path in sequences:
        for poses in args.poses:
            subprocess.run([sys.executable, __file__, "--one", seq_path, poses, "--preset", args.preset,
                            *(f"--set={o}" for o in args.set)], check=True)


def measure(seq_path: str, poses: str, preset: str, overrides: list[str]) -> None:
    """Print the rows of one sequence at one kind of poses."""
    from taichi_remix.backend import init_backend

    init_backend("cpu")
    from taichi_remix.eval.ate import ate
    from taichi_remix.eval.mesh_metrics import compare_surfaces, culled_samples
    from taichi_remix.io.mesh import read_ply
    from taichi_remix.mapping.field import MixedField
    from taichi_remix.mapping.mesh import mixed_mesh
    from taichi_remix.volume.mesh import extract_mesh

    seq, recon, fine, seconds = run(seq_path, poses, preset, overrides)
    truth_poses = [f.gt_pose for f in seq]
    frontend, final = recon.frontend_poses, recon.poses
    every = range(0, len(seq), 5)
    truth = culled_samples(read_ply(Path(seq_path) / "gt_mesh.ply"),
                           lambda: ((seq[i].depth, truth_poses[i]) for i in every), seq.intrinsics)
    field = recon.online_map.field
    network_bytes = sum(p.numel() * p.element_size() for p in field.network.parameters())
    coarse_bytes = field.coarse.volume.memory().bytes
    meshes = (
        ("mixed", mixed_mesh(field), final, coarse_bytes + network_bytes),
        ("mixed untrimmed", mixed_mesh(field, support=False), final, coarse_bytes + network_bytes),
        ("fine TSDF", extract_mesh(fine.fine), frontend, fine.fine.memory().bytes),
        ("coarse grid", extract_mesh(field.coarse.volume), final, coarse_bytes),
        ("coarse field", mixed_mesh(MixedField(field.coarse, None, field.trunc)), final, coarse_bytes),
    )
    name = Path(seq_path).name[:34]
    for label, mesh, est, nbytes in meshes:
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        views = (lambda est=est: ((seq[i].depth, est[i]) for i in every))
        m = compare_surfaces(tm, truth, views, seq.intrinsics).metrics
        black = 100 * float(np.mean(np.all(mesh.colors < 1e-3, axis=1))) if mesh.colors is not None else 0.0
        print(f"{name:34s} {poses:7s} {label:16s} {100 * m.accuracy:7.2f} {100 * m.completion:7.2f} "
              f"{100 * m.completion_ratio_5cm:8.3f} {m.f1:7.5f} {black:7.2f} {len(mesh.faces):8d} "
              f"{nbytes / 2**20:6.1f}", flush=True)
    line = f"{name:34s} {poses:7s} run {seconds:.0f} s"
    if poses == "tracked":
        result = ate(recon.timestamps, final, recon.timestamps, np.stack(truth_poses))
        line += f", ATE {100 * result.rmse:.2f} cm"
    print(line + f", peak RSS {rss_mib():.0f} MiB", flush=True)


if __name__ == "__main__":
    main()
