"""stereo run's progress bar on a terminal names the running stage and, in
the matching, the running pyramid level (issue 19)."""

from __future__ import annotations

import io
import sys
from pathlib import Path

from stereo.cli.main import main

QUICK = Path(__file__).resolve().parents[2] / "sample_pairs" / "quick"


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_bar_names_the_running_stage_and_level(monkeypatch, tmp_path):
    terminal = Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert main(["run", str(QUICK), "--out", str(tmp_path / "out"), "--no-report"]) == 0
    shown = terminal.getvalue().split("\r")
    assert any(s.startswith("stereo run: 0/6 stages") and s.rstrip().endswith(", read") for s in shown)
    levels = [s.rstrip().rsplit(", ", 1)[-1] for s in shown if ", match, level " in s]
    assert levels[0] == "level 1 of 3" and levels[-1] == "level 3 of 3"  # quick's three levels, in order
    assert any(s.rstrip().endswith(", orientation") for s in shown)
    assert not any("s/stage" in s or "stage/s" in s for s in shown)  # no rate for stages of such different lengths
