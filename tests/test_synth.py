"""The synthetic sequence generator: file formats, determinism and, above all, exact ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from taichi_remix.errors import UserError
from taichi_remix.geometry import Intrinsics, backproject, so3_log
from taichi_remix.io.images import read_color, read_depth
from taichi_remix.io.mesh import read_ply
from taichi_remix.io.trajectory import read_tum
from taichi_remix.synth import SCENES, generate
from taichi_remix.synth.generate import intrinsics, sequence_rngs
from taichi_remix.synth.noise import MAX_RANGE, MIN_RANGE, depth_sigma, kinect, quantisation_step
from taichi_remix.synth.primitives import CHORD_TOL, Box, Cylinder, Sphere
from taichi_remix.synth.raycast import Renderer
from taichi_remix.synth.texture import Material
from taichi_remix.synth.trajectory import camera_path

W, H, FRAMES = 160, 120, 8
MAT = Material("checker", ((0.2, 0.3, 0.4), (0.8, 0.7, 0.6)))


def _world(scene: str = "room", seed: int = 0):
    return SCENES[scene](sequence_rngs(seed)[0])


def _poses(scene: str, frames: int, seed: int = 0) -> np.ndarray:
    return camera_path(_world(scene, seed), frames, sequence_rngs(seed)[1], start=seed * 0.6180339887)


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("synth") / "clean", "room", FRAMES, W, H, "none", seed=0)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("synth") / "noisy", "room", FRAMES, W, H, "kinect", seed=0)


def _calibration(seq: Path) -> Intrinsics:
    fx, fy, cx, cy = map(float, (seq / "calibration.txt").read_text().split())
    return Intrinsics(fx, fy, cx, cy, W, H)


def _list(seq: Path, kind: str) -> list[tuple[str, str]]:
    lines = (seq / f"{kind}.txt").read_text().splitlines()
    assert all(line.startswith("#") for line in lines[:3])
    return [tuple(line.split()) for line in lines[3:]]


def _depth(seq: Path, i: int) -> np.ndarray:
    _, name = _list(seq, "depth")[i]
    return read_depth(seq / name, 5000.0)[0].astype(np.float64)


def _mesh_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Upper bound of the distance of points to a mesh: the nearest of the triangles nearest by centroid.

    Points not within 1 mm of their 32 candidates try 1024 (small objects' fine triangles crowd
    the candidates of the surface beneath them). trimesh.proximity needs rtree, not installed here.
    """
    tri = mesh.triangles
    tree = cKDTree(tri.mean(axis=1))

    def nearest(pts: np.ndarray, k: int) -> np.ndarray:
        _, cand = tree.query(pts, k=k)
        closest = trimesh.triangles.closest_point(tri[cand.ravel()], np.repeat(pts, k, axis=0))
        return np.linalg.norm(closest - np.repeat(pts, k, axis=0), axis=1).reshape(-1, k).min(axis=1)

    dist = nearest(points, 32)
    far = dist > 0.001
    if far.any():
        dist[far] = nearest(points[far], 1024)
    return dist


# Files and formats ------------------------------------------------------------------------------

def test_files_and_formats(clean):
    stamps = [f"{1.0 + i / 30:.6f}" for i in range(FRAMES)]
    for kind in ("rgb", "depth"):
        assert _list(clean, kind) == [(ts, f"{kind}/{ts}.png") for ts in stamps]
    rgb = read_color(clean / "rgb" / f"{stamps[0]}.png")
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    import cv2
    raw = cv2.imread(str(clean / "depth" / f"{stamps[0]}.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (H, W)

    ts, poses = read_tum(clean / "groundtruth.txt")
    np.testing.assert_array_equal(ts, [float(s) for s in stamps])
    np.testing.assert_allclose(poses, _poses("room", FRAMES), atol=1e-8)

    intr = _calibration(clean)
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (525 * W / 640, 525 * W / 640, (W - 1) / 2, (H - 1) / 2)
    meta = json.loads((clean / "scene.json").read_text())
    assert {k: meta[k] for k in ("scene", "frames", "width", "height", "noise", "seed", "depth_scale")} == \
        {"scene": "room", "frames": FRAMES, "width": W, "height": H, "noise": "none", "seed": 0,
         "depth_scale": 5000.0}
    assert meta["intrinsics"]["fx"] == intr.fx and "version" in meta

    mesh = read_ply(clean / "gt_mesh.ply")
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 10_000
    assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
    cloud = read_ply(clean / "gt_points.ply")
    assert isinstance(cloud, trimesh.PointCloud) and len(cloud.vertices) > 10_000
    fields = cloud.metadata["_ply_raw"]["vertex"]["data"].dtype.names
    assert {"red", "green", "blue", "nx", "ny", "nz"} <= set(fields)
    # One point per 1 cm voxel (the file's float32 coordinates may move a rare point over a boundary).
    cells = np.floor(np.round(cloud.vertices / 0.01, 4)).astype(np.int64)
    assert len(np.unique(cells, axis=0)) > 0.999 * len(cells)


def test_deterministic_and_progress(tmp_path):
    seen: list[int] = []
    a = generate(tmp_path / "a", "room", 3, 80, 60, "kinect", seed=5, progress=seen.append)
    b = generate(tmp_path / "b", "room", 3, 80, 60, "kinect", seed=5)
    assert seen == [0, 1, 2]
    for ts, name in _list(a, "depth") + _list(a, "rgb"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert (a / "gt_points.ply").read_bytes() == (b / "gt_points.ply").read_bytes()
    assert not np.allclose(_poses("room", 3, seed=5), _poses("room", 3, seed=6))


@pytest.mark.parametrize("kwargs", [{"scene": "attic"}, {"noise": "gauss"}, {"frames": 0}, {"width": 8},
                                    {"height": 15}, {"seed": -1}])
def test_bad_arguments(tmp_path, kwargs):
    with pytest.raises(UserError):
        generate(tmp_path / "out", **kwargs)


def test_refuses_non_empty_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(UserError, match="not empty"):
        generate(tmp_path, frames=1, width=16, height=16)
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError):
        generate(tmp_path / "file", frames=1, width=16, height=16)


# Ground truth ------------------------------------------------------------------------------------

def test_frames_agree_through_ground_truth_poses(clean):
    intr = _calibration(clean)
    _, poses = read_tum(clean / "groundtruth.txt")
    d0, d3 = _depth(clean, 0), _depth(clean, 3)
    p0 = backproject(d0, intr, poses[0])
    p3 = backproject(d3, intr, poses[3])
    view0, view3 = (Renderer(_world(), intr).render(poses[k]) for k in (0, 3))
    n0, n3 = view0.normals[d0 > 0], view3.normals[d3 > 0]
    dist, j = cKDTree(p3).query(p0)
    # Pairs on the same surface where the clouds overlap (a different surface's normal means an edge).
    pair = (dist < 0.03) & (np.einsum("ij,ij->i", n0, n3[j]) > 0.9)
    assert pair.mean() > 0.6
    residual = np.abs(np.einsum("ij,ij->i", p0[pair] - p3[j[pair]], n3[j[pair]]))
    assert np.median(residual) < 0.002 and np.percentile(residual, 95) < 0.002

    mesh = read_ply(clean / "gt_mesh.ply")
    assert _mesh_distance(mesh, np.concatenate([p0, p3])).max() < 0.002
    cloud = read_ply(clean / "gt_points.ply").vertices
    sample = cloud[np.random.default_rng(0).choice(len(cloud), 3000, replace=False)]
    assert _mesh_distance(mesh, sample).max() < 0.002


def test_depth_is_z_depth_and_mostly_valid(clean):
    intr = _calibration(clean)
    _, poses = read_tum(clean / "groundtruth.txt")
    world = _world()
    for i in range(FRAMES):
        depth = _depth(clean, i)
        assert (depth > 0).mean() > 0.9
        # Back-projected with z-depth, every pixel lands on a primitive's surface.
        assert np.abs(world.sdf(backproject(depth, intr, poses[i]))).max() < 2e-4


@pytest.mark.parametrize("scene,frames", [("room", 700), ("apartment", 1900)])
@pytest.mark.parametrize("seed", [0, 3])
def test_trajectory_is_smooth_and_clear(scene, frames, seed):
    poses = _poses(scene, frames, seed)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    turn = np.degrees(np.linalg.norm(so3_log(np.swapaxes(poses[:-1, :3, :3], 1, 2) @ poses[1:, :3, :3]), axis=1))
    assert 0.005 <= step.min() and step.max() <= 0.03
    assert turn.max() < 3.0 and np.median(turn) > 0.2
    world = _world(scene, seed)
    assert world.sdf(poses[:, :3, 3]).min() >= 0.3
    # Mostly horizontal views with some pitch: the optical axis is the third column.
    pitch = np.degrees(np.arcsin(poses[:, 2, 2]))
    assert pitch.min() > -35 and pitch.max() < 15 and pitch.std() > 2
    if scene == "apartment":  # one loop visits all four rooms through the doorways
        x, y = poses[:, 0, 3], poses[:, 1, 3]
        rooms = {(bool(a), bool(b)) for a, b in zip(x > 5.5, y > 4.5)}
        assert len(rooms) == 4


def test_small_objects_exist_and_are_seen():
    world = _world()
    small = [k for k, p in enumerate(world.primitives) if p.extent().max() < 0.08]
    assert len(small) >= 10
    renderer = Renderer(world, intrinsics(W, H))
    seen = [np.isin(renderer.render(pose).prim, small).sum() for pose in _poses("room", 60)[::10]]
    assert max(seen) >= 10


# Noise ---------------------------------------------------------------------------------------------

def test_kinect_noise_matches_model(clean, noisy):
    z_clean = np.stack([_depth(clean, i) for i in range(FRAMES)])
    z_noisy = np.stack([_depth(noisy, i) for i in range(FRAMES)])
    both = (z_clean > 0) & (z_noisy > 0)
    z = z_clean[both]
    predicted = np.sqrt(depth_sigma(z) ** 2 + quantisation_step(z) ** 2 / 12)
    ratio = (z_noisy[both] - z) / predicted
    assert abs(ratio.mean()) < 0.1 and 0.8 < ratio.std() < 1.2
    assert 0.01 < ((z_clean > 0) & (z_noisy == 0)).mean() < 0.3  # dropouts
    assert ((z_noisy == 0) | ((z_noisy >= MIN_RANGE) & (z_noisy <= MAX_RANGE))).all()
    rgb = [read_color(seq / _list(seq, "rgb")[0][1]).astype(float) for seq in (clean, noisy)]
    assert 0.5 < np.abs(rgb[0] - rgb[1]).mean() < 6


def test_kinect_range_limits():
    depth = np.tile(np.linspace(0.1, 9.0, 200), (50, 1))
    noisy, rgb = kinect(depth, np.full((50, 200, 3), 0.5), np.random.default_rng(0))
    assert ((noisy == 0) | ((noisy >= MIN_RANGE) & (noisy <= MAX_RANGE))).all()
    assert (noisy[:, depth[0] < 0.28] == 0).all() and (noisy[:, depth[0] > 6.2] == 0).all()
    assert (noisy > 0).mean() > 0.5 and rgb.min() >= 0 and rgb.max() <= 1


# Primitives ----------------------------------------------------------------------------------------

PRIMS = [Box(center=(0.3, -0.2, 0.5), material=MAT, yaw=0.7, half=np.array([0.4, 0.15, 0.3])),
         Sphere(center=(0.1, 0.2, 0.4), material=MAT, radius=0.35),
         Cylinder(center=(-0.2, 0.1, 0.3), material=MAT, yaw=0.3, radius=0.25, half_height=0.4)]


@pytest.mark.parametrize("prim", PRIMS, ids=lambda p: type(p).__name__)
def test_primitive_hits_distances_and_mesh(prim):
    rng = np.random.default_rng(1)
    origins = rng.normal(size=(20, 3)) * 2.5
    origins = origins[prim.sdf(origins) > 0.3]
    for o in origins:
        d = rng.normal(size=(3, 500)) + (prim.center - o)[:, None] * 1.5
        t = prim.intersect(o, d[0], d[1], d[2])
        hit = np.isfinite(t)
        assert hit.any() and (~hit).any()
        p = o + t[hit, None] * d[:, hit].T
        assert np.abs(prim.sdf(p)).max() < 1e-9
        # The first hit: points on the ray just before it are outside.
        before = o + (t[hit, None] - 1e-4) * d[:, hit].T
        assert (prim.sdf(before) > 0).all()
        # Misses never come near the surface along the ray's samples.
        miss = d[:, ~hit].T
        samples = o + np.linspace(0.01, 20, 400)[:, None, None] * miss[None]
        assert (prim.sdf(samples.reshape(-1, 3)) > -1e-9).all()

    q, faces, normals = prim.local_mesh(0.05)
    v = prim.to_world(q)
    assert np.abs(prim.sdf(v)).max() < 1e-9
    tri = v[faces]
    centroid = tri.mean(axis=1)
    assert np.abs(prim.sdf(centroid)).max() < CHORD_TOL
    face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (np.einsum("ij,ij->i", face_normal, centroid - prim.center) > 0).all(), "outward winding"
    assert np.allclose(np.linalg.norm(normals, axis=1), 1)
