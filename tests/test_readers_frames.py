"""Frame-folder readers: 7-Scenes/3DMatch, Replica, ScanNet, generic; the real fixtures."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from reader_fixtures import (
    H,
    W,
    error_of,
    make_generic,
    pose_rows,
    write_depth,
    write_matrix,
    write_rgb,
)

from taichi_remix.errors import UserError
from taichi_remix.io.sequence import open_sequence


def make_3dmatch(root: Path) -> Path:
    write_matrix(root / "camera-intrinsics.txt", np.array([[30, 0, 15.5], [0, 31, 11.5], [0, 0, 1]]))
    for seq, numbers in (("seq-02", (0, 3)), ("seq-01", (0, 1))):
        for n in numbers:
            stem = root / seq / f"frame-{n:06d}"
            write_rgb(stem.with_name(stem.name + ".color.png"))
            write_depth(stem.with_name(stem.name + ".depth.png"), 1500, invalid=65535)
            if n != 1:
                write_matrix(stem.with_name(stem.name + ".pose.txt"), pose_rows(n + 10 * int(seq[-1])))
    (root / "seq-02" / "frame-000003.pose.txt").write_text("-inf " * 16 + "\n")
    return root


def test_3dmatch_frames_seqs_timestamps_depth_and_poses(tmp_path):
    seq = open_sequence(make_3dmatch(tmp_path))
    assert seq.layout == "3dmatch" and len(seq) == 4
    # seq-01 frames 0, 1 -> 0, 1; seq-02 starts after seq-01's last frame: 2 + (0, 3).
    np.testing.assert_allclose(seq.timestamps, [0, 1, 2, 5])
    assert seq.records[2].rgb_path.parent.name == "seq-02"
    assert (seq.intrinsics.fx, seq.intrinsics.cy, seq.intrinsics.width) == (30, 11.5, W)
    frame = seq[0]
    assert frame.depth[0, 0] == 0 and frame.depth[5, 5] == pytest.approx(1.5)  # 65535 -> missing
    np.testing.assert_allclose(frame.gt_pose, pose_rows(10))
    assert seq[1].gt_pose is None  # no pose file
    assert seq[3].gt_pose is None  # inf pose
    assert open_sequence(tmp_path, dataset="7scenes").layout == "3dmatch"


def test_3dmatch_malformed_inputs(tmp_path):
    root = make_3dmatch(tmp_path / "badpose")
    (root / "seq-01" / "frame-000000.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n")
    assert "frame-000000.pose.txt: line 3" in error_of(path=root)

    root = make_3dmatch(tmp_path / "lone")
    (root / "seq-02" / "frame-000003.color.png").unlink()
    message = error_of(path=root)
    assert "frame-000003.depth.png" in message and "without a colour image" in message

    root = make_3dmatch(tmp_path / "nocam")
    (root / "camera-intrinsics.txt").unlink()
    assert "camera-intrinsics.txt" in error_of(path=root)


def test_3dmatch_real_fixture(shared_data):
    seq = open_sequence(shared_data / "3dmatch_seq01_nvblox")
    assert seq.layout == "3dmatch" and len(seq) == 5
    np.testing.assert_allclose(seq.timestamps, [0, 1, 2, 116, 422])
    intr = seq.intrinsics
    assert intr.fx == pytest.approx(570.342205) and intr.fy == pytest.approx(570.342205)
    assert (intr.cx, intr.cy, intr.width, intr.height) == (320, 240, 640, 480)
    frame = seq[3]
    raw = cv2.imread(str(seq.records[3].depth_path), cv2.IMREAD_UNCHANGED)
    valid = (raw > 0) & (raw < 65535)
    np.testing.assert_allclose(frame.depth[valid], raw[valid] / 1000.0, rtol=1e-6)
    assert np.all(frame.depth[~valid] == 0) and frame.rgb.shape == (480, 640, 3)
    np.testing.assert_allclose(frame.gt_pose[:3, 3], [1.779847, 1.100685, 0.744543])


# ---------------------------------------------------------------------------------------------- Replica

def make_replica(root: Path, scale: float = 1000.0) -> Path:
    scene = root / "room0"
    for n in range(3):
        write_rgb(scene / "results" / f"frame{n:06d}.jpg")
        write_depth(scene / "results" / f"depth{n:06d}.png", 2000 + n)
    (scene / "traj.txt").write_text("".join(" ".join(f"{v:g}" for v in pose_rows(k).ravel()) + "\n"
                                            for k in range(5)))
    (root / "cam_params.json").write_text(
        f'{{"camera": {{"w": {W}, "h": {H}, "fx": 30, "fy": 31, "cx": 15.5, "cy": 11.5, "scale": {scale}}}}}')
    return root


def test_replica_from_parent_and_scene_folder(tmp_path):
    root = make_replica(tmp_path)
    for path in (root, root / "room0"):
        seq = open_sequence(path)
        assert seq.layout == "replica" and len(seq) == 3  # 5 poses, 3 image pairs
        np.testing.assert_allclose(seq.timestamps, [0, 1, 2])
        assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.width) == (30, 31, W)
        assert seq.depth_scale == 1000.0  # from cam_params.json
        frame = seq[2]
        assert frame.depth[5, 5] == pytest.approx(2.002) and frame.depth[0, 0] == 0
        np.testing.assert_allclose(frame.gt_pose, pose_rows(2))


def test_replica_default_scale_and_several_scenes(tmp_path):
    root = make_replica(tmp_path)
    (root / "cam_params.json").write_text(f'{{"camera": {{"w": {W}, "h": {H}, "fx": 30, "fy": 31, '
                                          '"cx": 15.5, "cy": 11.5}}')
    assert open_sequence(root).depth_scale == 6553.5
    (root / "room1" / "results").mkdir(parents=True)
    message = error_of(path=root)
    assert "room0" in message and "room1" in message


def test_replica_bad_cam_params(tmp_path):
    root = make_replica(tmp_path)
    (root / "cam_params.json").write_text('{"camera": {"w": 32, "h": 24, "fx": "a", "fy": 1, "cx": 1, '
                                          '"cy": 1}}')
    message = error_of(path=root)
    assert "cam_params.json" in message and "'fx'" in message
    (root / "cam_params.json").write_text('{"camera": ')
    assert "cam_params.json: not valid JSON" in error_of(path=root)


@pytest.mark.parametrize("entry, words", [('"fx": NaN', "'fx' must be a finite number, got nan"),
                                          ('"w": 1e400', "'w' must be a finite number, got inf"),
                                          ('"w": 31.5', "'w' must be a whole number of pixels"),
                                          ('"h": -24', "'h' must be a whole number of pixels")])
def test_replica_non_finite_or_impossible_camera_numbers_are_one_line_errors(tmp_path, entry, words):
    root = make_replica(tmp_path)
    key = entry.split(":")[0]
    rest = ", ".join(f'"{k}": {v}' for k, v in (("w", W), ("h", H), ("fx", 30), ("fy", 31), ("cx", 15.5),
                                                 ("cy", 11.5)) if f'"{k}"' != key)
    (root / "cam_params.json").write_text(f'{{"camera": {{{entry}, {rest}}}}}')
    message = error_of(path=root)
    assert "cam_params.json" in message and words in message and "\n" not in message, message


def test_generic_intrinsic_json_with_infinite_size_is_a_one_line_error(tmp_path):
    root = make_generic(tmp_path)
    path = root / "intrinsic.json"
    path.write_text(path.read_text().replace(f'"width": {W}', '"width": 1e400'))
    message = error_of(path=root)
    assert "intrinsic.json" in message and "'width' must be a finite number, got inf" in message


def test_replica_real_fixture(shared_data):
    for path in (shared_data / "replica_office0_nvblox", shared_data / "replica_office0_nvblox" / "office0"):
        seq = open_sequence(path)
        assert seq.layout == "replica" and len(seq) == 4
        intr = seq.intrinsics
        assert (intr.fx, intr.fy, intr.cx, intr.cy) == (600, 600, 599.5, 339.5)
        assert (intr.width, intr.height) == (1200, 680)
        assert seq.depth_scale == 6553.5
    frame = seq[1]
    raw = cv2.imread(str(seq.records[1].depth_path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(frame.depth, raw / 6553.5, rtol=1e-6)
    traj = np.loadtxt(path / "traj.txt", max_rows=2)
    np.testing.assert_allclose(frame.gt_pose, traj[1].reshape(4, 4))
    assert frame.rgb.shape == (680, 1200, 3)


# ---------------------------------------------------------------------------------------------- ScanNet

def test_scannet_numeric_order_inf_pose_and_colour_resize(tmp_path, capsys):
    for n in (10, 2, 0):
        write_rgb(tmp_path / "color" / f"{n}.jpg", w=2 * W, h=2 * H)
        write_depth(tmp_path / "depth" / f"{n}.png", 1234)
        write_matrix(tmp_path / "pose" / f"{n}.txt", pose_rows(n))
    (tmp_path / "pose" / "2.txt").write_text("-inf " * 16)
    K4 = np.eye(4)
    K4[:3, :3] = [[30, 0, 15.5], [0, 31, 11.5], [0, 0, 1]]
    write_matrix(tmp_path / "intrinsic" / "intrinsic_depth.txt", K4)
    seq = open_sequence(tmp_path)
    assert seq.layout == "scannet" and len(seq) == 3
    np.testing.assert_allclose(seq.timestamps, [0, 2, 10])
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.width) == (30, 31, W)
    assert seq[1].gt_pose is None
    frame = seq[2]
    np.testing.assert_allclose(frame.gt_pose, pose_rows(10))
    assert frame.rgb.shape == (H, W, 3) and frame.depth[5, 5] == pytest.approx(1.234)
    assert "resized" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- generic

def test_generic_natural_order_intrinsics_and_tum_trajectory_by_order(tmp_path):
    root = make_generic(tmp_path)
    (root / "trajectory.txt").write_text("".join(f"{k} {k} 0 0 0 0 0 1\n" for k in (5, 6, 7)))
    seq = open_sequence(root)
    assert seq.layout == "generic" and len(seq) == 3
    assert [r.rgb_path.stem for r in seq.records] == ["1", "2", "10"]
    np.testing.assert_allclose(seq.timestamps, [0, 1, 2])
    intr = seq.intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (30, 31, 15.5, 11.5)
    assert seq.depth_scale == 1000.0 and seq[0].depth[5, 5] == pytest.approx(1.5)
    np.testing.assert_allclose(seq[2].gt_pose, pose_rows(7))


def test_generic_trajectory_by_timestamp_and_open3d_log(tmp_path):
    root = make_generic(tmp_path)
    (root / "groundtruth.txt").write_text("0 4 0 0 0 0 0 1\n2 6 0 0 0 0 0 1\n")
    seq = open_sequence(root)
    assert seq[1].gt_pose is None
    np.testing.assert_allclose(seq[2].gt_pose, pose_rows(6))

    (root / "groundtruth.txt").unlink()
    block = "0 0 0\n" + "\n".join(" ".join(map(str, row)) for row in pose_rows(3)) + "\n"
    (root / "trajectory.log").write_text(block * 2)
    assert "trajectory.log: 2 poses for 3 frames" in error_of(path=root)
    (root / "trajectory.log").write_text(block * 3)
    np.testing.assert_allclose(open_sequence(root)[1].gt_pose, pose_rows(3))


def test_generic_lone_stem_and_missing_intrinsics(tmp_path):
    root = make_generic(tmp_path)
    write_rgb(root / "color" / "7.png")
    message = error_of(path=root)
    assert "7.png" in message and "without a depth image" in message
    (root / "color" / "7.png").unlink()
    (root / "intrinsic.json").unlink()
    message = error_of(path=root)
    assert "intrinsic.json" in message and "--intrinsics" in message


def test_generic_pixel_problems_name_the_file(tmp_path, capsys):
    root = make_generic(tmp_path)
    (root / "depth" / "2.png").write_bytes(b"\x89PNG garbage, not an image")
    with pytest.raises(UserError, match=r"depth/2\.png: not a readable image"):
        open_sequence(root)[1]

    write_depth(root / "depth" / "2.png", 1500, w=W + 2)
    with pytest.raises(UserError, match=r"depth/2\.png: depth image is 34x24"):
        open_sequence(root)[1]

    write_depth(root / "depth" / "2.png", 1500)
    write_rgb(root / "color" / "2.png", w=W + 2)
    with pytest.raises(UserError, match=r"color/2\.png: colour image is 34x24"):
        open_sequence(root)[1]

    write_rgb(root / "color" / "2.png")
    assert cv2.imwrite(str(root / "depth" / "2.png"), np.full((H, W), 7, np.uint8))
    with pytest.raises(UserError, match=r"depth/2\.png: depth image must be 16-bit") as info:
        open_sequence(root)[1]
    assert "\n" not in str(info.value)

    (root / "depth" / "2.png").unlink()
    tiff = np.full((H, W), 1.25, np.float32)
    tiff[0, 0], tiff[0, 1] = np.nan, np.inf
    assert cv2.imwrite(str(root / "depth" / "2.tiff"), tiff)
    capsys.readouterr()
    depth = open_sequence(root)[1].depth
    assert depth[0, 0] == 0 and depth[0, 1] == 0 and depth[5, 5] == pytest.approx(1.25)
    err = capsys.readouterr().err
    assert "2.tiff: 2 NaN/inf depth values" in err and len(err.splitlines()) == 1
