"""`stereo run` end to end on the quick sample pair, its outputs, bad input and atomic writes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tifffile

from stereo.eval import score_dem
from stereo.eval.score import resample_to_grid
from stereo.io.geotiff import read_geotiff
from stereo.io.ply import read_ply
from stereo.run import run_pair

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"


def cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "stereo", *map(str, args)], capture_output=True, text=True,
                          timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "quick"
    result = cli("run", QUICK, "--out", out)
    assert result.returncode == 0, result.stderr
    return out, result


def test_outputs_follow_the_contract(quick_run):
    out, result = quick_run
    for name in ("dem.tif", "dem_count.tif", "dem_error.tif", "dem_filled.tif", "points.ply", "matches.csv",
                 "geometry.json", "report.json", "report.html"):
        assert (out / name).is_file(), name
    assert "Traceback" not in result.stderr
    dem, grid = read_geotiff(out / "dem.tif")
    assert dem.dtype == np.float32 and grid.epsg == 32633
    with tifffile.TiffFile(out / "dem.tif") as tif:
        tags = tif.pages[0].tags
        scale = tags["ModelPixelScaleTag"].value
        tie = tags["ModelTiepointTag"].value
    assert scale[:2] == (grid.resolution, grid.resolution)
    assert tie[3:5] == (grid.x_min, grid.y_max)  # the corner of pixel (0, 0) at (x_min, y_max)
    for layer in ("dem_count.tif", "dem_error.tif", "dem_filled.tif"):
        arr, g = read_geotiff(out / layer)
        assert g == grid and arr.shape == dem.shape
    header = (out / "matches.csv").read_text().splitlines()[0]
    assert header == "u_left,v_left,u_right,v_right,score"
    ply = read_ply(out / "points.ply")
    assert len(ply["x"]) > 1000 and np.all(np.isfinite(ply["z"]))
    geometry = json.loads((out / "geometry.json").read_text())
    P1, P2, H = (np.array(geometry[k]) for k in ("P1", "P2", "H"))
    np.testing.assert_allclose(P1 / P1[0, 0], np.hstack([np.eye(3), np.zeros((3, 1))]), atol=1e-9)
    A1 = np.array(geometry["absolute_cameras"]["left"])
    np.testing.assert_allclose(P1 @ H, A1, rtol=1e-9, atol=1e-9 * np.abs(A1).max())
    report = json.loads((out / "report.json").read_text())
    for key in ("read", "match", "orientation", "triangulation", "dem", "write", "report", "total"):
        assert key in report["timings_s"]
    counts = report["counts"]
    assert counts["accepted"] > 0.8 * counts["grid_points"] * 0.6
    assert set(counts["filtered"]) == {"behind_camera", "outside_height_range", "isolated"}
    assert len(report["gcps"]) == 24 and not report["residuals"]["blunder_ids"]
    assert "data:image/png;base64," in (out / "report.html").read_text()


def test_dem_scores_against_truth(quick_run):
    out, _ = quick_run
    scores = score_dem(QUICK, out)
    assert scores["completeness_pct"] >= 85.0
    assert scores["nmad_m"] <= 1.5
    assert abs(scores["bias_m"]) <= 1.5
    assert scores["q_epipolar_rms_px"] < 0.2


def _copy(tmp_path) -> Path:
    pair = tmp_path / "pair"
    shutil.copytree(QUICK, pair)
    return pair


def _edit_csv(path: Path, line: int, new: str | None) -> None:
    lines = path.read_text().splitlines()
    if new is None:
        del lines[line]
    else:
        lines[line] = new
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("no_left", "left"),
        ("truncated", "right.tif"),
        ("missing_column", "tiepoints.csv"),
        ("not_a_number", "gcps.csv: line 3"),
        ("duplicate_gcp", "gcps.csv: line"),
        ("seven_gcps", "8"),
        ("coplanar_gcps", "coplanar"),
        ("bad_crs", "crs"),
        ("unknown_key", "matching.windw: unknown key"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, case, expected):
    pair = _copy(tmp_path)
    config = []
    if case == "no_left":
        (pair / "left.tif").unlink()
    elif case == "truncated":
        data = (pair / "right.tif").read_bytes()
        (pair / "right.tif").write_bytes(data[: len(data) // 2])
    elif case == "missing_column":
        text = (pair / "tiepoints.csv").read_text().replace("v_right", "w_right", 1)
        (pair / "tiepoints.csv").write_text(text)
    elif case == "not_a_number":
        lines = (pair / "gcps.csv").read_text().splitlines()
        cells = lines[2].split(",")
        cells[1] = "abc"
        _edit_csv(pair / "gcps.csv", 2, ",".join(cells))
    elif case == "duplicate_gcp":
        lines = (pair / "gcps.csv").read_text().splitlines()
        (pair / "gcps.csv").write_text("\n".join(lines + [lines[1]]) + "\n")
    elif case == "seven_gcps":
        lines = (pair / "gcps.csv").read_text().splitlines()
        ids = list(dict.fromkeys(ln.split(",")[0] for ln in lines[1:]))[:7]
        kept = [ln for ln in lines[1:] if ln.split(",")[0] in ids]
        (pair / "gcps.csv").write_text("\n".join([lines[0]] + kept) + "\n")
    elif case == "coplanar_gcps":
        lines = (pair / "gcps.csv").read_text().splitlines()
        out_lines = [lines[0]]
        for ln in lines[1:]:
            c = ln.split(",")
            c[3] = "300.0"
            out_lines.append(",".join(c))
        (pair / "gcps.csv").write_text("\n".join(out_lines) + "\n")
    elif case == "bad_crs":
        (pair / "pair.yaml").write_text('crs: "WGS84"\n')
    elif case == "unknown_key":
        cfg = tmp_path / "bad.yaml"
        cfg.write_text("matching:\n  windw: 9\n")
        config = ["--config", cfg]
    out = tmp_path / "out"
    result = cli("run", pair, "--out", out, *config)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stereo: error: "), result.stderr
    assert expected in lines[0]
    assert not out.exists()
    assert not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_existing_output_needs_force(tmp_path, quick_run):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    result = cli("run", QUICK, "--out", out)
    assert result.returncode == 2 and "--force" in result.stderr
    assert (out / "keep.txt").read_text() == "mine"


def test_interrupted_run_leaves_no_output(tmp_path, monkeypatch):
    import stereo.run as run_module

    def explode(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_module, "write_matches", explode)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_pair(QUICK, out, write_report_html=False)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_the_report_is_a_few_hundred_kilobytes(quick_run):
    """Photographs as JPEG: the page stays small enough to mail and open at once."""
    out, _ = quick_run
    assert (out / "report.html").stat().st_size < 1_000_000


def test_gcp_rows_give_their_residual_vectors_and_the_report_maps_them(quick_run):
    out, _ = quick_run
    rows = json.loads((out / "report.json").read_text())["gcps"]
    assert len(rows) == 24
    for r in rows:
        assert abs(np.hypot(r["du_px"], r["dv_px"]) - r["residual_px"]) < 2e-3
    text = (out / "report.html").read_text(encoding="utf-8")
    assert 'aria-label="GCP positions and residual vectors"' in text


def test_fill_points_fill_holes_and_move_no_geometry(quick_run, tmp_path):
    out, _ = quick_run
    config = tmp_path / "grid_only.yaml"
    config.write_text("matching:\n  fill_points_px: 0\n")
    grid_only = tmp_path / "grid_only"
    result = cli("run", QUICK, "--out", grid_only, "--config", config, "--no-report")
    assert result.returncode == 0, result.stderr
    report, report0 = (json.loads((folder / "report.json").read_text()) for folder in (out, grid_only))
    assert report["counts"]["fill_points"] > 0 == report0["counts"]["fill_points"]
    for key in ("grid_points", "accepted", "rejected"):
        assert report["counts"][key] == report0["counts"][key]
    assert report["quality"] == report0["quality"] and report["residuals"] == report0["residuals"]
    geometry, geometry0 = (json.loads((folder / "geometry.json").read_text()) for folder in (out, grid_only))
    for key in ("M_I", "Q", "H"):
        np.testing.assert_array_equal(geometry[key], geometry0[key])
    # The cells the grid measures keep their heights, but where the filters (the TIN on slopes, the median) reach
    # across to the cells the fill points enter; more are valid.
    dem, grid = read_geotiff(out / "dem.tif")
    dem0 = resample_to_grid(*read_geotiff(grid_only / "dem.tif"), grid)
    measured0 = resample_to_grid(*read_geotiff(grid_only / "dem_count.tif"), grid) > 0
    assert grid.resolution == read_geotiff(grid_only / "dem.tif")[1].resolution
    assert np.count_nonzero(np.isfinite(dem)) > np.count_nonzero(np.isfinite(dem0))
    moved = np.abs(dem - dem0)[measured0 & np.isfinite(dem)]
    assert np.median(moved) < 0.001 and np.mean(moved > 0.05) < 0.08
    # dem_filled.tif marks the cells of fill points alone (2), all of them cells the grid left without a point.
    alone = read_geotiff(out / "dem_filled.tif")[0] == 2
    assert report["counts"]["dem_cells_fill_points"] == alone.sum() > 0 == report0["counts"]["dem_cells_fill_points"]
    assert not (alone & measured0).any()
    scores, scores0 = score_dem(QUICK, out), score_dem(QUICK, grid_only)
    assert scores["completeness_pct"] >= scores0["completeness_pct"]
