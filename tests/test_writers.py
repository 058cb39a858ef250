"""Writers: TUM trajectories and PLY through trimesh, round trips and atomicity."""

import errno
import os
import tempfile

import numpy as np
import pytest

from taichi_remix.errors import UserError
from taichi_remix.geometry import se3_exp
from taichi_remix.io.atomic import atomic_path, write_text_atomic
from taichi_remix.io.mesh import read_ply, write_ply
from taichi_remix.io.trajectory import read_tum, write_tum

RNG = np.random.default_rng(3)


def random_poses(n):
    return se3_exp(np.concatenate([RNG.normal(size=(n, 3)), RNG.uniform(-1, 1, (n, 3))], 1))


def test_tum_round_trip_sorted_eight_columns(tmp_path):
    poses = random_poses(30)
    stamps = RNG.permutation(np.arange(30) / 30.0 + 1000.0)
    path = tmp_path / "traj.txt"
    write_tum(path, stamps, poses)
    rows = [line.split() for line in path.read_text().splitlines() if not line.startswith("#")]
    assert all(len(r) == 8 for r in rows)
    t, T = read_tum(path)
    order = np.argsort(stamps)
    np.testing.assert_allclose(t, stamps[order], atol=1e-6)
    np.testing.assert_allclose(T, poses[order], atol=1e-8)


@pytest.mark.parametrize("content, words", [
    ("1.0 0 0 0 0 0 0\n", "expected 8 numbers"),
    ("1.0 0 0 zero 0 0 0 1\n", "not a row of numbers"),
    ("1.0 0 0 0 0 0 0 0\n", "zero-length quaternion"),
    ("1.0 0 0 nan 0 0 0 1\n", "non-finite"),
    ("# only a comment\n", "no poses"),
])
def test_malformed_tum_names_file_and_line(tmp_path, content, words):
    path = tmp_path / "groundtruth.txt"
    path.write_text(content)
    with pytest.raises(UserError) as err:
        read_tum(path)
    assert words in str(err.value) and "groundtruth.txt" in str(err.value)


def test_ply_mesh_round_trip_with_colours(tmp_path):
    vertices = RNG.normal(size=(20, 3))
    faces = RNG.integers(0, 20, (30, 3))
    colors = RNG.uniform(0, 1, (20, 3))
    write_ply(tmp_path / "mesh.ply", vertices, faces, colors)
    mesh = read_ply(tmp_path / "mesh.ply")
    np.testing.assert_allclose(mesh.vertices, vertices, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], np.round(colors * 255).astype(np.uint8))


def test_ply_point_cloud_round_trip_with_colours(tmp_path):
    points = RNG.normal(size=(100, 3))
    colors = RNG.integers(0, 256, (100, 3)).astype(np.uint8)
    write_ply(tmp_path / "cloud.ply", points, colors=colors, normals=points)
    cloud = read_ply(tmp_path / "cloud.ply")
    np.testing.assert_allclose(cloud.vertices, points, atol=1e-6)
    np.testing.assert_array_equal(cloud.colors[:, :3], colors)
    assert b"property float nx" in (tmp_path / "cloud.ply").read_bytes()[:400]


def test_failed_write_keeps_previous_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "traj.txt"
    write_text_atomic(path, "old\n")
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_text("half a trajectory")
            raise RuntimeError("crash while writing")
    assert path.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["traj.txt"]


def test_write_into_missing_or_unwritable_folder_is_a_user_error(tmp_path, monkeypatch):
    with pytest.raises(UserError, match="does not exist"):
        write_text_atomic(tmp_path / "absent" / "x.txt", "x")
    (tmp_path / "file").write_text("")
    with pytest.raises(UserError, match="cannot write here"):
        write_text_atomic(tmp_path / "file" / "x.txt", "x")

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)  # root ignores chmod, so simulate the refusal
    with pytest.raises(UserError, match="Permission denied"):
        write_text_atomic(tmp_path / "x.txt", "x")


def test_disk_full_keeps_previous_file(tmp_path):
    path = tmp_path / "mesh.ply"
    write_text_atomic(path, "old mesh")
    with pytest.raises(UserError, match="No space left"):
        with atomic_path(path) as tmp:
            tmp.write_text("part of a mesh")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert path.read_text() == "old mesh" and os.listdir(tmp_path) == ["mesh.ply"]


def test_unreadable_ply_is_a_user_error(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(UserError, match="bad.ply"):
        read_ply(bad)
