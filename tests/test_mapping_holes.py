"""Hole filling: a patch of wall that no depth image ever shows, surrounded by observed wall, is covered
by the mixed mesh and left open by the fusion meshes."""

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from taichi_remix.config_files import load_config
from taichi_remix.eval.mesh_metrics import surface_samples
from taichi_remix.geometry import pixel_rays, transform_points
from taichi_remix.io.sequence import open_sequence
from taichi_remix.synth import generate

pytestmark = pytest.mark.usefixtures("taichi_backend")

RADIUS = 0.10  # metres of wall blanked around the hole's centre: two coarse voxels across
STEPS = 100
RAYS = 1024


def world_points(frame) -> np.ndarray:
    """[H, W, 3] world point of every pixel (depth 0 gives the camera centre)."""
    cam = pixel_rays(frame.intrinsics) * frame.depth[..., None]
    return transform_points(frame.gt_pose, cam.reshape(-1, 3)).reshape(cam.shape)


def coverage(mesh, points: np.ndarray, within: float = 0.03) -> float:
    """Share of ``points`` with the mesh's surface within ``within`` metres."""
    if not len(mesh.faces):
        return 0.0
    samples = surface_samples(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), 0.005)
    return float(np.mean(cKDTree(samples).query(points)[0] < within))


def test_the_mixed_mesh_covers_a_hole_the_fusion_meshes_leave_open(tmp_path):
    from taichi_remix.mapping.mesh import mixed_mesh
    from taichi_remix.mapping.online import OnlineMap
    from taichi_remix.pose_store import PoseStore
    from taichi_remix.volume.coarse import CoarseGrid
    from taichi_remix.volume.mesh import extract_mesh
    from taichi_remix.volume.sparse import SparseVolume

    seq = generate(tmp_path / "seq", frames=20, width=160, height=120)
    frames = list(open_sequence(str(seq)))
    middle = frames[10]
    points = world_points(middle)
    # the hole's centre: the farthest point of the middle of the image at 1.2-2 m height, on a wall
    h, w = middle.depth.shape
    depth = np.zeros_like(middle.depth)
    window = (slice(h // 4, 3 * h // 4), slice(w // 4, 3 * w // 4))
    depth[window] = middle.depth[window]
    depth[(points[..., 2] < 1.2) | (points[..., 2] > 2.0)] = 0
    centre = points[np.unravel_index(np.argmax(depth), depth.shape)]
    blanked = []
    for f in frames:
        hole = np.linalg.norm(world_points(f) - centre, axis=-1) < RADIUS
        blanked.append(dataclasses.replace(f, depth=np.where(hole, 0.0, f.depth).astype(np.float32)))
    assert sum(int((f.depth != b.depth).sum()) for f, b in zip(frames, blanked)) > 400

    cfg = load_config(config="synthetic", overrides=["mapping.warmup_iterations=0", "mapping.map_every=0",
                                                     f"mapping.rays_per_step={RAYS}"])
    coarse = CoarseGrid(cfg.coarse)
    fine = SparseVolume(0.01, 0.03, extent=(20.0, 20.0, 20.0), with_color=True)
    poses = PoseStore(cfg.mapping.keyframe_every)
    mapping = OnlineMap(cfg, coarse, poses)
    for f in blanked:
        fine.integrate(f.depth, f.rgb, f.intrinsics, f.gt_pose)
        keyframe = poses.add(f.index, f.gt_pose) if poses.is_keyframe(f.index) else None
        if keyframe is not None:
            coarse.integrate(f.index, f.depth, f.rgb, f.intrinsics, f.gt_pose)
        mapping.on_frame(f, f.gt_pose, keyframe)
    mapping.mapper.threads = 1
    for _ in range(STEPS):
        mapping.mapper.step()

    truth = trimesh.load(seq / "gt_points.ply").vertices
    inside = truth[np.linalg.norm(truth - centre, axis=1) < 0.5 * RADIUS]  # out of 3 cm reach of the rim
    assert len(inside) > 20
    mixed, fused, grid = mixed_mesh(mapping.field, 0.02, threads=1), extract_mesh(fine), extract_mesh(coarse.volume)
    shares = {name: coverage(m, inside) for name, m in (("mixed", mixed), ("fine", fused), ("coarse", grid))}
    print(", ".join(f"{name} covers {100 * v:.0f} %" for name, v in shares.items()) + " of the hole")
    assert shares["mixed"] > 0.9 and shares["fine"] < 0.2 and shares["coarse"] < 0.2
