"""The typed config: defaults equal configs/default.yaml, bad values name their key."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from stereo import ConfigError, StereoError
from stereo.config import Config, DemConfig, GcpConfig, GeometryConfig, MatchingConfig, asdict, load_config

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_YAML = ROOT / "configs" / "default.yaml"


def test_default_yaml_lists_every_key_with_the_built_in_default():
    on_disk = yaml.safe_load(DEFAULT_YAML.read_text())
    assert on_disk == asdict(Config())
    assert load_config(DEFAULT_YAML) == Config()


def test_every_key_has_a_comment_in_default_yaml():
    lines = [ln for ln in DEFAULT_YAML.read_text().splitlines() if ln.startswith("  ") and ":" in ln]
    assert lines, "default.yaml has no keys"
    for line in lines:
        assert "#" in line, f"no comment on {line.strip()!r}"


def test_every_key_is_in_the_readme():
    readme = (ROOT / "README.md").read_text()
    for section, values in asdict(Config()).items():
        for key in values:
            assert f"`{section}.{key}`" in readme, f"{section}.{key} is not documented in README.md"


def test_config_is_frozen():
    config = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.matching.window = 9  # type: ignore[misc]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("matching:\n  window: 4\n", "matching.window: must be an odd integer >= 3, got 4"),
        ("matching:\n  window: 9.5\n", "matching.window: must be an integer, got 9.5"),
        ("matching:\n  windw: 9\n", "matching.windw: unknown key"),
        ("matchng:\n  window: 9\n", "matchng: unknown key"),
        ("matching: 3\n", "matching: must be a mapping"),
        ("matching:\n  min_score: 1.5\n", "matching.min_score: must be strictly between -1.0 and 1.0, got 1.5"),
        ("gcp:\n  reject_blunders: 1\n", "gcp.reject_blunders: must be true or false, got 1"),
        ("matching:\n  discontinuity_cost: sad\n",
         "matching.discontinuity_cost: must be one of census, ncc, got 'sad'"),
        ("matching:\n  discontinuity_cost: 1\n", "matching.discontinuity_cost: must be a str, got 1"),
        ("matching:\n  discontinuity_refine_window: 4\n",
         "matching.discontinuity_refine_window: must be 0 (off) or an odd integer >= 3, got 4"),
        ("dem:\n  resolution: -1\n", "dem.resolution: must be > 0.0, got -1.0"),
        ("dem:\n  fill_max_px: null\n", "dem.fill_max_px: must not be empty"),
        ("dem:\n  median_px: 7\n", "dem.median_px: must be one of 0, 3, 5, got 7"),
        ("geometry:\n  ransac_threshold_px: .nan\n", "geometry.ransac_threshold_px: must be a finite number"),
        ("- a\n- b\n", "expected a mapping of config keys"),
        ("matching: {window: [\n", "not valid YAML"),
    ],
)
def test_bad_config_names_the_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: ")
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_config_error_is_a_value_error_and_a_stereo_error(tmp_path):
    with pytest.raises(ValueError):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(StereoError, match="missing.yaml: cannot read config file"):
        load_config(tmp_path / "missing.yaml")


def test_partial_file_and_dotted_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("matching:\n  window: 15\ndem:\n  resolution: 2\n")
    config = load_config(path)
    assert config.matching.window == 15
    assert config.dem.resolution == 2.0 and isinstance(config.dem.resolution, float)
    assert config.matching.min_score == Config().matching.min_score
    again = config.replace({"matching.window": 7, "dem": {"fill_max_px": 0}})
    assert (again.matching.window, again.dem.resolution, again.dem.fill_max_px) == (7, 2.0, 0)
    assert config.matching.window == 15


def test_empty_file_gives_defaults(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("# nothing\n")
    assert load_config(path) == Config()


@pytest.mark.parametrize("make, message", [
    (lambda: MatchingConfig(window=4), "matching.window: must be an odd integer >= 3, got 4"),
    (lambda: MatchingConfig(min_score="high"), "matching.min_score: must be a finite number, got 'high'"),
    (lambda: DemConfig(median_px=4), "dem.median_px: must be one of 0, 3, 5, got 4"),
    (lambda: GcpConfig(reject_blunders=1), "gcp.reject_blunders: must be true or false, got 1"),
    (lambda: GeometryConfig(seed=-1), "geometry.seed: must be >= 0, got -1"),
    (lambda: Config(dem={"median_px": 3}), "dem: must be a DemConfig"),
])
def test_sections_refuse_bad_values_however_they_are_made(make, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        make()


def test_an_integer_for_a_float_field_becomes_a_float():
    dem = DemConfig(smooth_sigma=1, resolution=2)
    assert isinstance(dem.smooth_sigma, float) and isinstance(dem.resolution, float)
    assert dem == DemConfig(smooth_sigma=1.0, resolution=2.0)


def test_the_shipped_configs_load():
    """Each config of configs/ (but the tuning space, which is no config)
    loads; the scene-type ones change only their own keys."""
    files = sorted(p for p in (ROOT / "configs").glob("*.yaml") if p.name not in ("default.yaml",
                                                                                     "tune_space_example.yaml"))
    assert {p.name for p in files} >= {"close_range.yaml", "steep_terrain.yaml", "fine_grid.yaml"}
    for path in files:
        assert load_config(path) != Config()
    assert load_config(ROOT / "configs" / "steep_terrain.yaml") == Config().replace(
        {"matching.lsq_sigma": 2.0})
    assert load_config(ROOT / "configs" / "fine_grid.yaml") == Config().replace({"matching.grid_step": 1})
