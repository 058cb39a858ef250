"""TUM RGB-D reader: association, ground truth, calibration, lazy opening, malformed files."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from reader_fixtures import (
    H,
    W,
    error_of,
    make_tum,
    pose_rows,
    write_rgb,
)

from taichi_remix.io.sequence import open_sequence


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


def test_tum_unsorted_and_duplicate_timestamps_are_sorted_on_request_with_a_warning(tmp_path, capsys):
    root = make_tum(tmp_path)
    lines = (root / "rgb.txt").read_text().splitlines()
    shuffled = [lines[0], lines[3], lines[1], lines[2], lines[1], lines[4]]  # header, 1.2, 1.0, 1.1, 1.0, 1.3
    (root / "rgb.txt").write_text("\n".join(shuffled) + "\n")
    seq = open_sequence(root, sort_timestamps=True)  # without it the file's order is kept (test_bad_input.py)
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
    lines = (root / "rgb.txt").read_text().splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("1.2"))
    (root / "rgb.txt").write_text("\n".join(lines[:at] + ["1.195000 rgb/1.195000.png"] + lines[at:]) + "\n")
    seq = open_sequence(root)
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.2, 1.3])
    assert seq.records[1].depth_path.name == "1.204000.png"
    warnings = capsys.readouterr().err.splitlines()
    assert len(warnings) == 1 and "rgb.txt" in warnings[0]
    assert "2 rgb frame(s) without a depth frame within 0.02 s" in warnings[0]
    assert "largest gap to the nearest depth frame 0.096 s" in warnings[0]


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
