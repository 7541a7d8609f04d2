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
