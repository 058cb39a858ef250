"""Dataset readers: every layout on tiny synthetic folders, the real fixtures, and malformed inputs."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from taichi_remix.errors import UserError
from taichi_remix.io.sequence import LAYOUTS, detect_layout, open_sequence

W, H = 32, 24


# ---------------------------------------------------------------------------------------------- helpers

def write_rgb(path: Path, w: int = W, h: int = H, value: int = 100) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.zeros((h, w, 3), np.uint8)
    image[..., 2] = value  # red in OpenCV's BGR order
    assert cv2.imwrite(str(path), image)
    return path


def write_depth(path: Path, value: int, w: int = W, h: int = H, invalid: int = 0) -> Path:
    """A uint16 depth image of ``value`` with pixel (0, 0) set to ``invalid``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    raw = np.full((h, w), value, np.uint16)
    raw[0, 0] = invalid
    assert cv2.imwrite(str(path), raw)
    return path


def pose_rows(tx: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = tx
    return pose


def write_matrix(path: Path, matrix: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:.6f}" for v in row) for row in matrix) + "\n")


def error_of(**kwargs) -> str:
    """The message of the UserError that open_sequence raises (asserting that it is one line)."""
    with pytest.raises(UserError) as info:
        open_sequence(**kwargs)
    message = str(info.value)
    assert "\n" not in message
    return message


def make_tum(root: Path, n: int = 4, calibration: str | None = "30 31 15.5 11.5 0.1 -0.2 0 0 0") -> Path:
    """rgb at 1.0 + 0.1 k, depth 4 ms later, ground truth 1 ms after rgb for all frames but the last."""
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(n):
        t = 1.0 + 0.1 * k
        write_rgb(root / "rgb" / f"{t:.6f}.png")
        write_depth(root / "depth" / f"{t + 0.004:.6f}.png", 5000 * (k + 1))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
        if k < n - 1:
            gt_lines.append(f"{t + 0.001:.6f} {k} 0 0 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    if calibration is not None:
        (root / "calibration.txt").write_text(calibration + "\n")
    return root


def make_generic(root: Path, stems: tuple[str, ...] = ("2", "10", "1")) -> Path:
    for s in stems:
        write_rgb(root / "color" / f"{s}.png")
        write_depth(root / "depth" / f"{s}.png", 1500)
    K = [30.0, 0, 0, 0, 31.0, 0, 15.5, 11.5, 1]  # column-major
    (root / "intrinsic.json").write_text(f'{{"width": {W}, "height": {H}, "intrinsic_matrix": {K}}}')
    return root


# ---------------------------------------------------------------------------------------------- TUM

def test_tum_frames_timestamps_intrinsics_depth_and_ground_truth(tmp_path):
    seq = open_sequence(make_tum(tmp_path))
    assert seq.layout == "tum" and len(seq) == 4
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.1, 1.2, 1.3])
    intr = seq.intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (30, 31, 15.5, 11.5, W, H)
    frame = seq[1]
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (H, W, 3)
    assert tuple(frame.rgb[5, 5]) == (100, 0, 0)  # RGB order
    assert frame.depth.dtype == np.float32 and frame.depth[0, 0] == 0
    assert frame.depth[3, 3] == pytest.approx(2.0)  # 10000 / 5000
    np.testing.assert_allclose(frame.gt_pose, pose_rows(1.0))
    assert seq[3].gt_pose is None  # no ground truth within the tolerance


def test_tum_intrinsics_from_folder_name_flag_or_error(tmp_path):
    fr2 = open_sequence(make_tum(tmp_path / "rgbd_dataset_freiburg2_desk", calibration=None))
    intr = fr2.intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (520.9, 521.0, 325.1, 249.7)
    assert (intr.width, intr.height) == (640, 480)

    plain = make_tum(tmp_path / "plain", calibration=None)
    message = error_of(path=plain)
    assert "calibration.txt" in message and "--intrinsics" in message
    flagged = open_sequence(plain, intrinsics=(20, 21, 16, 12))
    assert (flagged.intrinsics.fx, flagged.intrinsics.width, flagged.intrinsics.height) == (20, W, H)


def test_tum_depth_scale_override(tmp_path):
    seq = open_sequence(make_tum(tmp_path), depth_scale=1000)
    assert seq[0].depth[3, 3] == pytest.approx(5.0)


def test_tum_associations_in_either_column_order(tmp_path):
    root = make_tum(tmp_path)
    (root / "associations.txt").write_text(
        "1.004000 depth/1.004000.png 1.000000 rgb/1.000000.png\n"
        "1.100000 rgb/1.100000.png 1.104000 depth/1.104000.png\n")
    seq = open_sequence(root)
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.1])
    assert seq.records[0].rgb_path.name == "1.000000.png" and seq.records[0].rgb_path.parent.name == "rgb"
    assert seq.records[0].depth_path.parent.name == "depth"
    assert seq[1].depth[3, 3] == pytest.approx(2.0)


def test_tum_unsorted_and_duplicate_timestamps_are_sorted_with_a_warning(tmp_path, capsys):
    root = make_tum(tmp_path)
    lines = (root / "rgb.txt").read_text().splitlines()
    shuffled = [lines[0], lines[3], lines[1], lines[2], lines[1], lines[4]]  # header, 1.2, 1.0, 1.1, 1.0, 1.3
    (root / "rgb.txt").write_text("\n".join(shuffled) + "\n")
    seq = open_sequence(root)
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.1, 1.2, 1.3])
    warnings = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warning")]
    assert len(warnings) == 1
    assert "rgb.txt" in warnings[0] and "sorted" in warnings[0] and "1 duplicated" in warnings[0]


def test_tum_association_is_one_to_one_and_drops_gaps_with_a_warning(tmp_path, capsys):
    root = make_tum(tmp_path)
    # rgb 1.1 loses its depth frame (1.104); an extra rgb frame at 1.195 competes with 1.2 for depth
    # 1.204 and loses, as each depth frame is used once.
    depth_lines = [line for line in (root / "depth.txt").read_text().splitlines() if "1.104" not in line]
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    write_rgb(root / "rgb" / "1.195000.png")
    with open(root / "rgb.txt", "a") as f:
        f.write("1.195000 rgb/1.195000.png\n")
    seq = open_sequence(root)
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.2, 1.3])
    assert seq.records[1].depth_path.name == "1.204000.png"
    warnings = capsys.readouterr().err.splitlines()  # first "out of order" (1.195 was appended)
    assert len(warnings) == 2 and "rgb.txt" in warnings[1]
    assert "2 rgb frame(s) without a depth frame within 0.02 s" in warnings[1]
    assert "largest gap to the nearest depth frame 0.096 s" in warnings[1]


def test_tum_no_pair_at_all_is_an_error(tmp_path):
    root = make_tum(tmp_path)
    message = error_of(path=root, tolerance=0.001)
    assert "rgb.txt" in message and "within 0.001 s" in message


def test_tum_lazy_open_of_ten_thousand_frames(tmp_path, monkeypatch):
    root = tmp_path / "rgbd_dataset_freiburg1_long"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    n = 10_000
    names = [f"{k:05d}.png" for k in range(n)]
    for name in names:  # empty files: opening must not read them
        (root / "rgb" / name).touch()
        (root / "depth" / name).touch()
    (root / "rgb.txt").write_text("".join(f"{k / 30:.6f} rgb/{name}\n" for k, name in enumerate(names)))
    (root / "depth.txt").write_text("".join(f"{k / 30 + 0.003:.6f} depth/{name}\n"
                                            for k, name in enumerate(names)))
    reads = []
    real_imread = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda *a, **k: reads.append(a) or real_imread(*a, **k))
    t0 = time.perf_counter()
    seq = open_sequence(root, start=10, stride=3, max_frames=100)
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.8, f"opening took {elapsed:.2f} s"
    assert not reads
    assert len(seq) == 100
    assert seq.timestamps[0] == pytest.approx(10 / 30) and seq.timestamps[1] == pytest.approx(13 / 30)


def test_tum_malformed_inputs_name_the_file(tmp_path):
    root = make_tum(tmp_path / "missing")
    (root / "rgb" / "1.200000.png").unlink()
    message = error_of(path=root)
    assert "1.200000.png" in message and "rgb.txt" in message and "not found" in message

    root = make_tum(tmp_path / "badlist")
    with open(root / "depth.txt", "a") as f:
        f.write("1.5x depth/oops.png\n")
    assert "depth.txt: line" in error_of(path=root)

    root = make_tum(tmp_path / "badgt")
    with open(root / "groundtruth.txt", "a") as f:
        f.write("2.0 1 2 three 0 0 0 1\n")
    assert "groundtruth.txt: line" in error_of(path=root)

    root = make_tum(tmp_path / "badcalib", calibration="30 31 fifteen 11.5")
    assert "calibration.txt: line 1" in error_of(path=root)

    root = make_tum(tmp_path / "shortcalib", calibration="30 31 15.5")
    assert "calibration.txt" in error_of(path=root)


@pytest.mark.parametrize("calibration, fragment", [("0 31 15.5 11.5", "focal lengths must be positive"),
                                                    ("30 31 40 11.5", "principal point")])
def test_nonsense_intrinsics_name_their_source(tmp_path, calibration, fragment):
    message = error_of(path=make_tum(tmp_path, calibration=calibration))
    assert "calibration.txt" in message and fragment in message


def test_nonsense_intrinsics_flag(tmp_path):
    message = error_of(path=make_tum(tmp_path), intrinsics=(30, 30, 16, -1))
    assert message.startswith("--intrinsics:") and "principal point" in message
    assert "4 numbers" in error_of(path=tmp_path, intrinsics=(30, 30, 16))
    assert "4 numbers" in error_of(path=tmp_path, intrinsics=(30, 30, 16, "x"))


# ---------------------------------------------------------------------------------------------- 3DMatch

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


# ---------------------------------------------------------------------------------------------- common

def test_detection_override_and_unknown_dataset(tmp_path):
    assert LAYOUTS == ("tum", "3dmatch", "replica", "scannet", "generic")
    # A generic folder with TUM lists beside it: detected as TUM, read as generic when asked.
    root = make_generic(tmp_path, stems=("1", "2"))
    (root / "rgb.txt").write_text("5.0 color/1.png\n6.0 color/2.png\n")
    (root / "depth.txt").write_text("5.0 depth/1.png\n6.0 depth/2.png\n")
    assert detect_layout(root) == "tum"
    np.testing.assert_allclose(open_sequence(root, intrinsics=(30, 31, 15.5, 11.5)).timestamps, [5, 6])
    seq = open_sequence(root, dataset="GENERIC")
    assert seq.layout == "generic" and seq.intrinsics.fx == 30
    np.testing.assert_allclose(seq.timestamps, [0, 1])
    message = error_of(path=root, dataset="replica")
    assert "not a replica sequence" in message and "results/" in message
    message = error_of(path=root, dataset="kitti")
    assert "kitti" in message and all(name in message for name in LAYOUTS)


def test_missing_folder_file_unknown_layout_and_empty_sequence(tmp_path):
    assert "sequence folder not found" in error_of(path=tmp_path / "nope")
    (tmp_path / "file.txt").write_text("x")
    assert "not a folder" in error_of(path=tmp_path / "file.txt")
    (tmp_path / "random").mkdir()
    message = error_of(path=tmp_path / "random")
    assert message.startswith(f"{tmp_path / 'random'}: unknown layout: expected one of")
    assert all(name in message for name in LAYOUTS) and "rgb.txt" in message
    (tmp_path / "empty" / "color").mkdir(parents=True)
    (tmp_path / "empty" / "depth").mkdir()
    assert "no frames found" in error_of(path=tmp_path / "empty")
    (tmp_path / "emptytum").mkdir()
    (tmp_path / "emptytum" / "rgb.txt").write_text("# nothing\n")
    (tmp_path / "emptytum" / "depth.txt").write_text("")
    assert "no frames found" in error_of(path=tmp_path / "emptytum")


def test_frame_selection(tmp_path):
    root = make_tum(tmp_path, n=6)
    np.testing.assert_allclose(open_sequence(root, start=1, stride=2).timestamps, [1.1, 1.3, 1.5])
    np.testing.assert_allclose(open_sequence(root, start=1, stride=2, max_frames=2).timestamps, [1.1, 1.3])
    assert [f.index for f in open_sequence(root, start=4)] == [0, 1]
    assert "past the last frame" in error_of(path=root, start=6)
    assert "stride=0" in error_of(path=root, stride=0)
