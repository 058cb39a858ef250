"""The bad-input catalogue, part one: mistakes in a sequence or a config, found when the sequence is opened,
each run through the real CLI (shared helpers: ``cli_catalogue.py``).

They fail before Taichi starts (the ``no_taichi`` fixture checks it) in one line, or are recovered with one
warning; part two, what goes wrong while running, is ``test_run_faults.py``.
"""

import shutil

import cv2
import numpy as np
import pytest
from cli_catalogue import (W, H, FRAMES, STAMPS, invoke, fuse,
                           stderr_lines, assert_error, assert_recovered, rewrite_list, truncate)


# ------------------------------------------------------------------ found when the sequence is opened
# Each case breaks the copy and returns (extra fuse arguments, words the error line must hold).

def missing_folder(seq):
    shutil.rmtree(seq)
    return [], [str(seq), "sequence folder not found"]


def file_instead_of_folder(seq):
    shutil.rmtree(seq)
    seq.write_text("not a sequence")
    return [], [str(seq), "is a file"]


def unknown_layout(seq):
    for name in ("rgb.txt", "depth.txt"):
        (seq / name).unlink()
    (seq / "rgb").rename(seq / "colour")
    return [], [str(seq), "unknown layout", "rgb.txt"]


def empty_sequence(seq):
    for name in ("rgb.txt", "depth.txt"):
        rewrite_list(seq / name, lambda lines: ["# nothing recorded"])
    return [], [str(seq), "no frames found"]


def missing_colour_image_listed(seq):
    (seq / "rgb" / f"{STAMPS[1]}.png").unlink()
    return [], [f"rgb/{STAMPS[1]}.png", "image file not found (listed in rgb.txt)"]


def missing_depth_image_listed(seq):
    (seq / "depth" / f"{STAMPS[2]}.png").unlink()
    return [], [f"depth/{STAMPS[2]}.png", "image file not found (listed in depth.txt)"]


def corrupt_depth_png(seq):
    truncate(seq / "depth" / f"{STAMPS[1]}.png")
    return [], [f"depth/{STAMPS[1]}.png", "not a readable image"]


def truncated_colour_jpg(seq):
    # libjpeg would decode it with a grey lower half and a message of its own on stderr.
    png = seq / "rgb" / f"{STAMPS[1]}.png"
    assert cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)))
    truncate(png.with_suffix(".jpg"))
    rewrite_list(seq / "rgb.txt", lambda lines: [line.replace(png.name, png.with_suffix(".jpg").name)
                                                  for line in lines])
    return [], [f"rgb/{STAMPS[1]}.jpg", "truncated JPEG"]


def colour_and_depth_sizes_differ(seq):
    path = seq / "rgb" / f"{STAMPS[1]}.png"
    assert cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (W + 2, H)))
    return [], [f"rgb/{STAMPS[1]}.png", f"colour image is {W + 2}x{H}", f"is {W}x{H}"]


def eight_bit_depth(seq):
    path = seq / "depth" / f"{STAMPS[1]}.png"
    assert cv2.imwrite(str(path), (cv2.imread(str(path), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))
    return [], [f"depth/{STAMPS[1]}.png", "must be 16-bit", "8-bit"]


def no_association_within_tolerance(seq):
    rewrite_list(seq / "depth.txt", lambda lines: [f"{float(t) + 1.0:.6f} {name}"
                                                    for t, name in (line.split() for line in lines)])
    return [], [str(seq / "rgb.txt"), "no rgb frame has a depth frame", "within 0.02 s"]


def malformed_ground_truth(seq):
    with open(seq / "groundtruth.txt", "a") as f:
        f.write("1.2 0.1 0.2 three 0 0 0 1\n")
    return [], [str(seq / "groundtruth.txt"), f"line {FRAMES + 2}", "not a row of numbers"]


def intrinsics_missing(seq):
    (seq / "calibration.txt").unlink()
    return [], [str(seq), "no intrinsics", "calibration.txt", "--intrinsics"]


def focal_length_not_positive(seq):
    (seq / "calibration.txt").write_text("0 39.375 23.5 17.5\n")
    return [], [str(seq / "calibration.txt"), "focal lengths must be positive"]


def focal_length_absurd(seq):  # used to be accepted, and then nothing tracked
    (seq / "calibration.txt").write_text("1e300 39.375 23.5 17.5\n")
    return [], [str(seq / "calibration.txt"), "focal length fx=1e+300 is not 0.05-100 times the image's 48 px"]


def depth_scale_absurd(seq):  # used to divide by zero in float32 and write meshes of 0 faces
    return ["--depth-scale", "1e-50"], ["--depth-scale must be 0.001 to 1e+07 depth units per metre", "got 1e-50"]


def principal_point_outside_image(seq):
    (seq / "calibration.txt").write_text(f"39.375 39.375 {W + 10} 17.5\n")
    return [], [str(seq / "calibration.txt"), "principal point", f"outside the {W}x{H} image"]


def principal_point_flag_outside_image(seq):
    return ["--intrinsics", f"39.375,39.375,23.5,{H}"], ["--intrinsics", "principal point"]


def unknown_config_key(seq):
    return ["--set", "tracking.iteratons=3"], ["unknown config key 'tracking.iteratons'", "--set"]


def config_value_of_wrong_type(seq):
    return ["--set", "tracking.iterations=many"], ["'tracking.iterations' expects int, got str 'many'"]


def config_file_with_unknown_key(seq):
    path = seq.parent / "mine.yaml"
    path.write_text("inherit_from: lite\ntracking:\n  particles: 100\n")
    return ["--config", path], [str(path), "unknown config key 'tracking.particles'"]


def voxel_size_zero(seq):
    return ["--set", "moving_volume.voxel_size=0"], ["'moving_volume.voxel_size' = 0.0 is outside [0.001, 1]"]


def voxel_size_nan(seq):
    return ["--set", "moving_volume.voxel_size=.nan"], ["'moving_volume.voxel_size' = nan is outside"]


def voxel_size_too_fine_for_the_window(seq):  # used to size the moving volume's ring and segfault
    return (["--set", "moving_volume.voxel_size=0.001"],
            ["'moving_volume.voxel_size'", "8000 voxels along the 8 m window", "more than 2048"])


def keyframe_every_zero(seq):
    return ["--set", "mapping.keyframe_every=0"], ["'mapping.keyframe_every' = 0 is outside [1,"]


def negative_iterations(seq):
    return ["--set", "tracking.iterations=-5"], ["'tracking.iterations' = -5 is outside [1, 10000]", "--set"]


def template_sizes_and_strides_of_different_lengths(seq):
    return ["--set", "tracking.pixel_strides=[16,8]"], ["'tracking.pixel_strides' has 2 entries",
                                                        "tracking.pst_sizes 3"]


def config_file_value_out_of_range(seq):
    path = seq.parent / "mine.yaml"
    path.write_text("inherit_from: lite\nmapping:\n  near: 7.0\n")
    return ["--config", path], ["'mapping.near' = 7 is not below mapping.far = 6", str(path)]


def depth_range_empty(seq):
    return ["--set", "sensor.min_depth=5", "--set", "sensor.max_depth=4"], [
        "'sensor.min_depth' = 5 is not below sensor.max_depth = 4", "--set sensor.min_depth=5"]


def more_memory_than_the_machine_has(seq):  # 16 levels x 2^28 entries x 64 features: terabytes of hash tables
    return (["--residual", "on", "--set", "residual.hash_features=64", "--set", "residual.hash_log2_table_size=28"],
            ["'residual.hash_log2_table_size' = 28", "the run would need about", "GiB this machine has"])


OPEN_TIME_ERRORS = [
    missing_folder, file_instead_of_folder, unknown_layout, empty_sequence, missing_colour_image_listed,
    missing_depth_image_listed, corrupt_depth_png, truncated_colour_jpg, colour_and_depth_sizes_differ,
    eight_bit_depth, no_association_within_tolerance, malformed_ground_truth, intrinsics_missing,
    focal_length_not_positive, focal_length_absurd, depth_scale_absurd, principal_point_outside_image, principal_point_flag_outside_image,
    unknown_config_key, config_value_of_wrong_type, config_file_with_unknown_key, voxel_size_zero,
    voxel_size_nan, voxel_size_too_fine_for_the_window, keyframe_every_zero, negative_iterations,
    template_sizes_and_strides_of_different_lengths, config_file_value_out_of_range, depth_range_empty,
    more_memory_than_the_machine_has,
]


@pytest.mark.parametrize("case", OPEN_TIME_ERRORS, ids=lambda case: case.__name__)
def test_mistake_found_at_open_time_is_one_line_before_taichi_starts(case, seq, tmp_path, no_taichi):
    extra, words = case(seq)
    result = fuse(seq, tmp_path / "run", *extra)
    assert_error(result.exit_code, result.stderr, *words)
    assert not (tmp_path / "run").exists()


def test_all_depth_zero_in_a_short_sequence_fails_at_open_time(seq, tmp_path, no_taichi):
    for t in STAMPS:
        assert cv2.imwrite(str(seq / "depth" / f"{t}.png"), np.zeros((H, W), np.uint16))
    result = fuse(seq, tmp_path / "run", "--max-frames", 3)  # the frames the open-time check reads
    assert_error(result.exit_code, result.stderr, str(seq), "none of the 3 depth images has a valid pixel",
                 alone=False)


# ------------------------------------------------------ recovered at open time (shown with `info`, which
# opens a sequence exactly as fuse does but runs nothing after it)

def test_nan_and_inf_in_float_depth_are_missing_with_one_warning(seq):
    for t in STAMPS:
        png = seq / "depth" / f"{t}.png"
        depth = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
        depth[0, :3] = np.nan, np.inf, -np.inf
        assert cv2.imwrite(str(png.with_suffix(".tiff")), depth)
        png.unlink()
    rewrite_list(seq / "depth.txt", lambda lines: [line.replace(".png", ".tiff") for line in lines])
    result = invoke("info", seq)
    assert_recovered(result, "warning", f"depth/{STAMPS[0]}.tiff", "3 NaN/inf depth values", "missing")
    assert "frames        4" in result.stdout


@pytest.mark.parametrize("scale", [100.0, 1e6], ids=["median-above-20m", "median-below-5cm"])
def test_clearly_wrong_depth_scale_warns_and_names_the_flag(seq, scale):
    result = invoke("info", seq, "--depth-scale", scale)
    line = assert_recovered(result, "warning", str(seq), "median depth", "implausible", "--depth-scale")
    median = float(line.split("median depth ")[1].split()[0])
    assert median > 20 if scale < 5000 else median < 0.05
    assert invoke("info", seq).stderr == ""  # the right scale: no warning


def test_timestamps_that_go_backwards_keep_the_file_order_with_one_warning(seq):
    from taichi_remix.io.sequence import open_sequence

    stamps = ["0.033", "0.034", "0.033", "0.032"]  # a clock reset every frame (time since the previous one)
    for name in ("rgb.txt", "depth.txt"):
        rewrite_list(seq / name, lambda lines: [f"{t} {line.split()[1]}" for t, line in zip(stamps, lines)])
    (seq / "groundtruth.txt").unlink()  # its times no longer match
    result = invoke("info", seq)
    lines = stderr_lines(result.stderr)
    assert result.exit_code == 0 and len(lines) == 2, result.stderr  # one warning per list file
    for line, name in zip(lines, ("rgb.txt", "depth.txt")):
        assert line.startswith(f"warning: {seq / name}: timestamps go backwards (line 3") and \
            "file's order" in line and "--sort-timestamps" in line, line
    assert "frames        4" in result.stdout
    records = open_sequence(seq).records
    assert [r.rgb_path.name for r in records] == [f"{t}.png" for t in STAMPS]  # recording order
    assert [r.depth_path.name for r in records] == [f"{t}.png" for t in STAMPS]


def test_sort_timestamps_sorts_and_drops_duplicates_with_one_warning(seq):
    rewrite_list(seq / "rgb.txt", lambda lines: lines[::-1] + lines[:1])
    result = invoke("info", seq, "--sort-timestamps")
    assert_recovered(result, "warning", str(seq / "rgb.txt"), "out of order: sorted", "1 duplicated")
    assert "frames        4" in result.stdout


def test_timestamps_going_backwards_in_lists_of_different_lengths_is_a_one_line_error(seq, no_taichi):
    rewrite_list(seq / "rgb.txt", lambda lines: lines[::-1])
    rewrite_list(seq / "depth.txt", lambda lines: lines[:3])
    result = invoke("info", seq)
    assert_error(result.exit_code, result.stderr, str(seq / "rgb.txt"), "pair colour and depth line by line",
                 "4 images",
                 "depth.txt 3", "--sort-timestamps", alone=False)


@pytest.mark.parametrize("name", ["rgb.txt", "groundtruth.txt", "calibration.txt"])
def test_a_utf8_byte_order_mark_at_the_start_of_a_text_file_is_ignored(seq, name):
    path = seq / name
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())  # what Windows editors write
    result = invoke("info", seq)
    assert result.exit_code == 0 and not stderr_lines(result.stderr), result.stderr
    assert "frames        4" in result.stdout


def test_association_gap_above_tolerance_drops_the_frame_with_one_warning(seq):
    rewrite_list(seq / "depth.txt", lambda lines: [f"{float(line.split()[0]) + 0.025:.6f} {line.split()[1]}"
                                                    if k == 2 else line for k, line in enumerate(lines)])
    result = invoke("info", seq)
    assert_recovered(result, "warning", str(seq / "rgb.txt"), "1 rgb frame(s) without a depth frame within "
                     "0.02 s dropped")
    assert "frames        3" in result.stdout
