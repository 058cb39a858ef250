"""Layout detection, dataset override, missing and empty folders, frame selection."""

from __future__ import annotations

import numpy as np
from reader_fixtures import (
    error_of,
    make_generic,
    make_tum,
)

from taichi_remix.io.sequence import LAYOUTS, detect_layout, open_sequence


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
