"""``scripts/compare_runs.py`` scores two runs of a scene on the cells both DEMs cover: a DEM that only lost cells
scores as the one it came from there, whatever its own completeness."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from stereo.eval import score_dem
from stereo.io.geotiff import read_geotiff, write_geotiff
from stereo.run import run_pair
from stereo.synth import SynthSpec, synthesize

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import compare_runs


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """A scene and two run folders of it: ``a`` as run, ``b`` the same DEM with its west half gone and ``c`` with
    0.5 m of noise added."""
    root = tmp_path_factory.mktemp("compare")
    synthesize(root / "pairs" / "s1", SynthSpec(terrain="hills", size=256, seed=3))
    run_pair(root / "pairs" / "s1", root / "a" / "s1", write_report_html=False)
    dem, grid = read_geotiff(root / "a" / "s1" / "dem.tif")
    for name, changed in (("b", np.where(np.arange(dem.shape[1]) < dem.shape[1] // 2, np.nan, dem)),
                          ("c", dem + np.random.default_rng(0).normal(0, 0.5, dem.shape))):
        shutil.copytree(root / "a" / "s1", root / name / "s1")
        write_geotiff(root / name / "s1" / "dem.tif", changed.astype(np.float32), grid)
    return root


def test_lost_cells_score_as_before_on_the_common_ground(two_runs):
    rows, skipped = compare_runs.compare(two_runs / "pairs", two_runs / "a", two_runs / "b")
    assert skipped == [] and [r["scene"] for r in rows] == ["s1"]
    (row,) = rows
    assert row["ratio"] == pytest.approx(1.0, abs=1e-9)
    assert row["complete_b"] < 0.7 * row["complete_a"]
    # Over their own cells the two differ: the comparison the script exists to avoid.
    own_a = score_dem(two_runs / "pairs" / "s1", two_runs / "a" / "s1")["nmad_m"]
    assert row["nmad_a"] != pytest.approx(own_a, rel=1e-6)


def test_the_cells_one_run_alone_has_are_scored(two_runs):
    pairs, a, b = two_runs / "pairs", two_runs / "a", two_runs / "b"
    (row,), _ = compare_runs.compare(pairs, a, b)
    assert row["added"] == 0 and np.isnan(row["nmad_added"])
    have_a, have_b = compare_runs.coverage(pairs / "s1", a / "s1", b / "s1")
    west = score_dem(pairs / "s1", a / "s1", cells=have_a & ~have_b)
    assert row["lost"] == west["cells_scored"] > 0.3 * row["cells"]
    assert row["nmad_lost"] == pytest.approx(west["nmad_m"], rel=1e-9)
    (back,), _ = compare_runs.compare(pairs, b, a)
    assert (back["added"], back["lost"]) == (row["lost"], 0)
    assert back["nmad_added"] == pytest.approx(row["nmad_lost"], rel=1e-9)


def test_noise_shows_on_the_common_ground(two_runs, capsys):
    assert compare_runs.main([str(two_runs / "a"), str(two_runs / "c"), "--pairs", str(two_runs / "pairs")]) == 0
    (row,), _ = compare_runs.compare(two_runs / "pairs", two_runs / "a", two_runs / "c")
    assert row["ratio"] > 1.5
    assert "worse on 1 of 1 scenes" in capsys.readouterr().out


def test_a_missing_folder_is_one_line_and_status_2(two_runs, capsys):
    assert compare_runs.main([str(two_runs / "a"), str(two_runs / "nowhere"), "--pairs", str(two_runs / "pairs")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nowhere" in err and "folder not found" in err
