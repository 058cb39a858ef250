"""Config resolution: presets, inherit_from chains, --set overrides, one-line errors, round trips."""

import dataclasses
import typing

import pytest

from taichi_remix.config import Config, field_docs
from taichi_remix.config_files import available_configs, config_to_dict, format_config, load_config, write_config
from taichi_remix.errors import UserError


def test_every_field_of_every_section_has_a_docstring():
    sections = typing.get_type_hints(Config)
    assert set(field_docs(Config)) == set(sections)
    for name, section in sections.items():
        docs = field_docs(section)
        missing = [f.name for f in dataclasses.fields(section) if not docs.get(f.name, "").strip()]
        assert not missing, f"{name}: fields without a docstring: {missing}"


def test_full_preset_is_the_paper_and_lite_trades_iterations():
    full, lite = load_config("full"), load_config("lite")
    assert full == Config()
    assert (full.tracking.iterations, full.mapping.iterations, full.ba.iterations) == (20, 5, 5)
    assert full.tracking.pst_sizes == (10240, 3072, 1024) and full.tracking.pixel_strides == (32, 16, 8)
    assert (full.mapping.surface_samples, full.mapping.uniform_samples) == (48, 11)
    assert lite.tracking.iterations == 11
    assert (lite.mapping.iterations, lite.ba.iterations, lite.mapping.map_every) == (3, 5, 100)
    assert (lite.mapping.surface_samples, lite.mapping.uniform_samples) == (21, 11)


def test_dataset_config_inherits_and_preset_replaces_its_root():
    building = load_config(config="building")
    assert building.moving_volume.size == (14.0, 14.0, 6.0) and building.moving_volume.voxel_size == 0.02
    assert building.ba.amplification == 2.0 and building.tracking.iterations == 20
    building_lite = load_config("lite", "building")
    assert building_lite.tracking.iterations == 11 and building_lite.ba.amplification == 2.0
    # A two-level chain: 3dmatch -> tum -> full.
    assert load_config(config="3dmatch").tracking.init_search_size == 0.01


def test_user_yaml_inherits_relative_file_and_cli_wins(tmp_path):
    (tmp_path / "base.yaml").write_text("inherit_from: lite\ntracking:\n  iterations: 9\n")
    (tmp_path / "mine.yaml").write_text("inherit_from: base.yaml\nmapping:\n  rays_per_step: 512\n")
    cfg = load_config(config=tmp_path / "mine.yaml", overrides=["tracking.iterations=7",
                                                                "moving_volume.size=[4, 4, 3]"])
    assert cfg.tracking.iterations == 7 and cfg.mapping.rays_per_step == 512
    assert cfg.mapping.iterations == 3  # from lite, the root of the chain
    assert cfg.moving_volume.size == (4.0, 4.0, 3.0)
    assert isinstance(load_config(overrides=["coarse.trunc=1"]).coarse.trunc, float)


def test_written_config_loads_back_identically(tmp_path):
    cfg = load_config("lite", "building", ["ba.mode=tba", "system.seed=3"])
    write_config(cfg, tmp_path / "config.yaml", header="run test")
    text = (tmp_path / "config.yaml").read_text()
    assert text.startswith("# run test") and "# Gradient amplification k" in text
    assert load_config(config=tmp_path / "config.yaml") == cfg
    assert config_to_dict(cfg)["moving_volume"]["size"] == [14.0, 14.0, 6.0]


@pytest.mark.parametrize("overrides, words", [
    (["tracking.iteratons=3"], "unknown config key 'tracking.iteratons'"),
    (["trackin.iterations=3"], "unknown config section 'trackin'"),
    (["ba.refuse=false"], "config key 'ba.refuse' (--set ba.refuse=false) is now 'ba.reintegrate'"),
    (["tracking.iterations=abc"], "'tracking.iterations' expects int, got str"),
    (["tracking.iterations=2.5"], "expects int, got float"),
    (["tracking.iterations=true"], "expects int, got bool"),
    (["ba.mode=fast"], "expects one of none|tba|rba"),
    (["moving_volume.size=[1, 2]"], "expects a list of 3 numbers"),
    (["tracking.pst_sizes=[]"], "expects a list of int"),
    (["residual.enabled=1"], "expects bool"),
    (["tracking.iterations"], "--set expects section.key=value"),
    (["iterations=3"], "--set expects section.key=value"),
])
def test_bad_overrides_are_one_line_errors_naming_the_key(overrides, words):
    with pytest.raises(UserError) as err:
        load_config(overrides=overrides)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_bad_files_are_one_line_errors_naming_the_file(tmp_path):
    bad_key = tmp_path / "bad_key.yaml"
    bad_key.write_text("tracking:\n  iterations: 3\n  particles: 100\n")
    bad_type = tmp_path / "bad_type.yaml"
    bad_type.write_text("mapping:\n  lr: fast\n")
    bad_yaml = tmp_path / "bad_yaml.yaml"
    bad_yaml.write_text("tracking: [1, 2\n")
    cycle = tmp_path / "cycle.yaml"
    cycle.write_text("inherit_from: cycle.yaml\n")
    not_a_map = tmp_path / "list.yaml"
    not_a_map.write_text("- 1\n- 2\n")
    cases = [(bad_key, "tracking.particles"), (bad_type, "mapping.lr"), (bad_yaml, "not valid YAML"),
             (cycle, "cycle"), (not_a_map, "mapping"), (tmp_path / "absent.yaml", "neither a file")]
    for path, words in cases:
        with pytest.raises(UserError) as err:
            load_config(config=path)
        message = str(err.value)
        assert words in message and "\n" not in message, message
        if path.exists():
            assert path.name in message
    with pytest.raises(UserError, match="unknown preset"):
        load_config("medium")


def test_packaged_configs_all_resolve():
    names = available_configs()
    assert {"full", "lite", "replica", "tum", "scannet", "3dmatch", "building", "synthetic", "synthetic_exact"} <= set(names)
    for name in names:
        assert format_config(load_config(config=name))


def test_numbers_yaml_reads_as_strings_are_floats(tmp_path):
    assert load_config(overrides=["mapping.lr=1e-3"]).mapping.lr == 1e-3  # YAML 1.1: '1e-3' is a string
    path = tmp_path / "mine.yaml"
    path.write_text("mapping:\n  lr: 5e-4\n  betas: [9e-1, 0.99]\n")
    cfg = load_config(config=path)
    assert cfg.mapping.lr == 5e-4 and cfg.mapping.betas == (0.9, 0.99)


@pytest.mark.parametrize("override, words", [
    ("moving_volume.voxel_size=0", "'moving_volume.voxel_size' = 0.0 is outside [0.001, 1]"),
    ("moving_volume.voxel_size=.inf", "= inf is outside [0.001, 1]"),
    ("coarse.trunc=-0.2", "'coarse.trunc' = -0.2 is outside (0, 100]"),
    ("mapping.keyframe_pixel_fraction=1.5", "outside (0, 1]"),
    ("mapping.betas=[0.9, 1.0]", "'mapping.betas' = (0.9, 1.0) is outside"),
    ("moving_volume.size=[8, 8, 0]", "'moving_volume.size' = (8.0, 8.0, 0.0) is outside (0, 1000]"),
    ("system.seed=-1", "'system.seed' = -1 is outside [0, 4.29497e+09]"),
    ("mapping.far=0.05", "'mapping.near' = 0.1 is not below mapping.far = 0.05"),
    ("moving_volume.size=[30, 8, 6]", "3000 voxels along the 30 m window"),
])
def test_values_outside_their_range_are_one_line_errors_naming_the_key_and_the_range(override, words):
    with pytest.raises(UserError) as err:
        load_config("lite", overrides=[override])
    message = str(err.value)
    assert words in message and "\n" not in message and f"--set {override}" in message, message


def test_every_numeric_key_has_a_range():
    from taichi_remix.config_checks import RANGES

    cfg = Config()
    numeric = set()
    for section in dataclasses.fields(Config):
        sub = getattr(cfg, section.name)
        hints = typing.get_type_hints(type(sub))
        for f in dataclasses.fields(sub):
            tp = hints[f.name]
            if tp in (int, float) or (typing.get_origin(tp) is tuple):
                numeric.add(f"{section.name}.{f.name}")
    assert numeric == set(RANGES)


def test_memory_a_config_plans_is_checked_against_the_machine():
    from taichi_remix.config_checks import (ATTACHED_SHARE, HASH_COPIES, KEYFRAME_RAY_BYTES, check_memory,
                                            planned_memory)

    cfg = load_config("lite")
    r = cfg.residual
    planned = planned_memory(cfg, frames=1000, width=640, height=480)
    assert planned["residual.hash_log2_table_size"] == HASH_COPIES * r.hash_levels * 2**r.hash_log2_table_size \
        * r.hash_features * 4
    keyframes = 1000 // cfg.mapping.keyframe_every
    own = keyframes * cfg.mapping.keyframe_pixel_fraction * 640 * 480 * KEYFRAME_RAY_BYTES
    assert planned["mapping.keyframe_pixel_fraction"] == pytest.approx(own * (1 + ATTACHED_SHARE), rel=1e-6)
    alone = planned_memory(load_config("lite", overrides=["mapping.attach_frames=false"]), 1000, 640, 480)
    assert alone["mapping.keyframe_pixel_fraction"] == pytest.approx(own, rel=1e-6)
    total = sum(planned.values())
    check_memory(cfg, 1000, 640, 480, available=int(total / 0.8) + 1)  # fits
    with pytest.raises(UserError) as err:
        check_memory(cfg, 1000, 640, 480, available=int(total / 0.8) - 1)
    assert "GiB this machine has" in str(err.value) and "1000 frames of 640x480" in str(err.value)
    huge = load_config("lite", overrides=["residual.hash_log2_table_size=28", "residual.hash_features=64"])
    with pytest.raises(UserError, match="'residual.hash_log2_table_size' = 28"):
        check_memory(huge, 10, 64, 48, available=64 * 2**30)
    assert "residual.hash_log2_table_size" not in planned_memory(load_config(overrides=["residual.enabled=false"]),
                                                                 10, 64, 48)
