"""The typed configuration: defaults file, validation messages, round trip."""

from pathlib import Path

import pytest

from forestslam.config import Config, config_from_dict, config_to_toml, load_config
from forestslam.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_default_toml_is_the_built_in_default():
    assert load_config(ROOT / "configs" / "default.toml") == Config()


def test_effective_config_round_trips_through_toml(tmp_path):
    p = tmp_path / "effective.toml"
    p.write_text(config_to_toml(Config()))
    assert load_config(p) == Config()


@pytest.mark.parametrize(
    "data, message",
    [
        ({"nope": {}}, r"unknown key nope"),
        ({"io": {"chunk": 3}}, r"unknown key io\.chunk"),
        ({"io": {"chunk_points": 5}}, r"io\.chunk_points = 5 points is out of range; allowed 10000 to 100000000"),
        ({"io": {"chunk_points": "many"}}, r"io\.chunk_points = 'many' must be of type int"),
        (
            {"slices": {"correction_min_m": 4.0}},
            r"slices\.correction_min_m = 4\.0 m must be below slices\.correction_max_m",
        ),
        ({"io": 3}, r"\[io\] must be a table"),
    ],
)
def test_bad_config_names_key_value_and_range(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


def test_config_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[io\nchunk_points = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
