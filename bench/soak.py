"""Soak: resident memory over a long run, for the explicit pipeline and for the lite preset.

A synthetic room (Kinect-like noise) is rendered on the fly along its camera loop, which the camera walks
several times over the run, and fed frame by frame to a :class:`~taichi_remix.slam.Reconstruction`:
``explicit`` is the frontend alone (tracking against the moving volume, the fine fusion volume, the
coarse grid), ``lite`` the whole method with the lite preset (mapping and BA in the mapping process). Each
path runs in its own process; every ``--every`` frames it records the resident memory (VmRSS) and the
allocated blocks of each volume. Printed per path: RSS after the warm-up (the first ``--warmup`` frames),
at the end, its growth per 1000 frames after the warm-up (least-squares slope), and the blocks; written:
the RSS curves and the coarse grid's blocks against the frame number as a PNG.

    python bench/soak.py                                    # 5000 frames of 80x60, both paths
    python bench/soak.py --frames 1000 --paths explicit --png soak.png
"""

import argparse
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np


def vm_rss_mib() -> float:
    """Resident memory of this process now (VmRSS), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def frames(args):
    """The synthetic room's frames along its loop, rendered as they are consumed."""
    from taichi_remix.io.frame import Frame
    from taichi_remix.synth.generate import FPS, intrinsics, sensor_views, sequence_rngs
    from taichi_remix.synth.layouts import SCENES
    from taichi_remix.synth.trajectory import camera_path

    layout_rng, path_rng, noise_rng = sequence_rngs(args.seed)
    world = SCENES[args.scene](layout_rng)
    poses = camera_path(world, args.frames, path_rng)
    intr = intrinsics(args.width, args.height)
    for i, (pose, (_, _, depth, rgb)) in enumerate(zip(poses, sensor_views(world, poses, intr, args.noise,
                                                                           noise_rng))):
        yield Frame(i, 1.0 + i / FPS, np.round(rgb * 255).astype(np.uint8), depth.astype(np.float32), intr, pose)


def soak(path: str, args) -> dict:
    """Run one path over every frame; the memory and block samples."""
    from taichi_remix.backend import init_backend
    from taichi_remix.config_files import load_config
    from taichi_remix.slam import Reconstruction

    init_backend("cpu", args.threads)
    cfg = load_config("lite" if path == "lite" else args.preset, overrides=args.set)
    recon = Reconstruction(cfg, residual=path == "lite")
    fusion = recon.frontend.fusion
    samples: list[dict] = []
    t0 = time.perf_counter()

    def record(report) -> None:
        n = report.frame.index + 1
        if n % args.every and n != args.frames:
            return
        moving = recon.frontend.moving
        sample = {"frame": n, "rss_mib": vm_rss_mib(), "seconds": time.perf_counter() - t0,
                  "coarse_blocks": fusion.coarse.volume.memory().blocks,
                  "coarse_stored_mib": fusion.coarse.stored_bytes() / 2**20,
                  "fine_blocks": fusion.fine.memory().blocks if fusion.fine is not None else 0,
                  "moving_blocks": moving.memory().blocks if moving is not None else 0,
                  "keyframes": len(recon.online_map.keyframes) if recon.online_map is not None else 0}
        samples.append(sample)
        print(f"[{path}] frame {n}: RSS {sample['rss_mib']:.0f} MiB, coarse {sample['coarse_blocks']} blocks, "
              f"fine {sample['fine_blocks']}, moving {sample['moving_blocks']}, "
              f"{n / sample['seconds']:.1f} frames/s", file=sys.stderr, flush=True)

    recon.run(frames(args), record)
    return {"path": path, "samples": samples}


def growth_per_1000(samples: list[dict], warmup: int, key: str = "rss_mib") -> float:
    """Least-squares slope of ``key`` per 1000 frames over the samples after the warm-up."""
    kept = [s for s in samples if s["frame"] >= warmup]
    if len(kept) < 2:
        return float("nan")
    x = np.array([s["frame"] for s in kept], float)
    y = np.array([s[key] for s in kept], float)
    return float(np.polyfit(x, y, 1)[0] * 1000)


def plot(results: list[dict], warmup: int, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (mem, blocks) = plt.subplots(1, 2, figsize=(12, 4.5))
    for r in results:
        x = [s["frame"] for s in r["samples"]]
        slope = growth_per_1000(r["samples"], warmup)
        mem.plot(x, [s["rss_mib"] for s in r["samples"]], label=f"{r['path']} ({slope:+.1f} MiB / 1000 frames)")
        blocks.plot(x, [s["coarse_blocks"] for s in r["samples"]], label=f"{r['path']}: coarse grid")
        if any(s["fine_blocks"] for s in r["samples"]):
            blocks.plot(x, [s["fine_blocks"] for s in r["samples"]], "--", label=f"{r['path']}: fine volume")
        blocks.plot(x, [s["moving_blocks"] for s in r["samples"]], ":", label=f"{r['path']}: moving volume")
    for ax in (mem, blocks):
        ax.axvline(warmup, color="grey", lw=0.8, ls="--")
        ax.set_xlabel("frame")
        ax.legend(fontsize=8)
    mem.set_ylabel("resident memory (MiB)")
    mem.set_title("RSS over the run (dashed: end of warm-up)")
    blocks.set_ylabel("allocated 8^3 blocks")
    blocks.set_yscale("log")
    blocks.set_title("volume blocks (log scale)")
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--width", type=int, default=80)
    ap.add_argument("--height", type=int, default=60)
    ap.add_argument("--scene", default="room")
    ap.add_argument("--noise", default="kinect", choices=["none", "kinect"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--paths", nargs="+", default=["explicit", "lite"], choices=["explicit", "lite"])
    ap.add_argument("--preset", default="full", help="preset of the explicit path")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--every", type=int, default=100, help="frames between samples")
    ap.add_argument("--warmup", type=int, default=1000, help="frames before the growth is measured")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--png", type=Path, default=Path("soak.png"))
    ap.add_argument("--json", type=Path, default=None, help="also write the samples here")
    ap.add_argument("--from-json", type=Path, default=None, help="report and plot samples written by --json")
    args = ap.parse_args()

    if args.from_json:
        results = json.loads(args.from_json.read_text())
        args.frames = results[0]["samples"][-1]["frame"]
    else:
        results = []
        for path in args.paths:  # one fresh process each: its own RSS, its own Taichi runtime
            with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
                results.append(pool.submit(soak, path, args).result())
    print(f"{args.frames} frames of {args.width}x{args.height} ({args.scene}, noise {args.noise}); growth after "
          f"frame {args.warmup}")
    print(f"{'path':<10}{'RSS warm':>10}{'RSS end':>10}{'MiB/1000f':>11}{'coarse blk':>12}{'blk/1000f':>11}"
          f"{'fine blk':>10}{'moving blk':>12}{'frames/s':>10}")
    for r in results:
        s = r["samples"]
        warm = next((x for x in s if x["frame"] >= args.warmup), s[-1])
        end = s[-1]
        print(f"{r['path']:<10}{warm['rss_mib']:>10.0f}{end['rss_mib']:>10.0f}"
              f"{growth_per_1000(s, args.warmup):>11.1f}{end['coarse_blocks']:>12}"
              f"{growth_per_1000(s, args.warmup, 'coarse_blocks'):>11.0f}{end['fine_blocks']:>10}"
              f"{end['moving_blocks']:>12}{end['frame'] / end['seconds']:>10.1f}")
    plot(results, args.warmup, args.png)
    print(f"wrote {args.png}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
