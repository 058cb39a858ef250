"""Reconstruct a synthetic room seen by a Kinect-like sensor, written in the TUM RGB-D layout.

    python examples/tum_like.py [--frames 60 --width 160 --height 120 --depth-offset 0.004]

The frames come from the synthetic generator with Kinect-like depth noise, quantisation and dropouts;
they are written like a TUM RGB-D recording (rgb.txt, depth.txt, groundtruth.txt, calibration.txt) with
the depth clock a few milliseconds off the colour clock, so the reader has to pair the two streams by
nearest timestamp as it does on real TUM data. The sequence goes to runs/examples/tum_like-seq (with
the scene's gt_mesh.ply), the reconstruction (``taichi-remix fuse``, preset lite, then
``taichi-remix eval``) to runs/examples/tum_like.
"""

import shutil
import tempfile
import time
from pathlib import Path

from _common import build_sequence, fuse_and_evaluate, parser


def write(folder: Path, frames: int, width: int, height: int, depth_offset: float) -> None:
    from taichi_remix.io.export import export_sequence
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.synth import generate

    with tempfile.TemporaryDirectory() as tmp:
        source = open_sequence(generate(Path(tmp) / "synth", "room", frames, width, height, noise="kinect",
                                        seed=1))
        export_sequence(source, folder, "tum", source.intrinsics, depth_offset=depth_offset)
        shutil.copy(Path(tmp) / "synth" / "gt_mesh.ply", folder / "gt_mesh.ply")
    print(f"wrote {frames} Kinect-like frames ({width}x{height}) in the TUM layout to {folder}, depth clock "
          f"{1000 * depth_offset:+.0f} ms")


def main() -> None:
    p = parser(__doc__, frames=60, width=160, height=120)
    p.add_argument("--depth-offset", type=float, default=0.004,
                   help="seconds between the depth and the colour clock (default %(default)s)")
    args = p.parse_args()
    started = time.perf_counter()
    seq = args.out / "tum_like-seq"
    build_sequence(seq, args.rebuild, lambda folder: write(folder, args.frames, args.width, args.height,
                                                           args.depth_offset))
    fuse_and_evaluate(seq, args.out / "tum_like", started)


if __name__ == "__main__":
    main()
