"""Helpers shared by the benchmarks: the cached synthetic sequences, a reference surface fused at the
reference poses, and peak memory."""

import importlib
import os
import resource
import shutil
import sys
import tempfile
from pathlib import Path


def require_open3d() -> None:
    """Exit with one line when the Open3D peer cannot be imported (a bench would otherwise end in a
    worker's traceback): its wheels need ``pip install -e '.[bench]'`` and, on Debian, ``libusb-1.0-0``."""
    try:
        importlib.import_module("open3d")
    except ImportError as e:
        raise SystemExit(f"bench: Open3D, the peer, cannot be imported ({e}); pip install -e '.[bench]' and, on "
                         "Debian, apt-get install libusb-1.0-0") from None


def shared_data() -> Path:
    """The folder of real fixtures beside the repository, or ``$TAICHI_REMIX_SHARED_DATA`` (as the tests
    find it), so a bench run from a worktree elsewhere finds them too."""
    default = Path(__file__).resolve().parents[2] / "shared" / "data"
    return Path(os.environ.get("TAICHI_REMIX_SHARED_DATA", default))


def rss_mib() -> float:
    """Peak resident memory of this process so far (ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def synthetic(args) -> str:
    """The cached synthetic sequence of these parameters (generated on first use)."""
    from taichi_remix.synth import generate
    from taichi_remix.synth.generate import GENERATOR_VERSION

    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "taichi-remix" / "bench"
    key = (f"{args.scene}-{args.frames}f-{args.width}x{args.height}-{args.noise}-seed{args.seed}"
           f"-v{GENERATOR_VERSION}")
    path = base / key
    if (path / "groundtruth.txt").is_file():
        return str(path)
    base.mkdir(parents=True, exist_ok=True)
    print(f"generating {args.frames} synthetic frames into {path} (cached for later runs)", file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=base))
    try:
        generate(tmp, scene=args.scene, frames=args.frames, width=args.width, height=args.height,
                 noise=args.noise, seed=args.seed)
        tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return str(path)


def depth_cut(seq_path: str, frames: int, max_depth: float, out: Path) -> str:
    """A copy of a sequence in ``out`` whose first ``frames`` depth images read nothing beyond
    ``max_depth`` metres: the range both systems of a bench fuse (Open3D's depth_max, our
    ``sensor.max_depth``), so that the reference fused from it and `taichi-remix eval`'s culling by its
    depth judge the same surfaces the systems could see."""
    import cv2
    import numpy as np

    from taichi_remix.io.sequence import open_sequence

    seq, root = open_sequence(seq_path), Path(seq_path).resolve()  # the folder given (with its camera files)
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(root, out)
    for record in seq.records[:frames]:
        path = out / record.depth_path.resolve().relative_to(root)
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        raw[raw.astype(np.float64) > max_depth * seq.depth_scale] = 0
        if not cv2.imwrite(str(path), raw):
            raise SystemExit(f"{path}: cannot write the cut depth image")
    return str(out)


def points_reference(seq_path: str, frames: int, out: Path, spacing: float = 0.01) -> Path:
    """A reference that no fusion method shaped: the depth pixels of the first ``frames`` frames
    back-projected at their reference poses, one point per ``spacing`` cube, written as a PLY point cloud
    to ``out`` (a fused reference is Open3D's own TSDF, which favours Open3D's mesh)."""
    import numpy as np
    import trimesh

    from taichi_remix.geometry import pixel_rays
    from taichi_remix.io.sequence import open_sequence

    seq = open_sequence(seq_path)
    clouds = []
    for i, frame in zip(range(frames), seq):
        if frame.gt_pose is None:
            raise SystemExit(f"{seq_path}: frame {i} has no reference pose to place its depth at")
        ok = frame.depth > 0
        cam = (pixel_rays(frame.intrinsics) * frame.depth[..., None])[ok]
        clouds.append(cam @ frame.gt_pose[:3, :3].T + frame.gt_pose[:3, 3])
    points = np.concatenate(clouds)
    _, first = np.unique(np.floor(points / spacing).astype(np.int64), axis=0, return_index=True)
    tmp = out.with_name(out.name + ".tmp.ply")
    trimesh.PointCloud(points[np.sort(first)]).export(tmp)
    os.replace(tmp, out)
    return out


def fused_reference(seq_path: str, frames: int, out: Path, voxel: float = 0.01, max_depth: float = 10.0) -> Path:
    """The reference surface of a sequence without a ground-truth mesh (real frames): its first ``frames``
    frames fused at their reference poses by Open3D's VoxelBlockGrid (``voxel``, Open3D's default
    truncation of 8 voxels, depth up to ``max_depth``, every observed voxel kept), written as PLY to
    ``out``."""
    import numpy as np
    import open3d as o3d
    import open3d.core as o3c
    import trimesh

    from taichi_remix.io.sequence import open_sequence

    seq = open_sequence(seq_path)
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32),
                                        ((1), (1), (3)), voxel, 8, 100_000, device)
    K = o3c.Tensor(np.asarray(seq.intrinsics.K, dtype=np.float64))
    for i, frame in zip(range(frames), seq):
        if frame.gt_pose is None:
            raise SystemExit(f"{seq_path}: frame {i} has no reference pose to fuse the reference surface at")
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(frame.depth * 1000.0).astype(np.uint16)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.rgb)))
        extrinsic = o3c.Tensor(np.linalg.inv(frame.gt_pose), o3c.Dtype.Float64)
        blocks = vbg.compute_unique_block_coordinates(depth, K, extrinsic, 1000.0, max_depth)
        vbg.integrate(blocks, depth, color, K, extrinsic, 1000.0, max_depth)
    mesh = vbg.extract_triangle_mesh(weight_threshold=0.5).to_legacy()
    tmp = out.with_name(out.name + ".tmp.ply")
    trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=False).export(tmp)
    os.replace(tmp, out)
    return out
