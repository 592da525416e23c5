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
    for section, model in Settings.model_fields.items():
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
