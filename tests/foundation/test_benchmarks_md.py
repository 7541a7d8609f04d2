"""``scripts/benchmarks_md.py`` writes a bench's figures under this checkout's commit only when the package
measured is this checkout's."""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import benchmarks_md


def _args(md: Path, no_write: bool = False) -> argparse.Namespace:
    return argparse.Namespace(md=str(md), no_write=no_write)


def test_the_checkouts_package_is_not_foreign(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "stereo", types.SimpleNamespace(__file__=str(benchmarks_md.ROOT / "stereo"
                                                                                  / "__init__.py")))
    assert benchmarks_md.foreign_package() is None
    md = tmp_path / "B.md"
    benchmarks_md.write_section("bench_x.py", "| a |\n| --- |\n| 1 |", _args(md))
    text = md.read_text()
    assert "<!-- bench_x.py start -->" in text and "| 1 |" in text


def test_figures_of_an_installed_copy_are_refused_and_nothing_is_written(tmp_path, monkeypatch, capsys):
    elsewhere = tmp_path / "site-packages" / "stereo"
    monkeypatch.setitem(sys.modules, "stereo", types.SimpleNamespace(__file__=str(elsewhere / "__init__.py")))
    assert benchmarks_md.foreign_package() == elsewhere.resolve()
    benchmarks_md.add_arguments(argparse.ArgumentParser())
    assert str(elsewhere.resolve()) in capsys.readouterr().err  # said at once, before the bench runs
    md = tmp_path / "B.md"
    md.write_text("kept\n")
    with pytest.raises(SystemExit) as stop:
        benchmarks_md.write_section("bench_x.py", "| a |", _args(md))
    said = capsys.readouterr().err
    assert stop.value.code == 2 and "not this checkout's" in said and "nothing written" in said
    assert md.read_text() == "kept\n"
    benchmarks_md.write_section("bench_x.py", "| a |", _args(md, no_write=True))  # printing only is allowed
    assert md.read_text() == "kept\n"
