from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from railsight.config import Settings, load_settings, settings_from_mapping, settings_to_yaml, validate_crs
from railsight.errors import ConfigError, ParameterError


def test_yaml_lists_every_setting_and_round_trips() -> None:
    text = settings_to_yaml(Settings())
    data = yaml.safe_load(text)
    assert settings_from_mapping(data) == Settings()
    # Every field of every section is written out, not only non-defaults.
    for section in Settings.model_fields:
        assert section in data
        for key in getattr(Settings(), section).__class__.model_fields:
            assert key in data[section]
    assert "# lens model" in text


def test_unknown_key_is_named_with_valid_alternatives() -> None:
    with pytest.raises(ConfigError) as info:
        settings_from_mapping({"calibrate": {"min_veiws": 5}})
    assert "calibrate.min_veiws" in str(info.value)
    assert "min_views" in str(info.value)
    with pytest.raises(ConfigError, match="unknown setting 'colour'"):
        settings_from_mapping({"colour": 1})


def test_mistyped_value_names_the_key() -> None:
    with pytest.raises(ConfigError, match="calibrate.min_views"):
        settings_from_mapping({"calibrate": {"min_views": "many"}})
    with pytest.raises(ConfigError, match="project.crs"):
        settings_from_mapping({"project": {"crs": "EPSG:99999999"}})


def test_crs_normalised_and_checked() -> None:
    assert validate_crs("epsg:32636") == "EPSG:32636"
    assert validate_crs("32633") == "EPSG:32633"
    assert validate_crs("auto") == "auto"
    with pytest.raises(ParameterError):
        validate_crs("not a crs")


def test_section_hash_changes_only_with_its_section() -> None:
    base = Settings()
    other = settings_from_mapping({"calibrate": {"min_views": 8}})
    assert base.section_hash("calibrate") != other.section_hash("calibrate")
    assert base.section_hash("project") == other.section_hash("project")
    lever = settings_from_mapping({"inputs": {"lever_arm_m": {"forward": 7.5}}})
    assert base.section_hash("calibrate") != lever.section_hash("calibrate")


def test_load_settings_bad_yaml(tmp_path: Path) -> None:
    path = tmp_path / "railsight.yaml"
    path.write_text("project: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_settings(path)
    with pytest.raises(ConfigError, match="no settings file"):
        load_settings(tmp_path / "missing.yaml")


def test_with_overrides_replaces_dotted_settings_and_keeps_the_rest() -> None:
    base = settings_from_mapping({"keyframes": {"feature": "sift"}})
    changed = base.with_overrides({"ingest.clock_offset_s": 1.5, "keyframes.overlap": 0.85, "ortho.gsd_m": 0.02})
    assert changed.ingest.clock_offset_s == 1.5
    assert changed.keyframes.overlap == 0.85 and changed.keyframes.feature == "sift"
    assert changed.ortho.gsd_m == 0.02
    assert base.keyframes.overlap == 0.90 and base.ingest.clock_offset_s is None  # the original is unchanged
    assert changed.section_hash("calibrate") == base.section_hash("calibrate")
    assert changed.section_hash("keyframes") != base.section_hash("keyframes")
    assert base.with_overrides({}) == base
    # Validated like railsight.yaml: values are coerced and checked by the model.
    assert base.with_overrides({"detect.reproject_crs": "epsg:32633"}).detect.reproject_crs == "EPSG:32633"


def test_with_overrides_nested_keys_fill_an_unset_section_from_its_defaults() -> None:
    changed = Settings().with_overrides({"inputs.lever_arm_m.up": -0.5, "inputs.board.cols": 7})
    assert changed.inputs.lever_arm_m is not None
    assert (changed.inputs.lever_arm_m.forward, changed.inputs.lever_arm_m.up) == (0.0, -0.5)
    assert changed.inputs.board.cols == 7 and changed.inputs.board.rows == 6
    whole = Settings().with_overrides({"inputs.lever_arm_m": {"forward": 2.0}})
    assert whole.inputs.lever_arm_m is not None and whole.inputs.lever_arm_m.forward == 2.0


def test_with_overrides_unknown_key_is_named_with_valid_alternatives() -> None:
    with pytest.raises(ParameterError) as info:
        Settings().with_overrides({"keyframes.overlapp": 0.9})
    assert "unknown setting 'keyframes.overlapp'" in str(info.value) and "overlap" in str(info.value)
    with pytest.raises(ParameterError, match="unknown setting 'colour'"):
        Settings().with_overrides({"colour.red": 1})
    with pytest.raises(ParameterError, match="'keyframes.overlap' has no keys"):
        Settings().with_overrides({"keyframes.overlap.low": 0.6})


def test_with_overrides_bad_value_reads_like_a_bad_yaml() -> None:
    with pytest.raises(ParameterError, match="the command line: setting 'calibrate.min_views'"):
        Settings().with_overrides({"calibrate.min_views": "many"})
    with pytest.raises(ConfigError) as from_file:
        settings_from_mapping({"calibrate": {"min_views": "many"}}, source="the command line")
    with pytest.raises(ParameterError) as from_override:
        Settings().with_overrides({"calibrate.min_views": "many"})
    assert str(from_file.value) == str(from_override.value)
    for bad in (0.5, 0.99, float("nan")):
        with pytest.raises(ParameterError, match="keyframes.overlap.*between 0.5 and 0.99"):
            Settings().with_overrides({"keyframes.overlap": bad})
    for gsd in (0.0, -0.01, float("inf")):
        with pytest.raises(ParameterError, match="ortho.gsd_m.*positive number of metres.*--gsd"):
            Settings().with_overrides({"ortho.gsd_m": gsd})
    with pytest.raises(ParameterError, match="'ingest.clock_offset_s'"):
        Settings().with_overrides({"ingest.clock_offset_s": "soon"}, source="the command line")
    with pytest.raises(ParameterError, match="^--here: setting"):
        Settings().with_overrides({"ortho.gsd_m": 0}, source="--here")
