"""Messages that say what is really wrong and name the file (issue 17, item 7),
each checked for its exit status, its key words and that nothing is left behind."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile

from stereo.cli.main import main
from stereo.io.geotiff import read_geotiff, write_geotiff

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"


@pytest.fixture
def pair(tmp_path):
    folder = tmp_path / "data" / "quick"
    shutil.copytree(QUICK, folder)
    return folder


def one_line_error(capsys, *args, status=2) -> str:
    got = main([str(a) for a in args])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert got == status and len(lines) == 1 and lines[0].startswith("stereo: error: "), err
    return lines[0]


def write_rows(path: Path, rows) -> None:
    header = path.read_text().splitlines()[0]
    path.write_text("\n".join([header, *(",".join(map(str, r)) for r in rows)]) + "\n")


def test_identical_tie_points_are_named_with_their_lines(capsys, pair, tmp_path):
    write_rows(pair / "tiepoints.csv", [(30, 62, 31, 62)] * 4 + [(100, 100, 101, 100)])
    line = one_line_error(capsys, "run", pair, "--out", tmp_path / "out")
    assert "tiepoints.csv: lines 2 and 3 are the same point of the left image (30, 62)" in line
    assert "at least 4 distinct tie points are needed" in line
    assert not (tmp_path / "out").exists()


def test_tie_points_in_line_are_named(capsys, pair, tmp_path):
    write_rows(pair / "tiepoints.csv", [(10 + 20 * i, 20 + 10 * i, 12 + 20 * i, 20 + 10 * i) for i in range(5)])
    assert "tiepoints.csv: the tie points lie on one line in the left image" in \
        one_line_error(capsys, "run", pair, "--out", tmp_path / "out")


def test_gcps_seen_in_one_image_only_are_named(capsys, pair, tmp_path):
    rows = [r.split(",") for r in (pair / "gcps.csv").read_text().splitlines()[1:]]
    write_rows(pair / "gcps.csv", [r for r in rows if r[4] == "left"])
    assert "gcps.csv: every observation is in the left image; the GCPs must be seen in two images" in \
        one_line_error(capsys, "run", pair, "--out", tmp_path / "out")


def test_a_broken_optional_truth_file_does_not_block_a_run_but_eval_names_it(capsys, pair, tmp_path):
    (pair / "truth" / "cameras.json").write_text("{not json")
    out = tmp_path / "out"
    assert main(["run", str(pair), "--out", str(out), "--no-report"]) == 0
    err = capsys.readouterr().err
    assert "warning: " in err and "cameras.json: line 1: not valid JSON" in err and "the run does not use it" in err
    assert (out / "dem.tif").is_file()
    assert "truth/cameras.json: line 1: not valid JSON" in one_line_error(capsys, "eval", pair, out)


def test_eval_of_a_dem_that_does_not_overlap_the_truth_is_an_error(capsys, tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(QUICK), "--out", str(out), "--no-report", "--quiet"]) == 0
    dem, grid = read_geotiff(out / "dem.tif")
    far = type(grid)(grid.x_min + 1e5, grid.y_max, grid.resolution, grid.width, grid.height, grid.epsg)
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    write_geotiff(moved / "dem.tif", dem, far)
    line = one_line_error(capsys, "eval", QUICK, moved)
    assert "moved/dem.tif: no cell of it falls on the reference's scored cells" in line
    assert "check the CRS and the GCPs" in line


def test_a_batch_names_a_folder_whose_images_are_misnamed(capsys, tmp_path):
    pairs = tmp_path / "pairs"
    shutil.copytree(QUICK, pairs / "good")
    shutil.copytree(QUICK, pairs / "bad")
    (pairs / "bad" / "left.tif").rename(pairs / "bad" / "Left.tif")
    (pairs / "notes").mkdir()  # holds nothing of a pair: not a pair, and not an error
    assert main(["batch", str(pairs), "--out", str(tmp_path / "out"), "--workers", "1", "--no-report",
                 "--quiet"]) == 1
    records = {r["name"]: r for r in json.loads((tmp_path / "out" / "batch.json").read_text())["pairs"]}
    assert sorted(records) == ["bad", "good"] and records["good"]["status"] == "ok"
    assert records["bad"]["status"] == "failed"
    assert "bad: not a pair folder: Left.tif must be named in lowercase" in records["bad"]["reason"]
    assert not (tmp_path / "out" / "bad").exists()


def test_a_batch_with_zero_workers_leaves_nothing(capsys, tmp_path):
    assert "--workers: expected an integer >= 1, got 0" in \
        one_line_error(capsys, "batch", QUICK, "--out", tmp_path / "out", "--workers", "0")
    assert list(tmp_path.iterdir()) == []


def test_an_image_that_is_not_utf8_named_gets_its_report(tmp_path):
    folder = Path(tmp_path / "caf\udce9")  # the byte 0xe9, as a file system without UTF-8 names gives it
    shutil.copytree(QUICK, folder)
    out = tmp_path / "out"
    assert main(["run", str(folder), "--out", str(out), "--quiet"]) == 0
    html = (out / "report.html").read_bytes().decode("utf-8")
    assert "caf\ufffd" in html
    assert json.loads((out / "report.json").read_text())["pair"] == str(folder)
    assert np.isfinite(read_geotiff(out / "dem.tif")[0]).any()


def test_an_image_too_small_to_match_is_named_with_its_size(capsys, pair, tmp_path):
    rng = np.random.default_rng(0)
    for view in ("left", "right"):
        tifffile.imwrite(pair / f"{view}.tif", (rng.random((30, 40)) * 255).astype(np.uint8))
    write_rows(pair / "tiepoints.csv", [(2, 2, 2, 2), (37, 2, 37, 2), (2, 27, 2, 27), (37, 27, 37, 27)])
    rows = [r.split(",") for r in (pair / "gcps.csv").read_text().splitlines()[1:]]
    write_rows(pair / "gcps.csv", [[*r[:5], i % 39, i % 29] for i, r in enumerate(rows)])
    line = one_line_error(capsys, "run", pair, "--out", tmp_path / "out")
    assert "quick/left.tif: 40 x 30 pixels; the matcher needs at least matching.pyramid_min_size (64 px)" in line


def test_a_clipped_border_of_16_bit_images_is_no_data(capsys, pair, tmp_path):
    """12-bit data in uint16 framed by 4 px of 65535: the frame is no data, and the pair still matches."""
    for view in ("left", "right"):
        image = tifffile.imread(pair / f"{view}.tif").astype(np.uint16) * 16
        image[:4], image[-4:], image[:, :4], image[:, -4:] = 65535, 65535, 65535, 65535
        tifffile.imwrite(pair / f"{view}.tif", image)
    out = tmp_path / "out"
    assert main(["run", str(pair), "--out", str(out), "--no-report", "--quiet"]) == 0
    dem, _ = read_geotiff(out / "dem.tif")
    assert np.isfinite(dem).mean() > 0.5


def test_a_run_whose_ground_control_fails_names_the_blunder(capsys, pair, tmp_path):
    """+30 m on one GCP's z leaves H undetermined; the error names the GCP the ground-control check finds."""
    rows = [r.split(",") for r in (pair / "gcps.csv").read_text().splitlines()[1:]]
    write_rows(pair / "gcps.csv", [[*r[:3], float(r[3]) + 30 * (r[0] == "G05"), *r[4:]] for r in rows])
    line = one_line_error(capsys, "run", pair, "--out", tmp_path / "out", "--no-report")
    assert "ground control: the points do not determine H" in line
    assert "stereo check-gcps names blunders: G05 (its z looks wrong: +30" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", ["run", "batch", "config"])
def test_a_config_file_that_is_not_utf8_is_named(capsys, tmp_path, command):
    config = tmp_path / "cfg.yaml"
    config.write_bytes(b"matching:\n  window: 9  # caf\xe9\n")
    args = {"run": ["run", QUICK, "--out", tmp_path / "out"], "batch": ["batch", QUICK, "--out", tmp_path / "out"],
            "config": ["config"]}[command]
    line = one_line_error(capsys, *args, "--config", config) if command != "config" else \
        one_line_error(capsys, "config", config)
    assert "cfg.yaml: not UTF-8 text (byte 0xe9 at offset" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.yaml"]
