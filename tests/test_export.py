"""Exporting frames into the TUM, 7-Scenes and Replica layouts and reading them back."""

import dataclasses

import numpy as np
import pytest

from taichi_remix.errors import UserError
from taichi_remix.io.export import export_sequence
from taichi_remix.io.sequence import open_sequence
from taichi_remix.synth import generate

# Depth quantisation (metres per unit, half of it is the largest rounding error) and the reader's name.
LAYOUTS = {"tum": (1 / 5000, "tum"), "7scenes": (1 / 1000, "3dmatch"), "replica": (1 / 6553.5, "replica")}


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A 4-frame synthetic sequence with some depth missing."""
    return open_sequence(generate(tmp_path_factory.mktemp("synth") / "seq", frames=4, width=32, height=24,
                                  noise="kinect"))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_round_trip(source, tmp_path, layout):
    step, reader = LAYOUTS[layout]
    out = export_sequence(iter(source), tmp_path / layout, layout, source.intrinsics,
                          depth_offset=0.004 if layout == "tum" else 0.0)
    back = open_sequence(out)
    assert back.layout == reader
    assert back.intrinsics == source.intrinsics
    assert len(back) == len(source)
    for a, b in zip(source, back):
        assert b.gt_pose is not None
        np.testing.assert_allclose(b.gt_pose, a.gt_pose, atol=1e-8)
        np.testing.assert_array_equal(b.depth > 0, a.depth > 0)
        np.testing.assert_allclose(b.depth, a.depth, atol=step / 2 + 1e-6)
        if layout == "replica":  # JPEG, chroma subsampled: 28-29 dB on these tiny textured frames
            mse = np.mean((b.rgb.astype(float) - a.rgb.astype(float)) ** 2)
            assert 10 * np.log10(255**2 / mse) > 25
        else:
            np.testing.assert_array_equal(b.rgb, a.rgb)
    if layout == "tum":
        np.testing.assert_allclose(back.timestamps, source.timestamps, atol=1e-6)
        depth_times = sorted(float(p.stem) for p in (out / "depth").iterdir())
        np.testing.assert_allclose(depth_times, source.timestamps + 0.004, atol=1e-6)


def test_missing_poses_and_depth_out_of_range(source, tmp_path):
    frames = list(source)
    far = frames[1].depth.copy()
    far[0, 0] = 20.0  # beyond the 16 bits of every layout but 7-Scenes
    frames[1] = dataclasses.replace(frames[1], depth=far, gt_pose=None)
    for layout in ("tum", "replica", "7scenes"):
        back = list(open_sequence(export_sequence(frames, tmp_path / layout, layout, source.intrinsics)))
        poses = [f.gt_pose is None for f in back]
        # TUM matches poses by timestamp, 7-Scenes and Replica keep one (or NaN) per frame.
        assert poses == [False, True, False, False]
        assert back[1].depth[0, 0] == (20.0 if layout == "7scenes" else 0.0)


def test_bad_requests(source, tmp_path):
    with pytest.raises(UserError, match="unknown layout"):
        export_sequence(source, tmp_path / "a", "scannet", source.intrinsics)
    with pytest.raises(UserError, match="no frames"):
        export_sequence([], tmp_path / "b", "tum", source.intrinsics)
    with pytest.raises(ValueError, match="only in the tum layout"):
        export_sequence(source, tmp_path / "c", "replica", source.intrinsics, depth_offset=0.003)
    with pytest.raises(ValueError, match="the intrinsics are 64x48"):
        export_sequence(source, tmp_path / "d", "tum", source.intrinsics.scaled(2.0))
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "x").write_text("")
    with pytest.raises(UserError, match="not empty"):
        export_sequence(source, tmp_path / "e", "tum", source.intrinsics)
