"""../shared/data/mountain_b8, the independent renderer's mountain (issue 16's
first scene: 40 degrees off nadir, 90 degrees of roll, scale 1.5, about 110 px
of parallax off the best plane), which failed before the sparse stage took
SIFT's opinion: now a DEM, scored against its exact truth."""

from __future__ import annotations

import json

from stereo.cli.main import main
from stereo.eval.score import score_dem


def test_the_independent_mountain_gets_a_good_dem(shared_data, tmp_path, capsys):
    pair = shared_data / "mountain_b8"
    out = tmp_path / "out"
    assert main(["run", str(pair), "--out", str(out), "--no-report"]) == 0
    assert "used sift" in capsys.readouterr().err  # correlation through the tie points' M_I cannot bootstrap here
    scores = score_dem(pair, out)
    # The OpenCV pipeline of the issue: 74 % complete, NMAD 0.32 m.
    assert scores["completeness_pct"] > 72.0 and scores["nmad_m"] < 0.45
    assert json.loads((out / "report.json").read_text())["quality"]["verdict"] == "good"
