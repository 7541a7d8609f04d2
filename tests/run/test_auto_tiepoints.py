"""A pair folder without tiepoints.csv (issue 19): tie points found by SIFT
and checked by their Q, the DEM as good as from clicked ones."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import tifffile

from stereo.cli.main import main
from stereo.eval.score import score_dem

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"
URBAN = ROOT / "sample_pairs" / "urban"


def test_a_pair_without_tie_points_runs_as_well_as_with_them(capsys, tmp_path):
    pair = tmp_path / "pair"
    shutil.copytree(QUICK, pair)
    (pair / "tiepoints.csv").unlink()
    out = tmp_path / "out"
    assert main(["run", str(pair), "--out", str(out), "--no-report"]) == 0
    err = capsys.readouterr().err
    assert "tie points: none given;" in err and "found among" in err
    report = json.loads((out / "report.json").read_text())
    assert any(w.startswith("tie points: none given") for w in report["warnings"])
    assert report["quality"]["verdict"] == "good"
    with_clicks = tmp_path / "clicked"
    assert main(["run", str(QUICK), "--out", str(with_clicks), "--no-report", "--quiet"]) == 0
    found, clicked = score_dem(pair, out), score_dem(QUICK, with_clicks)
    assert found["nmad_m"] < 1.05 * clicked["nmad_m"]
    assert found["completeness_pct"] > clicked["completeness_pct"] - 1.0


def test_without_tie_points_a_different_scene_is_a_one_line_error(capsys, tmp_path):
    pair = tmp_path / "pair"
    shutil.copytree(QUICK, pair)
    (pair / "tiepoints.csv").unlink()
    right = tifffile.imread(pair / "right.tif")
    tifffile.imwrite(pair / "right.tif", tifffile.imread(URBAN / "right.tif")[: right.shape[0], : right.shape[1]])
    assert main(["run", str(pair), "--out", str(tmp_path / "out"), "--no-report"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tie points: none given, and" in err[0]
    assert "click 4 or more tie points into tiepoints.csv" in err[0]
    assert not (tmp_path / "out").exists()
