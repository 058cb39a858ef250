"""Reconstruct the living room of the synthetic apartment, seen by a Kinect-like sensor, in the 7-Scenes layout.

    python examples/sevenscenes_like.py [--frames 60 --width 160 --height 120]

The frames come from the synthetic generator with Kinect-like depth noise; they are written like a
7-Scenes / 3DMatch sequence (frame-XXXXXX.color.png, .depth.png in millimetres with 65535 for missing
depth, .pose.txt, camera-intrinsics.txt; no clock) into runs/examples/sevenscenes_like-seq, with the
scene's gt_mesh.ply. The reconstruction (``taichi-remix fuse``, preset lite, then ``taichi-remix eval``)
goes to runs/examples/sevenscenes_like.
"""

import shutil
import tempfile
import time
from pathlib import Path

from _common import build_sequence, fuse_and_evaluate, parser


def write(folder: Path, frames: int, width: int, height: int) -> None:
    from taichi_remix.io.export import export_sequence
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.synth import generate

    with tempfile.TemporaryDirectory() as tmp:
        source = open_sequence(generate(Path(tmp) / "synth", "apartment", frames, width, height,
                                        noise="kinect", seed=0))
        export_sequence(source, folder, "7scenes", source.intrinsics)
        shutil.copy(Path(tmp) / "synth" / "gt_mesh.ply", folder / "gt_mesh.ply")
    print(f"wrote {frames} Kinect-like frames ({width}x{height}) in the 7-Scenes layout to {folder}")


def main() -> None:
    args = parser(__doc__, frames=60, width=160, height=120).parse_args()
    started = time.perf_counter()
    seq = args.out / "sevenscenes_like-seq"
    build_sequence(seq, args.rebuild, lambda folder: write(folder, args.frames, args.width, args.height))
    fuse_and_evaluate(seq, args.out / "sevenscenes_like", started)


if __name__ == "__main__":
    main()
