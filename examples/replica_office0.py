"""Reconstruct Replica's office0 from frames rendered off its mesh along its own camera path (Replica layout).

    python examples/replica_office0.py [--shared-data ../shared/data] [--frames 60 --every 3 --width 160]

The fixture replica_office0_nvblox (see ../shared/data/README.md) holds a 50k-face office0 mesh with vertex
colours and the 2000 camera-to-world poses of the Replica sequence. Every k-th pose from --start is
rendered (exact depth, vertex colours; 1200x680 intrinsics scaled to --width) and written in the
NICE-SLAM Replica layout (results/frameNNNNNN.jpg, depthNNNNNN.png, traj.txt, cam_params.json) into
runs/examples/replica_office0-seq, with the mesh as gt_mesh.ply. The reconstruction
(``taichi-remix fuse``, preset lite, then ``taichi-remix eval``) goes to runs/examples/replica_office0.
"""

import os
import shutil
import time
from pathlib import Path

from _common import REPO, build_sequence, fuse_and_evaluate, parser

FIXTURE = "replica_office0_nvblox"


def write(folder: Path, fixture: Path, frames: int, every: int, start: int, width: int) -> None:
    from taichi_remix.backend import init_backend
    from taichi_remix.io.export import export_sequence
    from taichi_remix.io.sequence import open_sequence
    from taichi_remix.io.trajectory import read_matrix_per_line
    from taichi_remix.synth.mesh_sequence import mesh_renderer, render_frames

    init_backend()
    full = open_sequence(fixture).intrinsics  # from cam_params.json
    intrinsics = full.scaled(width / full.width)
    poses = read_matrix_per_line(fixture / "office0" / "traj.txt")[start::every][:frames]
    renderer = mesh_renderer(fixture / "office0_mesh.ply")
    export_sequence(render_frames(renderer, poses, intrinsics), folder, "replica", intrinsics)
    shutil.copy(fixture / "office0_mesh.ply", folder / "gt_mesh.ply")
    print(f"wrote {len(poses)} frames ({intrinsics.width}x{intrinsics.height}, poses {start}::{every}) "
          f"of office0 in the Replica layout to {folder}")


def main() -> None:
    p = parser(__doc__, frames=60, width=160, height=None)
    p.add_argument("--every", type=int, default=3, help="use every k-th pose (default %(default)s; the camera "
                   "moves about 1 cm per pose)")
    p.add_argument("--start", type=int, default=0, help="first pose (default %(default)s)")
    p.add_argument("--shared-data", type=Path,
                   default=Path(os.environ.get("TAICHI_REMIX_SHARED_DATA", REPO.parent / "shared" / "data")),
                   help=f"folder holding {FIXTURE}/ (default $TAICHI_REMIX_SHARED_DATA or %(default)s)")
    args = p.parse_args()
    fixture = args.shared_data / FIXTURE
    if not (fixture / "office0_mesh.ply").is_file():
        p.error(f"{fixture} holds no office0_mesh.ply: give the shared data folder with --shared-data")
    started = time.perf_counter()
    seq = args.out / "replica_office0-seq"
    build_sequence(seq, args.rebuild, lambda folder: write(folder, fixture, args.frames, args.every, args.start,
                                                           args.width))
    fuse_and_evaluate(seq, args.out / "replica_office0", started)


if __name__ == "__main__":
    main()
