"""`stereo pair init`: a pair folder from files anywhere, GCPs in the contract's, OpenDroneMap's and the Ames Stereo
Pipeline's formats, checked against the synthetic truth of the quick sample pair, and one run end to end."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyproj
import pytest

from stereo.cli.main import main
from stereo.eval import score_dem
from stereo.io.images import read_image, write_image
from stereo.io.pairfolder import read_gcp_table, read_pair
from tests.jpeg_exif import with_orientation

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"
EPSG = 32633  # quick's CRS, WGS 84 / UTM zone 33N
NAMES = {"left": "IMG_0001.tif", "right": "IMG_0002.tif"}
# gcps.csv holds metres to 4 decimals; degrees written with 10 decimals are 1e-5 m; pixels are kept to 6 decimals.
XYZ_TOLERANCE_M = 1e-3
UV_TOLERANCE_PX = 1e-6


@pytest.fixture(scope="module")
def truth():
    return read_gcp_table(QUICK / "gcps.csv")


@pytest.fixture
def src(tmp_path):
    """quick's images and tie points under other names, in a folder of their own."""
    folder = tmp_path / "src"
    folder.mkdir()
    for view, name in NAMES.items():
        shutil.copyfile(QUICK / f"{view}.tif", folder / name)
    shutil.copyfile(QUICK / "tiepoints.csv", folder / "ties.csv")
    shutil.copyfile(QUICK / "gcps.csv", folder / "gcps.csv")
    return folder


def init(src: Path, out: Path, gcps: Path, *options: str, capsys=None) -> tuple[int, str, str]:
    code = main(["pair", "init", str(out), "--left", str(src / NAMES["left"]), "--right", str(src / NAMES["right"]),
                 "--gcps", str(gcps), *options])
    captured = capsys.readouterr() if capsys is not None else None
    return code, captured.out if captured else "", captured.err if captured else ""


def to_lonlat(xyz: np.ndarray, target: str) -> np.ndarray:
    transformer = pyproj.Transformer.from_crs(f"EPSG:{EPSG}", target, always_xy=True)
    return np.column_stack(transformer.transform(xyz[:, 0], xyz[:, 1], xyz[:, 2]))


def odm_text(truth, header: str, *, named: bool = True, sep: str = " ", crs: str | None = None,
             others: int = 0) -> str:
    """``truth`` as a gcp_list.txt (coordinates converted to ``crs`` when given), with ``others`` rows of an image
    not in the pair."""
    xyz = to_lonlat(truth.world_xyz, crs) if crs else truth.world_xyz
    rows = [header]
    for i in range(len(truth.ids)):
        words = [f"{v:.10f}" if crs else f"{v:.4f}" for v in xyz[i]] + [f"{c:.6f}" for c in truth.uv[i]]
        words.append(NAMES[str(truth.image[i])])
        if named:
            words += [str(truth.ids[i]), "extra-field"]
        rows.append(sep.join(words))
        if i < others:
            rows.append(sep.join(words[:5] + ["DJI_9999.JPG"] + words[6:]))
    return "\n".join(rows) + "\n"


def asp_text(truth, sep: str = " ", other_image: bool = False, third: str | None = None) -> str:
    """``truth`` as an ASP .gcp: one line per GCP, latitude and longitude from pyproj, height above the ellipsoid
    (with ``third``, the right image's observations once more under that image name)."""
    lonlath = to_lonlat(truth.world_xyz, "EPSG:4979")
    lines = ["# id lat lon height sigmas, then image col row sigmas"]
    for point in dict.fromkeys(truth.ids.tolist()):
        rows = np.flatnonzero(truth.ids == point)
        lon, lat, h = lonlath[rows[0]]
        words = [point.removeprefix("G"), f"{lat:.10f}", f"{lon:.10f}", f"{h:.4f}", "0.5", "0.5", "1.0"]
        for r in rows:
            names = [NAMES[str(truth.image[r])]] + ([third] if third and truth.image[r] == "right" else [])
            for name in names:
                words += [name, f"{truth.uv[r, 0]:.6f}", f"{truth.uv[r, 1]:.6f}", "1", "1"]
        if other_image:
            words += ["/elsewhere/ortho.tif", "10", "20", "1", "1"]
        lines.append(sep.join(words))
    return "\n".join(lines) + "\n"


def assert_same_gcps(out: Path, truth, ids: dict[str, str] | None = None):
    got = read_gcp_table(out / "gcps.csv")
    key = {(str(i), str(v)): k for k, (i, v) in enumerate(zip(truth.ids, truth.image))}
    mapped = [ids.get(str(i), str(i)) if ids is not None else str(i) for i in got.ids]
    order = np.array([key[(i, str(v))] for i, v in zip(mapped, got.image)])
    assert sorted(order.tolist()) == list(range(len(truth.ids)))
    np.testing.assert_allclose(got.world_xyz, truth.world_xyz[order], atol=XYZ_TOLERANCE_M, rtol=0)
    np.testing.assert_allclose(got.uv, truth.uv[order], atol=UV_TOLERANCE_PX, rtol=0)


def test_csv_folder_links_the_images_and_reads_like_the_original(src, tmp_path, truth, capsys):
    out = tmp_path / "pair"
    code, stdout, _ = init(src, out, src / "gcps.csv", "--crs", f"EPSG:{EPSG}", "--tiepoints", str(src / "ties.csv"),
                           capsys=capsys)
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["gcps.csv", "left.tif", "pair.yaml", "pair_init.json",
                                                     "right.tif", "tiepoints.csv"]
    for view, name in NAMES.items():
        assert os.path.samefile(out / f"{view}.tif", src / name)  # hard links on one file system
        assert f"{view}.tif: hard link to {src / name}" in stdout
    assert (out / "tiepoints.csv").read_bytes() == (QUICK / "tiepoints.csv").read_bytes()
    assert (out / "pair.yaml").read_text() == f"crs: EPSG:{EPSG}\n"
    assert_same_gcps(out, truth)
    pair, original = read_pair(out), read_pair(QUICK)
    assert pair.crs_epsg == EPSG and pair.gcps.ids.tolist() == original.gcps.ids.tolist()
    np.testing.assert_array_equal(pair.left.data, original.left.data)
    record = json.loads((out / "pair_init.json").read_text())
    assert record["sources"]["left"] == str((src / NAMES["left"]).resolve()) and record["gcp_format"] == "csv"


def test_images_are_copied_where_links_fail(src, tmp_path, monkeypatch, capsys):
    def refuse(*args, **kwargs):
        raise OSError(errno.EXDEV, "Invalid cross-device link")

    monkeypatch.setattr(os, "link", refuse)
    out = tmp_path / "pair"
    code, stdout, _ = init(src, out, src / "gcps.csv", capsys=capsys)
    assert code == 0 and "left.tif: copy of" in stdout
    assert not os.path.samefile(out / "left.tif", src / NAMES["left"])
    assert (out / "left.tif").read_bytes() == (src / NAMES["left"]).read_bytes()
    assert not (out / "pair.yaml").exists()  # no --crs: a local frame


@pytest.mark.parametrize("header, named, sep, crs", [
    (f"EPSG:{EPSG}", True, " ", None),
    ("WGS84 UTM 33N", False, "\t", None),
    ("+proj=utm +zone=33 +datum=WGS84 +units=m +no_defs", True, " \t ", None),
    ("EPSG:4326", True, " ", "EPSG:4326"),
])
def test_odm_gcp_list(src, tmp_path, truth, capsys, header, named, sep, crs):
    gcp_list = src / "gcp_list.txt"
    gcp_list.write_text(odm_text(truth, header, named=named, sep=sep, crs=crs, others=3))
    options = ["--gcp-format", "odm"] + (["--crs", f"EPSG:{EPSG}"] if crs else [])
    code, stdout, stderr = init(src, tmp_path / "pair", gcp_list, *options, capsys=capsys)
    assert code == 0, stderr
    assert "skipped 3 observations of other images (DJI_9999.JPG)" in stdout
    assert ("converted from EPSG:4326" in stdout) == bool(crs)
    assert (tmp_path / "pair" / "pair.yaml").read_text() == f"crs: EPSG:{EPSG}\n"
    if named:
        assert_same_gcps(tmp_path / "pair", truth)
    else:  # ODM's grouping by coordinates: gcp1, gcp2, ... in order of first appearance
        first = list(dict.fromkeys(truth.ids.tolist()))
        assert_same_gcps(tmp_path / "pair", truth, {f"gcp{k + 1}": g for k, g in enumerate(first)})


def test_odm_in_degrees_needs_crs_and_names_the_utm_zone(src, tmp_path, truth, capsys):
    gcp_list = src / "gcp_list.txt"
    gcp_list.write_text(odm_text(truth, "EPSG:4326", crs="EPSG:4326"))
    code, _, stderr = init(src, tmp_path / "pair", gcp_list, "--gcp-format", "odm", capsys=capsys)
    assert code == 2 and not (tmp_path / "pair").exists()
    assert stderr.startswith(f"stereo: error: {gcp_list}: the GCPs are in 'EPSG:4326'") and stderr.count("\n") == 1
    assert "expected --crs EPSG:<code>" in stderr and f"e.g. EPSG:{EPSG}" in stderr


@pytest.mark.parametrize("sep, other_image", [(" ", False), (", ", True)])
def test_asp_gcp_file(src, tmp_path, truth, capsys, sep, other_image):
    gcp = src / "points.gcp"
    gcp.write_text(asp_text(truth, sep, other_image))
    code, stdout, stderr = init(src, tmp_path / "pair", gcp, "--gcp-format", "asp", "--crs", f"EPSG:{EPSG}",
                                capsys=capsys)
    assert code == 0, stderr
    assert "converted from EPSG:4979" in stdout
    assert ("skipped 12 observations of other images (/elsewhere/ortho.tif)" in stdout) == other_image
    assert_same_gcps(tmp_path / "pair", truth, {g.removeprefix("G"): g for g in truth.ids.tolist()})
    got = read_gcp_table(tmp_path / "pair" / "gcps.csv")
    assert got.ids[0] == "01"  # ASP's ids, as written


def test_asp_needs_crs(src, tmp_path, truth, capsys):
    gcp = src / "points.gcp"
    gcp.write_text(asp_text(truth))
    code, _, stderr = init(src, tmp_path / "pair", gcp, "--gcp-format", "asp", capsys=capsys)
    assert code == 2 and "expected --crs EPSG:<code>" in stderr and f"e.g. EPSG:{EPSG}" in stderr


@pytest.mark.parametrize("fmt, edit, message", [
    ("odm", lambda lines: ["UTM somewhere"] + lines[1:],
     r"gcp_list.txt: line 1: expected the coordinate system: a PROJ string .*got 'UTM somewhere'"),
    ("odm", lambda lines: ["EPSG:99999999"] + lines[1:], r"gcp_list.txt: line 1: 'EPSG:99999999' is not a CRS"),
    ("odm", lambda lines: lines[:3] + ["534715.78 4157549.46 294.57 141.6"] + lines[3:],
     r"gcp_list.txt: line 4: expected at least 6 values separated by spaces or tabs \(geo_x geo_y geo_z im_x im_y "
     r"image_name \[gcp_name\] \[extra \.\.\.\]\), got 4"),
    ("odm", lambda lines: lines[:2] + [lines[2].replace(lines[2].split()[3], "12,5", 1)] + lines[3:],
     r"gcp_list.txt: line 3, field im_x: expected a finite number, got '12,5'"),
    ("odm", lambda lines: lines[:5] + [lines[5].replace(lines[5].split()[0], "nan", 1)] + lines[6:],
     r"gcp_list.txt: line 6, field geo_x: expected a finite number, got 'nan'"),
    ("odm", lambda lines: lines[:2] + [lines[2].replace(" G", " G,", 1)] + lines[3:],
     r"gcp_list.txt: line 3, field gcp_name: expected a name without commas or quotes, got 'G,\d+'"),
    ("odm", lambda lines: [lines[0]] + [ln.replace("IMG_", "DSC_") for ln in lines[1:]],
     r"gcp_list.txt: of the images given \('IMG_0001.tif', 'IMG_0002.tif'\) the rows name none, and otherwise "
     r"'DSC_0001.tif', 'DSC_0002.tif'; expected rows naming two of them or more by their file names"),
    ("odm", lambda lines: [lines[0]] + [ln.replace("IMG_0001", "DSC_0001") for ln in lines[1:]],
     r"gcp_list.txt: of the images given .* the rows name only the right image, and otherwise 'DSC_0001.tif'"),
    ("odm", lambda lines: lines[:1], r"gcp_list.txt: no ground control rows after the coordinate system"),
    ("odm", lambda lines: lines[:1] + [ln for ln in lines[1:] if ln.split()[6] < "G06"],
     r"gcp_list.txt: at least 8 distinct GCP ids are needed, got 5"),
    ("odm", lambda lines: lines[:4] + [lines[4].replace(lines[4].split()[3], "4000", 1)] + lines[5:],
     r"gcp_list.txt: line 5: GCP observation \(4000, [\d.]+\) is outside the (left|right) image \(256x256 pixels"),
    ("asp", lambda lines: lines[:2] + [" ".join(lines[2].split()[:-1])] + lines[3:],
     r"points.gcp: line 3: expected id lat lon height x_sigma y_sigma z_sigma, then image col row col_sigma "
     r"row_sigma per image \(7 \+ 5 k values separated by spaces or commas\), got 16"),
    ("asp", lambda lines: lines[:3] + [lines[3].replace(lines[3].split()[9], "left-ish", 1)] + lines[4:],
     r"points.gcp: line 4, field row1: expected a finite number, got 'left-ish'"),
    ("asp", lambda lines: lines[:1] + [" ".join([lines[1].split()[0], lines[1].split()[2], lines[1].split()[1]]
                                                + lines[1].split()[3:])] + lines[2:],
     r"points.gcp: line 2: GCP '01' at x, y = .* is outside the area of use of EPSG:32633"),
    ("asp", lambda lines: lines[:1] + [lines[1].replace(lines[1].split()[1], "95.0", 1)] + lines[2:],
     r"points.gcp: line 2: lat, lon = \(95, [\d.]+\); expected degrees, latitude -90 to 90 then longitude"),
])
def test_bad_rows_are_one_line_naming_file_and_line(src, tmp_path, truth, capsys, fmt, edit, message):
    path = src / ("gcp_list.txt" if fmt == "odm" else "points.gcp")
    text = odm_text(truth, f"EPSG:{EPSG}") if fmt == "odm" else asp_text(truth)
    path.write_text("\n".join(edit(text.splitlines())) + "\n")
    code, _, stderr = init(src, tmp_path / "pair", path, "--gcp-format", fmt, "--crs", f"EPSG:{EPSG}",
                           capsys=capsys)
    assert code == 2 and stderr.count("\n") == 1 and "Traceback" not in stderr
    assert stderr.startswith(f"stereo: error: {src}/")
    assert re.search(message, stderr), stderr
    assert not (tmp_path / "pair").exists()


def test_output_safety(src, tmp_path, capsys):
    out = tmp_path / "pair"
    assert init(src, out, src / "gcps.csv", capsys=capsys)[0] == 0
    code, _, stderr = init(src, out, src / "gcps.csv", capsys=capsys)
    assert code == 2 and "output folder exists; use --force" in stderr
    before = (out / "pair_init.json").read_text()
    assert init(src, out, src / "gcps.csv", "--crs", f"EPSG:{EPSG}", "--force", capsys=capsys)[0] == 0
    assert (out / "pair_init.json").read_text() != before and (out / "pair.yaml").is_file()
    # A folder pair init did not make, or one holding other files, is never replaced.
    (out / "notes.txt").write_text("mine")
    code, _, stderr = init(src, out, src / "gcps.csv", "--force", capsys=capsys)
    assert code == 2 and "holds notes.txt, which `stereo pair init` does not write" in stderr
    assert (out / "notes.txt").read_text() == "mine"
    synth = tmp_path / "synth"
    shutil.copytree(QUICK, synth)
    code, _, stderr = init(src, synth, src / "gcps.csv", "--force", capsys=capsys)
    assert code == 2 and "is not a `stereo pair init` pair folder (no readable pair_init.json)" in stderr
    # The folder holding the inputs is never the output.
    code, _, stderr = init(src, src, src / "gcps.csv", "--force", capsys=capsys)
    assert code == 2 and "is or contains" in stderr and (src / NAMES["left"]).is_file()
    # A bad input after a good folder exists leaves that folder as it was.
    (out / "notes.txt").unlink()
    listing = sorted(p.name for p in out.iterdir())
    (src / "bad.csv").write_text("id,x,y,z,image,u,v\nG01,1,2,3,left,5,5\n")
    code, _, stderr = init(src, out, src / "bad.csv", "--force", capsys=capsys)
    assert code == 2 and "at least 8 distinct GCP ids" in stderr
    assert sorted(p.name for p in out.iterdir()) == listing
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_csv_rows_of_a_third_image_need_third(src, tmp_path, capsys):
    text = (src / "gcps.csv").read_text().splitlines()
    text.append(text[1].replace(",left,", ",third,"))
    (src / "gcps.csv").write_text("\n".join(text) + "\n")
    code, _, stderr = init(src, tmp_path / "pair", src / "gcps.csv", capsys=capsys)
    assert code == 2 and f"{src / 'gcps.csv'}: line 26, column image: 'third' but no --third image was given" in stderr


def test_exif_rotated_jpeg_and_asp_run_end_to_end(tmp_path, truth):
    """A left image stored turned a quarter anticlockwise as a JPEG whose EXIF says 'turn it clockwise' (6), GCPs
    from an ASP file in latitude and longitude and tie points in the displayed image: the folder runs, and its DEM
    scores against quick's truth as the sample pair's own run does (tests/run/test_run.py)."""
    src = tmp_path / "src"
    src.mkdir()
    left = read_image(QUICK / "left.tif")
    stored = write_image(src / "IMG_0001.jpg", np.rot90(left.data, 1), jpeg_quality=95)
    with_orientation(stored, 6)
    shutil.copyfile(QUICK / "right.tif", src / NAMES["right"])
    (src / "points.gcp").write_text(asp_text(truth).replace(NAMES["left"], "IMG_0001.jpg"))
    pair, out = tmp_path / "pair", tmp_path / "out"
    cli = [sys.executable, "-m", "stereo"]
    made = subprocess.run([*cli, "pair", "init", pair, "--left", stored, "--right", src / NAMES["right"], "--gcps",
                           src / "points.gcp", "--gcp-format", "asp", "--crs", f"EPSG:{EPSG}",
                           "--tiepoints", QUICK / "tiepoints.csv"], capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    assert np.abs(read_pair(pair).left.data - left.data).mean() < 2.0  # the displayed image, not the stored one
    ran = subprocess.run([*cli, "run", pair, "--out", out, "--no-report", "--quiet"], capture_output=True, text=True,
                         timeout=300)
    assert ran.returncode == 0, ran.stderr
    scores = score_dem(QUICK, out)
    assert scores["completeness_pct"] >= 85.0
    assert scores["nmad_m"] <= 1.5
    assert abs(scores["bias_m"]) <= 1.5


def test_asp_rows_of_three_images_make_a_triplet_folder(src, tmp_path, truth, capsys):
    """A third image (here the right one under a third name) gets the rows that name it."""
    shutil.copyfile(src / NAMES["right"], src / "IMG_0003.tif")
    (src / "points.gcp").write_text(asp_text(truth, third="IMG_0003.tif"))
    code, _, stderr = init(src, tmp_path / "pair", src / "points.gcp", "--gcp-format", "asp", "--crs", f"EPSG:{EPSG}",
                           "--third", str(src / "IMG_0003.tif"), capsys=capsys)
    assert code == 0, stderr
    got = read_gcp_table(tmp_path / "pair" / "gcps.csv")
    third, right = got.select(got.image == "third"), got.select(got.image == "right")
    assert len(third.ids) == len(right.ids) == np.count_nonzero(truth.image == "right")
    np.testing.assert_array_equal(third.ids, right.ids)
    np.testing.assert_allclose(third.uv, right.uv, atol=UV_TOLERANCE_PX)
    assert os.path.samefile(tmp_path / "pair" / "third.tif", src / "IMG_0003.tif")
