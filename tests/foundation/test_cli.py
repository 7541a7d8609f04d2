"""The console script: --help, --version, one-line errors with exit status 2."""

from __future__ import annotations

import subprocess
import sys

import yaml

import stereo
from stereo.cli.main import main
from stereo.config import Config, asdict


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "stereo", *args], capture_output=True, text=True, timeout=120
    )


def test_version_and_help():
    version = run_cli("--version")
    assert version.returncode == 0
    assert version.stdout.strip() == f"stereo {stereo.__version__}"
    helptext = run_cli("--help")
    assert helptext.returncode == 0
    assert "config" in helptext.stdout


def test_no_subcommand_prints_usage_and_fails(capsys):
    assert main([]) == 2
    assert "usage: stereo" in capsys.readouterr().err


def test_config_prints_the_effective_config(capsys):
    assert main(["config"]) == 0
    assert yaml.safe_load(capsys.readouterr().out) == asdict(Config())


def test_bad_config_is_one_line_on_stderr_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("matching:\n  window: 4\n")
    result = run_cli("config", str(bad))
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr == f"stereo: error: {bad}: matching.window: must be an odd integer >= 3, got 4\n"
    assert "Traceback" not in result.stderr


def test_a_closed_pipe_stops_quietly(monkeypatch):
    """``stereo config | head -1``: the reader has gone; no traceback, exit 141."""
    import io
    import os

    read_end, write_end = os.pipe()
    os.close(read_end)
    saved = os.dup(1)
    try:
        os.dup2(write_end, 1)  # main() silences fd 1 itself
        monkeypatch.setattr(sys, "stdout", io.TextIOWrapper(io.FileIO(1, "w", closefd=False), write_through=True))
        assert main(["config"]) == 141
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(write_end)


def test_verbose_figures_are_rounded_with_units():
    from stereo.cli.run_cmd import figure_lines

    lines = figure_lines({"gcp_rms_px": 0.26912345, "gcp_rms_m": 0.5930012929649086, "rejected": {"low_score": 20},
                          "blunder_ids": [], "dropped_ids": ["G05"], "completeness_pct": 97.954})
    assert lines == ["gcp_rms: 0.2691 px", "gcp_rms: 0.593 m", "rejected.low_score: 20", "blunder_ids: none",
                     "dropped_ids: G05", "completeness: 97.95 %"]
