"""Reconstruct a synthetic room (exact depth, TUM layout) and evaluate it against its exact ground truth.

    python examples/synthetic_room.py [--scene apartment] [--frames 60 --width 160 --height 120]

Writes the sequence with ``taichi-remix synth`` into runs/examples/synthetic_<scene>-seq (ground-truth
poses, gt_mesh.ply), then runs ``taichi-remix fuse`` (preset lite) and ``taichi-remix eval`` into
runs/examples/synthetic_<scene>.
"""

import time

from _common import build_sequence, fuse_and_evaluate, parser, taichi_remix


def main() -> None:
    p = parser(__doc__, frames=60, width=160, height=120)
    p.add_argument("--scene", choices=["room", "apartment"], default="room", help="procedural scene")
    args = p.parse_args()
    started = time.perf_counter()
    name = f"synthetic_{args.scene}"
    seq = args.out / f"{name}-seq"
    build_sequence(seq, args.rebuild, lambda folder: taichi_remix(
        "synth", folder, "--scene", args.scene, "--frames", args.frames, "--width", args.width,
        "--height", args.height))
    fuse_and_evaluate(seq, args.out / name, started)


if __name__ == "__main__":
    main()
