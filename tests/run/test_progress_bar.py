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


def test_the_final_line_gives_measured_filled_and_empty_cells(capsys, tmp_path):
    import json
    import re

    import numpy as np

    from stereo.io.geotiff import read_geotiff

    out = tmp_path / "out"
    assert main(["run", str(QUICK), "--out", str(out), "--no-report"]) == 0
    line = capsys.readouterr().err.strip().splitlines()[-1]
    found = re.search(r"\((\d+) cells at 2 m: (\d+) \(\d+ %\) measured \((\d+) by fill points alone\), "
                      r"(\d+) \(\d+ %\) filled, (\d+) empty\)", line)
    assert found, line
    valid, measured, by_fill_points, filled, empty = map(int, found.groups())
    dem, _ = read_geotiff(out / "dem.tif")
    flags, _ = read_geotiff(out / "dem_filled.tif", nodata_to_nan=False)
    assert valid == np.isfinite(dem).sum() == measured + filled and empty == dem.size - valid
    assert filled == int((flags == 1).sum()) and by_fill_points == int((flags == 2).sum()) > 0
    counts = json.loads((out / "report.json").read_text())["counts"]
    assert (counts["dem_cells_measured"], counts["dem_cells_filled"], counts["dem_cells_empty"]) == (measured, filled,
                                                                                                     empty)
