"""`stereo run --resolution/--crs/--nodata`: the DEM's cell size, CRS and nodata value, checked against the truth."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest
import tifffile
from scipy import ndimage

from stereo.eval import score_dem
from stereo.eval.metrics import dem_error_stats
from stereo.geometry import project
from stereo.io.geotiff import read_geotiff
from stereo.io.ply import read_ply

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"  # pair.yaml: crs EPSG:32633, dem_resolution 2.0
LAEA = 3035  # ETRS89 / LAEA Europe: metres, its grid turned by a few degrees against UTM 33N there


def cli(*args):
    return subprocess.run([sys.executable, "-m", "stereo", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def laea_run(tmp_path_factory):
    """The quick pair run to EPSG:3035 at 1.5 m with -9999 for no data, over a config asking for 3 m."""
    base = tmp_path_factory.mktemp("options")
    config = base / "coarse.yaml"
    config.write_text("dem:\n  resolution: 3.0\n")
    out = base / "laea"
    result = cli("run", QUICK, "--out", out, "--config", config, "--resolution", 1.5, "--crs", f"EPSG:{LAEA}",
                 "--nodata", -9999, "--no-report", "--verbose")
    assert result.returncode == 0, result.stderr
    return out, result.stderr


def test_the_dem_is_in_the_chosen_crs_cell_size_and_nodata(laea_run):
    out, _ = laea_run
    dem, grid = read_geotiff(out / "dem.tif")
    assert grid.epsg == LAEA and grid.resolution == 1.5  # --resolution over the config and pair.yaml
    with tifffile.TiffFile(out / "dem.tif") as tif:
        raw = tif.pages[0].asarray()
        assert tif.pages[0].tags["GDAL_NODATA"].value.strip("\0") == "-9999.0"
        assert tif.pages[1].tags["GDAL_NODATA"].value.strip("\0") == "-9999.0"
    assert np.array_equal(raw == -9999.0, np.isnan(dem)) and np.isnan(dem).any() and not np.isnan(raw).any()
    report = json.loads((out / "report.json").read_text())
    assert (report["crs_epsg"], report["working_crs_epsg"], report["dem_nodata"]) == (LAEA, 32633, -9999.0)
    assert report["config"]["dem"]["resolution"] == 1.5 and report["dem_resolution_m"] == 1.5


def test_the_reprojected_dem_matches_the_truth(laea_run):
    """Each DEM cell centre, taken back to UTM 33N with pyproj, against the truth DEM there (bilinear)."""
    out, _ = laea_run
    dem, grid = read_geotiff(out / "dem.tif")
    truth, truth_grid = read_geotiff(QUICK / "truth" / "dem.tif")
    X, Y = grid.cell_centres()
    valid = np.isfinite(dem)
    to_utm = pyproj.Transformer.from_crs(f"EPSG:{LAEA}", "EPSG:32633", always_xy=True)
    x, y = to_utm.transform(X[valid], Y[valid])
    col, row = truth_grid.xy_to_colrow(x, y)
    reference = ndimage.map_coordinates(truth.astype(float), [row, col], order=1, cval=np.nan)
    stats = dem_error_stats(dem[valid] - reference)
    # The quick pair's own run scores NMAD 0.38 m, bias +0.07 m against its truth.
    assert stats["count"] > 0.8 * valid.sum()
    assert stats["nmad_m"] < 0.5 and abs(stats["bias_m"]) < 0.2
    # stereo eval reprojects the truth's cells the other way and agrees.
    scored = score_dem(QUICK, out)
    assert scored["nmad_m"] < 0.5 and scored["completeness_pct"] > 85
    assert abs(scored["nmad_m"] - stats["nmad_m"]) < 0.05


def test_points_follow_the_dem_and_the_orientation_stays_in_the_pairs_crs(laea_run):
    out, _ = laea_run
    _, grid = read_geotiff(out / "dem.tif")
    las = laspy.read(out / "points.laz")
    # WKT 1 has no axis order, EPSG:3035 is northing first: pyproj names the code at a lower confidence.
    assert las.header.parse_crs().to_epsg(min_confidence=20) == LAEA
    ply = read_ply(out / "points.ply")
    for x, y in ((las.x, las.y), (ply["x"], ply["y"])):
        assert grid.x_min <= x.min() and x.max() <= grid.x_max and grid.y_min <= y.min() and y.max() <= grid.y_max
    # geometry.json's cameras map the GCPs' UTM coordinates onto their clicks.
    cameras = json.loads((out / "geometry.json").read_text())["absolute_cameras"]
    gcps = np.genfromtxt(QUICK / "gcps.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    left = gcps["image"] == "left"
    xyz = np.column_stack([gcps["x"], gcps["y"], gcps["z"]])[left]
    residual = np.linalg.norm(project(np.array(cameras["left"]), xyz) - np.column_stack([gcps["u"], gcps["v"]])[left],
                              axis=1)
    assert np.median(residual) < 1.0


def test_verbose_prints_the_stages_and_figures_with_units(laea_run):
    _, err = laea_run
    lines = err.splitlines()
    assert all(line.startswith("stereo: ") for line in lines)
    stages = [line.split()[1] for line in lines if line.endswith(" s") and line.count(":") == 2]
    assert stages[:5] == ["read:", "match:", "orientation:", "triangulation:", "dem:"]
    assert any(line.startswith("stereo:   gcp_rms: ") and line.endswith(" m") for line in lines)
    assert lines[-1].startswith("stereo: wrote ") and "at 1.5 m" in lines[-1]


@pytest.mark.parametrize(("args", "message"), [
    (("--crs", "EPSG:4326"), "--crs: EPSG:4326 (WGS 84) is a geographic CRS"),
    (("--crs", "local"), "--crs: expected 'EPSG:<code>'"),
    (("--resolution", "0"), "--resolution: expected a cell size in metres > 0, got 0.0"),
    (("--nodata", "inf"), "--nodata: expected NaN or a number"),
])
def test_bad_options_are_one_line_exit_2(tmp_path, args, message):
    result = cli("run", QUICK, "--out", tmp_path / "out", *args)
    assert result.returncode == 2 and result.stderr.startswith(f"stereo: error: {message}"), result.stderr
    assert len(result.stderr.splitlines()) == 1 and not (tmp_path / "out").exists()


def test_crs_needs_a_pair_in_a_known_crs(tmp_path):
    pair = tmp_path / "local"
    shutil.copytree(QUICK, pair)
    (pair / "pair.yaml").write_text("dem_resolution: 2.0\n")
    result = cli("run", pair, "--out", tmp_path / "out", "--crs", f"EPSG:{LAEA}")
    assert result.returncode == 2 and "sets no crs, so the pair is in a local frame" in result.stderr
    assert not (tmp_path / "out").exists()
