"""`stereo run` by tiles read by window (stereo.run_tiled) against the whole-image run and the truth."""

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
from stereo.geometry import project
from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.io.ply import read_ply

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"
# Tiles of two pyramid levels, as real ones have: the finest level is blurred to the second image's resolution
# only below a coarser one (stereo.match.dense.match_region), and 96 px tiles have one.
TILE = 128


def cli(*args):
    return subprocess.run([sys.executable, "-m", "stereo", *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def _config(folder: Path, tile_px: int) -> Path:
    path = folder / f"tiles_{tile_px}.yaml"
    path.write_text(f"tiling:\n  tile_px: {tile_px}\n")
    return path


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    work = tmp_path_factory.mktemp("tiled")
    whole, tiled = work / "whole", work / "tiled"
    for out, config in ((whole, None), (tiled, _config(work, TILE))):
        args = ["run", QUICK, "--out", out] + (["--config", config] if config else [])
        result = cli(*args)
        assert result.returncode == 0, result.stderr
    return work, whole, tiled


def test_a_tiled_run_writes_the_contract(runs):
    _, whole, tiled = runs
    assert sorted(p.name for p in tiled.iterdir()) == sorted(p.name for p in whole.iterdir())
    report = json.loads((tiled / "report.json").read_text())
    assert report["tiling"]["tile_px"] == TILE and report["counts"]["tiles"] == 4
    assert report["quality"]["verdict"] == "good"
    header = (tiled / "matches.csv").read_text().splitlines()
    assert header[0] == "u_left,v_left,u_right,v_right,score"
    assert len(header) - 1 == report["counts"]["accepted"] + report["counts"]["fill_points"]
    ply = read_ply(tiled / "points.ply")
    assert len(ply["x"]) == report["counts"]["points_kept"]
    assert not list(tiled.parent.glob(".tiled.tiles-*"))  # the cache is gone


def test_a_tiled_dem_scores_as_the_whole_one(runs):
    _, whole, tiled = runs
    a, b = score_dem(QUICK, whole), score_dem(QUICK, tiled)
    assert abs(a["completeness_pct"] - b["completeness_pct"]) < 2.0
    # The tiled run's matches differ from the whole run's by a few hundredths of a pixel (its geometry is fitted on a
    # coarse level), with the second pass (matching.second_pass_sigma) as without it; on this small pair that moves
    # the DEM's NMAD by several per cent either way.
    assert b["nmad_m"] < 1.15 * a["nmad_m"]


def test_no_seam_along_the_tile_borders(runs):
    """The tiled DEM's error against the truth is no larger where the cells see the first image's tile borders."""
    _, _, tiled = runs
    pair = read_pair(QUICK)
    dem, grid = read_geotiff(tiled / "dem.tif")
    truth, truth_grid = read_geotiff(pair.truth_dem)
    error = np.abs(dem - resample_to_grid(truth, truth_grid, grid))
    geometry = json.loads((tiled / "geometry.json").read_text())
    A1 = np.array(geometry["absolute_cameras"]["left"])
    rows, cols = np.nonzero(np.isfinite(error))
    x, y = grid.colrow_to_xy(cols, rows)
    uv = project(A1, np.column_stack([x, y, dem[rows, cols]]))
    to_border = np.min(np.abs((uv + TILE / 2) % TILE - TILE / 2), axis=1)
    near, far = error[rows, cols][to_border < 3], error[rows, cols][to_border > 8]
    assert len(near) > 100
    assert np.median(near) < 1.3 * np.median(far) + 0.02


def test_workers_and_dask_make_the_same_dem(runs):
    work, _, tiled = runs
    pytest.importorskip("distributed")
    reference, _ = read_geotiff(tiled / "dem.tif")
    for extra, name in ((["--workers", 2], "pool"), (["--workers", 2, "--scheduler", "local"], "dask")):
        out = work / name
        result = cli("run", QUICK, "--out", out, "--no-report", "--config", _config(work, TILE), *extra)
        assert result.returncode == 0, result.stderr
        dem, _ = read_geotiff(out / "dem.tif")
        np.testing.assert_array_equal(dem, reference)


def test_a_ceiling_too_small_is_refused_before_any_work(tmp_path):
    out = tmp_path / "out"
    result = cli("run", QUICK, "--out", out, "--max-memory", "0.1GB", "--config", _config(tmp_path, TILE))
    assert result.returncode == 2
    assert "--max-memory: 0.1 GB is too small" in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_a_corrupt_tile_fails_the_run_cleanly(tmp_path):
    pair = tmp_path / "pair"
    shutil.copytree(QUICK, pair)
    image = tifffile.imread(pair / "left.tif")
    (pair / "left.tif").unlink()
    tifffile.imwrite(pair / "left.tif", image, tile=(64, 64), compression="zlib")
    with tifffile.TiffFile(pair / "left.tif") as tif:
        page = tif.pages[0]
        offset, count = page.dataoffsets[6], page.databytecounts[6]
    with open(pair / "left.tif", "r+b") as fh:
        fh.seek(offset + 2)
        fh.write(b"\xff" * (count - 4))
    out = tmp_path / "out"
    result = cli("run", pair, "--out", out, "--config", _config(tmp_path, TILE))
    assert result.returncode == 2, result.stderr
    assert "left.tif: tile 6 (rows 64-127, columns 128-191) is corrupt" in result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists() and not list(tmp_path.glob(".out.tiles-*"))


def test_too_little_disk_for_the_cache_is_refused_before_any_work(tmp_path, monkeypatch):
    from stereo.errors import InputFileError
    from stereo.run import run_pair

    out = tmp_path / "out"
    monkeypatch.setattr("shutil.disk_usage", lambda _p: shutil._ntuple_diskusage(10**10, 10**10 - 10**6, 10**6))
    with pytest.raises(InputFileError, match="the output and the tiled run's cache beside it needs about"):
        run_pair(QUICK, out, _config(tmp_path, TILE), write_report_html=False)
    assert not out.exists() and not list(tmp_path.glob(".out.tiles-*"))


def test_png_images_are_decoded_once_into_tiled_tiffs(runs, tmp_path):
    import cv2

    _, _, tiled = runs
    pair = tmp_path / "png"
    shutil.copytree(QUICK, pair)
    for view in ("left", "right"):
        image = tifffile.imread(pair / f"{view}.tif")
        (pair / f"{view}.tif").unlink()
        cv2.imwrite(str(pair / f"{view}.png"), image)
    out = tmp_path / "out"
    result = cli("run", pair, "--out", out, "--no-report", "--config", _config(tmp_path, TILE))
    assert result.returncode == 0, result.stderr
    np.testing.assert_array_equal(read_geotiff(out / "dem.tif")[0], read_geotiff(tiled / "dem.tif")[0])


def test_a_tiled_run_takes_the_output_options(runs, tmp_path):
    work, whole, _ = runs
    out = tmp_path / "laea"
    result = cli("run", QUICK, "--out", out, "--no-report", "--config", _config(tmp_path, TILE), "--crs", "EPSG:3035",
                 "--resolution", "3", "--nodata", "-9999")
    assert result.returncode == 0, result.stderr
    dem, grid = read_geotiff(out / "dem.tif")
    assert grid.epsg == 3035 and grid.resolution == 3
    figures = score_dem(QUICK, out)
    assert figures["completeness_pct"] > 85 and figures["nmad_m"] < 2 * score_dem(QUICK, whole)["nmad_m"]
