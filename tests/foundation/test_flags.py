"""One convention for the flags of every subcommand: --out, --force, --quiet, --verbose; stereo config --defaults."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from stereo.cli.main import build_parser, main
from stereo.cli.progress import configure_logging, verbose_log
from stereo.config import Config, asdict, default_config_text

ROOT = Path(__file__).resolve().parents[2]
TALKERS = ("run", "batch", "tune", "synth", "eval", "check-gcps", "config")
WRITERS = ("run", "batch", "tune", "synth", "eval", "check-gcps")


def options_of(command: str) -> set[str]:
    subparsers = next(a for a in build_parser()._actions if a.dest == "==SUPPRESS==" or a.choices)
    parser = subparsers.choices[command]
    return {option for action in parser._actions for option in action.option_strings}


@pytest.mark.parametrize("command", TALKERS)
def test_every_subcommand_has_quiet_and_verbose_and_the_writers_force(command):
    options = options_of(command)
    assert {"--quiet", "--verbose"} <= options
    assert ("--force" in options) == (command in WRITERS)
    if command in ("run", "batch", "tune", "synth"):
        assert "--out" in options  # an output folder, always


def test_quiet_and_verbose_exclude_each_other(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["config", "--quiet", "--verbose"])
    assert stop.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_verbose_goes_through_logging_and_quiet_silences_it(capsys):
    try:
        configure_logging(verbose=True)
        verbose_log().info("a detail")
        logging.getLogger("stereo.cli").warning("a warning")
        configure_logging()
        verbose_log().info("not shown")
        configure_logging(quiet=True)
        logging.getLogger("stereo.cli").warning("not shown either")
    finally:
        configure_logging()
    assert capsys.readouterr().err.splitlines() == ["stereo: a detail", "stereo: a warning"]


def test_config_defaults_prints_the_shipped_commented_file(capsys):
    shipped = ROOT / "stereo" / "data" / "default.yaml"
    assert shipped.read_bytes() == (ROOT / "configs" / "default.yaml").read_bytes()
    assert main(["config", "--defaults"]) == 0
    text = capsys.readouterr().out
    assert text == default_config_text() == shipped.read_text()
    assert text.startswith("# ") and yaml.safe_load(text) == asdict(Config())
    assert main(["config", "--defaults", "configs/default.yaml"]) == 2
    assert "takes no FILE" in capsys.readouterr().err


def test_the_wheel_ships_the_default_file():
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "data/*.yaml" in package_data["stereo"]


def test_config_quiet_only_checks_and_verbose_names_the_changed_keys(tmp_path, capsys):
    config = tmp_path / "c.yaml"
    config.write_text("matching:\n  window: 7\n")
    assert main(["config", str(config), "--quiet"]) == 0
    assert capsys.readouterr() == ("", "")
    assert main(["config", str(config), "--verbose"]) == 0
    out, err = capsys.readouterr()
    assert yaml.safe_load(out)["matching"]["window"] == 7
    assert err.splitlines() == [f"stereo: read {config}", "stereo:   matching.window: 9 -> 7"]
    config.write_text("matching:\n  window: 4\n")
    assert main(["config", str(config), "--quiet"]) == 2
    assert "matching.window" in capsys.readouterr().err


def test_run_help_points_to_config_defaults_not_to_the_repository():
    for command in ("run", "batch"):
        text = subprocess.run([sys.executable, "-m", "stereo", command, "--help"], capture_output=True, text=True,
                              timeout=60, cwd="/").stdout
        assert "configs/default.yaml" not in text and "stereo config --defaults" in " ".join(text.split())


def test_synth_takes_out_and_warns_on_the_old_positional(tmp_path, capsys):
    small = ["--size", "64", "--gsd", "10"]
    assert main(["synth", "--out", str(tmp_path / "a"), *small, "--quiet"]) == 0
    assert capsys.readouterr() == ("", "") and (tmp_path / "a" / "gcps.csv").is_file()
    assert main(["synth", str(tmp_path / "b"), *small]) == 0
    out, err = capsys.readouterr()
    assert out.startswith(f"wrote {tmp_path / 'b'}") and "positional OUT_DIR is deprecated; use --out" in err
    assert main(["synth", str(tmp_path / "c"), "--out", str(tmp_path / "d"), *small]) == 2
    assert main(["synth", *small]) == 2
    assert "expected the pair folder to write, as --out DIR" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "a"), *small, "--force", "--verbose"]) == 0
    err = capsys.readouterr().err
    assert "stereo: specification: terrain hills" in err and "gcps.csv" in err


def test_eval_quiet_verbose_and_a_json_it_did_not_write(tmp_path, capsys):
    quick, run = ROOT / "sample_pairs" / "quick", tmp_path / "run"
    assert main(["run", str(quick), "--out", str(run), "--no-report", "--quiet"]) == 0
    capsys.readouterr()
    figures = tmp_path / "eval.json"
    assert main(["eval", str(quick), str(run), "--json", str(figures), "--quiet"]) == 0
    assert capsys.readouterr() == ("", "")
    first = json.loads(figures.read_text())
    assert 0 < first["nmad_m"] < 0.5
    # An earlier eval's file is replaced; another file only with --force.
    assert main(["eval", str(quick), str(run), "--json", str(figures), "--verbose"]) == 0
    out, err = capsys.readouterr()
    assert "NMAD" in out and "stereo: DEM: " in err and "EPSG:32633" in err and "scored cells have a DEM value" in err
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": 1}\n')
    assert main(["eval", str(quick), str(run), "--json", str(notes)]) == 2
    assert "is not an earlier `stereo eval --json` output" in capsys.readouterr().err
    assert json.loads(notes.read_text()) == {"mine": 1}
    assert main(["eval", str(quick), str(run), "--json", str(notes), "--force", "--quiet"]) == 0
    assert json.loads(notes.read_text()) == first
