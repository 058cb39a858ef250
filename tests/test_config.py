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
