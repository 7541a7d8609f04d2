"""read_yaml: the one reader of the YAML files (config, search space, pair.yaml)."""

from __future__ import annotations

import pytest

from stereo.batch.space import load_space
from stereo.config import load_config, read_yaml
from stereo.errors import ConfigError, InputFileError
from stereo.io.pairfolder import _read_pair_yaml


def test_bad_yaml_names_the_file_and_the_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("matching:\n  window: 9\n  min_score: [0.5\n")
    with pytest.raises(ConfigError, match=r"^.*bad\.yaml: line 4: not valid YAML$"):
        read_yaml(path, "config file")


def test_bytes_that_are_not_utf8_are_a_config_error(tmp_path):
    path = tmp_path / "latin1.yaml"
    path.write_bytes("note: caf\u00e9\n".encode("latin-1"))
    message = f"{path}: not UTF-8 text (byte 0xe9 at offset 9)"
    for read in (lambda: read_yaml(path, "config file"), lambda: load_config(path), lambda: load_space(path)):
        with pytest.raises(ConfigError) as info:
            read()
        assert str(info.value) == message
    with pytest.raises(InputFileError, match="not UTF-8 text"):
        _read_pair_yaml(path)


def test_a_missing_file_says_what_it_is(tmp_path):
    with pytest.raises(ConfigError, match=r"missing\.yaml: cannot read the search space file \("):
        read_yaml(tmp_path / "missing.yaml", "the search space file")


@pytest.mark.parametrize(
    "text, value",
    [("1.0e6", 1.0e6), ("1e6", 1.0e6), ("-2.5E-3", -2.5e-3), ("1.0e+6", 1.0e6), ("+.5", 0.5), ("3.", 3.0)],
)
def test_yaml_1_2_floats_are_floats(tmp_path, text, value):
    path = tmp_path / "floats.yaml"
    path.write_text(f"x: {text}\n")
    x = read_yaml(path, "config file")["x"]
    assert isinstance(x, float) and x == value


@pytest.mark.parametrize("text, value", [("12", 12), ("0x10", 16), ("089", "089"), ("'1e6'", "1e6"), ("e6", "e6")])
def test_integers_and_strings_stay_what_they_were(tmp_path, text, value):
    path = tmp_path / "other.yaml"
    path.write_text(f"x: {text}\n")
    x = read_yaml(path, "config file")["x"]
    assert x == value and type(x) is type(value)


def test_empty_file_is_none(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("# nothing\n")
    assert read_yaml(path, "config file") is None


def test_a_config_float_in_exponent_notation(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("dem:\n  resolution: 2e0\n")
    assert load_config(path).dem.resolution == 2.0
