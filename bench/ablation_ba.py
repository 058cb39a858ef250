"""Ablation of bundle adjustment (the paper's Table 7): no BA / TBA / RBA / TBA+GA / RBA+GA, ATE each.

For each synthetic scene (Kinect-like noise, cached like bench/track.py's sequences) the frontend
tracks the sequence once; optionally a drift growing by ``--drift`` metres (and ``--drift-deg``
degrees) per frame is then injected into those poses. Every variant then runs the backend (mapping +
BA, deterministic, one thread) on the same frontend poses: the frontend does not see BA's corrections,
so this equals running each variant beside its own tracker. GA = gradient amplification with
``--k`` (default 2). Prints ATE RMSE (cm) of the final trajectory against the ground truth, plus the
mixed mesh's accuracy and completion ratio at 5 cm when ``--mesh`` is given.

    python bench/ablation_ba.py --frames 100 --scenes room apartment --drift 0.001
"""

import argparse
import multiprocessing
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from common import synthetic

VARIANTS = [("no BA", "none", 1.0), ("TBA", "tba", 1.0), ("RBA", "rba", 1.0), ("TBA+GA", "tba", None),
            ("RBA+GA", "rba", None)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["room", "apartment"])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--noise", default="kinect")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--drift", type=float, default=0.0, help="injected drift, metres per frame")
    ap.add_argument("--drift-deg", type=float, default=0.0, help="injected drift, degrees per frame")
    ap.add_argument("--k", type=float, default=2.0, help="gradient amplification of the +GA rows")
    ap.add_argument("--mesh", action="store_true", help="also mesh each variant's mixed field (slower)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = ap.parse_args()

    table = {}
    for scene in args.scenes:
        args.scene = scene
        poses, ok = in_fresh_process(track_scene, args)
        row = {"frontend": in_fresh_process(evaluate, args, poses)}
        print(f"{scene}: frontend ATE {100 * row['frontend']:.2f} cm", file=sys.stderr, flush=True)
        for name, mode, k in VARIANTS:
            t0 = time.perf_counter()
            row[name], extra = in_fresh_process(run_variant, args, poses, ok, mode, args.k if k is None else k)
            print(f"  {name}: ATE {100 * row[name]:.2f} cm{extra} ({time.perf_counter() - t0:.0f} s)",
                  file=sys.stderr, flush=True)
        table[scene] = row

    drift_note = (f", injected drift {1000 * args.drift:.1f} mm + {args.drift_deg:.3f} deg per frame"
                  if args.drift or args.drift_deg else "")
    print(f"\nATE RMSE (cm), {args.frames} frames {args.width}x{args.height}, noise {args.noise}{drift_note}, "
          f"GA k = {args.k}")
    names = ["frontend"] + [v[0] for v in VARIANTS]
    print("| scene | " + " | ".join(names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for scene, row in table.items():
        print(f"| {scene} | " + " | ".join(f"{100 * row[n]:.2f}" for n in names) + " |")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f} MiB (largest run)")


def in_fresh_process(fn, *args):
    """``fn(*args)`` in a new process: Taichi 1.7.4 crashes once a process holds ~16 pointer SNodes, and
    every run builds three volumes."""
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def _frames(args):
    from taichi_remix.io.sequence import open_sequence

    path = Path(synthetic(args))
    return path, list(open_sequence(str(path)))


def track_scene(args) -> tuple[np.ndarray, set[int]]:
    """The frontend's poses [N, 4, 4] with the injected drift, and the indices of well-tracked frames."""
    from taichi_remix.backend import init_backend

    init_backend("cpu")
    from taichi_remix.config_files import load_config
    from taichi_remix.geometry import se3_exp
    from taichi_remix.pipeline import ExplicitPipeline

    _, frames = _frames(args)
    front = ExplicitPipeline.from_config(load_config(config="synthetic", overrides=args.set))
    front.run(frames)
    drift = se3_exp(np.array([args.drift, 0.0, 0.0, 0.0, np.radians(args.drift_deg), 0.0]))
    poses = np.array([p @ np.linalg.matrix_power(drift, i) for i, p in enumerate(front.poses)])
    return poses, {f.index for f in front.frames if f.ok}


def evaluate(args, poses) -> float:
    """ATE RMSE in metres of ``poses`` against the scene's ground truth."""
    from taichi_remix.eval.ate import ate

    _, frames = _frames(args)
    stamps = np.array([f.timestamp for f in frames])
    return ate(stamps, poses, stamps, np.array([f.gt_pose for f in frames])).rmse


def run_variant(args, poses, ok, mode: str, k: float) -> tuple[float, str]:
    """The backend with ``ba.mode=mode`` and amplification ``k`` on the frontend's poses: (ATE, mesh text)."""
    from taichi_remix.backend import init_backend

    init_backend("cpu")
    from taichi_remix.config_files import load_config
    from taichi_remix.slam import Reconstruction

    path, frames = _frames(args)
    given = np.array([p if i in ok else np.full((4, 4), np.nan) for i, p in enumerate(poses)])  # NaN: no pose
    cfg = load_config(config="synthetic", overrides=[*args.set, f"ba.mode={mode}", f"ba.amplification={k}"])
    recon = Reconstruction(cfg, given, residual=True, threaded=False)
    recon.run(frames)
    extra = f", {recon.online_map.reintegrated} re-integrations"
    if args.mesh:
        extra += ", accuracy {:.2f} cm, ratio@5cm {:.3f}".format(*mesh_figures(recon, path))
    return evaluate(args, recon.poses), extra


def mesh_figures(recon, seq: Path) -> tuple[float, float]:
    """(accuracy in cm, completion ratio at 5 cm) of the run's mixed mesh against gt_points.ply."""
    import trimesh

    from taichi_remix.eval.mesh_metrics import mesh_metrics, surface_samples
    from taichi_remix.mapping.mesh import mixed_mesh

    mesh = mixed_mesh(recon.online_map.field, 0.02)
    truth = surface_samples(trimesh.load(seq / "gt_points.ply"), 0.01)
    m = mesh_metrics(surface_samples(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), 0.01), truth)
    return 100 * m.accuracy, m.completion_ratio_5cm


if __name__ == "__main__":
    main()
