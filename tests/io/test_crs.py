"""The working CRS and the checks of ground control against it (stereo.io.crs, issue 17 item 2).

The CLI cases run ``stereo run`` / ``stereo check-gcps`` in this process on a
copy of ``sample_pairs/quick`` (EPSG:32633) with gcps.csv or pair.yaml
edited; every refusal must come from reading the pair, before any matching,
and leave no output folder.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
import tifffile
from pyproj import Transformer

from stereo.cli.main import main
from stereo.errors import InputError
from stereo.io.crs import check_extent, image_handedness, parse_crs, parse_gcp_crs, working_crs
from stereo.io.geotiff import GeoGrid, read_geo_keys, read_geotiff, write_geotiff
from stereo.io.pairfolder import read_pair
from stereo.synth.scene import SynthSpec, render_pair

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = sorted(p for p in (ROOT / "sample_pairs").iterdir() if (p / "gcps.csv").is_file())
QUICK = ROOT / "sample_pairs" / "quick"
SHARED_DATA = ROOT.parent / "shared" / "data"
REAL = [SHARED_DATA / name for name in ("pleiades_pair", "pleiades_triplet", "mountain_b8")
        if (SHARED_DATA / name / "gcps.csv").is_file()]
UTM_EASTING = (166_000.0, 834_000.0)  # a UTM zone's eastings at the equator
UTM33_TO_LONLAT = Transformer.from_crs("EPSG:32633", "EPSG:4326", always_xy=True)


# ----------------------------------------------------------------- helpers


def copy_quick(tmp_path: Path, name: str = "pair") -> Path:
    folder = tmp_path / name
    shutil.copytree(QUICK, folder)
    return folder


def edit_gcps(folder: Path, edit) -> None:
    """Rewrite gcps.csv with ``edit(row)`` applied to each row (a dict of strings)."""
    path = folder / "gcps.csv"
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        edit(row)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["id", "x", "y", "z", "image", "u", "v"])
        writer.writeheader()
        writer.writerows(rows)


def to_lonlat(row) -> None:
    lon, lat = UTM33_TO_LONLAT.transform(float(row["x"]), float(row["y"]))
    row["x"], row["y"] = f"{lon:.10f}", f"{lat:.10f}"


def to_feet(row) -> None:
    for key in "xyz":
        row[key] = f"{float(row[key]) / 0.3048:.4f}"


def swap_xy(row) -> None:
    row["x"], row["y"] = row["y"], row["x"]


def to_local(row) -> None:
    row["x"] = f"{float(row['x']) - 534000:.4f}"
    row["y"] = f"{float(row['y']) - 4157000:.4f}"


def stereo(capsys, *args) -> tuple[int, str]:
    status = main([str(a) for a in args])
    return status, capsys.readouterr().err


# ----------------------------------------------------------------- the crs key


@pytest.mark.parametrize("text, code", [("EPSG:32633", 32633), ("epsg:32740", 32740), ("EPSG:2154", 2154),
                                        ("EPSG:3031", 3031), ("EPSG:27700", 27700), ("local", None)])
def test_projected_metric_crs_is_accepted(text, code):
    assert parse_crs(text, "pair.yaml: crs") == code


@pytest.mark.parametrize(
    "code, words",
    [
        (6318, ["EPSG:6318 (NAD83(2011))", "geographic", "degrees", "expected a projected CRS in metres"]),
        (4326, ["EPSG:4326 (WGS 84)", "geographic", "degrees"]),
        (5703, ["EPSG:5703 (NAVD88 height)", "vertical"]),
        (2263, [("EPSG:2263 (NAD83 / New York Long Island (ftUS)) has axes in US survey feet; "
                 "expected a projected CRS in metres")]),
        (5972, ["compound", "EPSG:25832"]),
        (4978, ["geocentric"]),
        (32767, ["not in the EPSG database"]),
        (900913, ["cannot be written in a GeoTIFF"]),
    ],
)
def test_crs_that_is_not_projected_in_metres_is_refused_naming_its_kind_and_unit(code, words):
    with pytest.raises(InputError) as info:
        parse_crs(f"EPSG:{code}", "pair.yaml: crs")
    message = str(info.value)
    assert message.startswith(f"pair.yaml: crs: EPSG:{code}") and "\n" not in message
    for word in words:
        assert word in message


@pytest.mark.parametrize("code, words", [(6318, ["geographic", "degrees"]), (5703, ["vertical"]),
                                         (2263, ["US survey feet"])])
def test_run_refuses_a_crs_that_is_not_projected_in_metres(tmp_path, capsys, code, words):
    pair = copy_quick(tmp_path)
    (pair / "pair.yaml").write_text(f'crs: "EPSG:{code}"\ndem_resolution: 2.0\n')
    status, err = stereo(capsys, "run", pair, "--out", tmp_path / "out")
    assert status == 2
    assert "pair.yaml: crs: EPSG:" in err and "expected a projected CRS in metres" in err
    assert all(word in err for word in words)
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------- GCPs against the CRS


@pytest.mark.parametrize(
    "edit, words",
    [
        (to_lonlat, ["gcps.csv: x, y look like longitude/latitude in degrees; the CRS is EPSG:32633 in metres",
                     "gcp_crs"]),
        (to_feet, ["gcps.csv: line 2", "outside the area of use of EPSG:32633", "feet"]),
        (swap_xy, ["gcps.csv: x and y look swapped", "mirror", "expected x = easting, y = northing"]),
        (to_local, ["gcps.csv: line 2", "outside the area of use of EPSG:32633", "local frame"]),
    ],
    ids=["lonlat", "feet", "swapped", "local"],
)
@pytest.mark.parametrize("command", ["run", "check-gcps"])
def test_gcps_that_do_not_fit_the_crs_are_refused_before_matching(tmp_path, capsys, edit, words, command):
    pair = copy_quick(tmp_path)
    edit_gcps(pair, edit)
    out = tmp_path / "out"
    args = ("run", pair, "--out", out) if command == "run" else ("check-gcps", pair)
    status, err = stereo(capsys, *args)
    assert status == 2
    assert err.count("\n") == 1, err
    for word in words:
        assert word in err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pair"]


def test_swapped_axes_are_caught_in_a_local_frame_too(tmp_path):
    pair = copy_quick(tmp_path)
    edit_gcps(pair, lambda row: (to_local(row), swap_xy(row)))
    (pair / "pair.yaml").write_text("dem_resolution: 2.0\n")
    with pytest.raises(InputError, match="x and y look swapped"):
        read_pair(pair)


def test_local_coordinates_in_a_local_frame_pass(tmp_path):
    """What cannot be caught: small numbers are legitimate in a local frame."""
    pair = copy_quick(tmp_path)
    edit_gcps(pair, to_local)
    (pair / "pair.yaml").write_text("crs: local\ndem_resolution: 2.0\n")
    assert read_pair(pair).crs_epsg is None


def test_one_mirrored_image_is_not_swapped_coordinates(tmp_path):
    """A mirrored scan flips one image only; swapped x, y flip every image."""
    pair = copy_quick(tmp_path)
    width = read_pair(pair).right.width

    def mirror_right(row):
        if row["image"] == "right":
            row["u"] = f"{width - 1 - float(row['u']):.6f}"

    edit_gcps(pair, mirror_right)
    assert len(read_pair(pair).gcps) > 0


def test_heights_in_feet_of_high_terrain_are_refused(tmp_path):
    pair = copy_quick(tmp_path)
    edit_gcps(pair, lambda row: row.update(z=f"{float(row['z']) + 12000:.4f}"))
    with pytest.raises(InputError, match=r"gcps\.csv: line 2, column z: .* not a height on Earth"):
        read_pair(pair)


def test_gcps_in_lonlat_with_gcp_crs_give_the_utm_gcps(tmp_path):
    reference = read_pair(QUICK).gcps
    pair = copy_quick(tmp_path)
    edit_gcps(pair, to_lonlat)
    (pair / "pair.yaml").write_text('crs: "EPSG:32633"\ngcp_crs: "EPSG:4326"\ndem_resolution: 2.0\n')
    converted = read_pair(pair)
    assert converted.gcp_crs == "EPSG:4326" and converted.crs_epsg == 32633
    assert "gcp_crs" not in converted.config_overrides
    np.testing.assert_array_equal(converted.gcps.ids, reference.ids)
    np.testing.assert_allclose(converted.gcps.world_xyz, reference.world_xyz, rtol=0, atol=0.01)
    np.testing.assert_array_equal(converted.gcps.uv, reference.uv)


def test_gcp_crs_needs_a_working_crs_and_a_known_crs(tmp_path):
    pair = copy_quick(tmp_path)
    (pair / "pair.yaml").write_text('gcp_crs: "EPSG:4326"\n')
    with pytest.raises(InputError, match=r"pair\.yaml: gcp_crs: EPSG:4326 needs crs"):
        read_pair(pair)
    with pytest.raises(InputError, match=r"gcp_crs: 'EPSG:99999' is not a CRS that PROJ knows"):
        parse_gcp_crs("EPSG:99999")


def test_gcps_outside_gcp_crs_cannot_be_converted(tmp_path):
    pair = copy_quick(tmp_path)
    edit_gcps(pair, lambda row: row.update(x="15.39", y="137.56"))  # a latitude past the pole
    (pair / "pair.yaml").write_text('crs: "EPSG:32633"\ngcp_crs: "EPSG:4326"\n')
    with pytest.raises(InputError, match=r"gcps\.csv: line 2: x, y = \(15\.39, 137\.56\) cannot be converted"):
        read_pair(pair)


@pytest.mark.parametrize("folder", SAMPLES + REAL, ids=lambda p: p.name)
def test_every_sample_and_real_pair_passes(folder):
    pair = read_pair(folder)
    assert len(pair.gcps) >= 16


# ----------------------------------------------------------------- the handedness rule


def _signs(gcps) -> dict[str, float]:
    return {name: image_handedness(gcps.world_xyz[gcps.image == name, :2], gcps.uv[gcps.image == name])
            for name in dict.fromkeys(gcps.image)}


@pytest.mark.parametrize("folder", SAMPLES + REAL, ids=lambda p: p.name)
def test_terrain_seen_from_above_has_a_negative_handedness_in_every_image(folder):
    signs = _signs(read_pair(folder).gcps)
    assert set(signs.values()) == {-1.0}, signs


@pytest.mark.parametrize(
    "spec",
    [SynthSpec(terrain="hills", size=96, views=3, off_nadir=20, roll_diff=90, seed=1),
     SynthSpec(terrain="mountain", size=96, views=3, off_nadir=45, roll_diff=-90, scale=1.5, seed=2),
     SynthSpec(terrain="urban", size=96, views=3, off_nadir=60, roll_diff=45, overlap=0.8, seed=3)],
    ids=["hills-20", "mountain-45", "urban-60"],
)
def test_handedness_rule_holds_on_synthetic_views(spec):
    gcps = render_pair(spec).gcps
    assert set(_signs(gcps).values()) == {-1.0}
    swapped = gcps.world_xyz[:, [1, 0]]
    flipped = {name: image_handedness(swapped[gcps.image == name], gcps.uv[gcps.image == name])
               for name in dict.fromkeys(gcps.image)}
    assert set(flipped.values()) == {1.0}


def test_a_random_layout_is_not_judged():
    rng = np.random.default_rng(0)
    assert image_handedness(rng.uniform(0, 100, (12, 2)), rng.uniform(0, 100, (12, 2))) == 0.0


# ----------------------------------------------------------------- the DEM's extent


def test_dem_extent_outside_the_area_of_use_is_refused():
    check_extent((534000.0, 4157000.0, 536000.0, 4159000.0), 32633, "pair.yaml: crs")
    check_extent((0.0, 0.0, 10.0, 10.0), None, "pair.yaml: crs")  # a local frame: nothing to check
    with pytest.raises(InputError, match=r"pair\.yaml: crs: the DEM spans .* outside the area of use of EPSG:32633"):
        check_extent((534000.0, 4157000.0, 1536000.0, 4159000.0), 32633, "pair.yaml: crs")


def test_pair_checks_the_extent_of_the_dem_points():
    pair = read_pair(QUICK)
    xyz = pair.gcps.world_xyz
    pair.check_dem_extent(xyz)
    with pytest.raises(InputError, match=r"quick/pair\.yaml: crs: the DEM's points span"):
        pair.check_dem_extent(np.vstack([xyz, [[534000.0, 14157000.0, 300.0]]]))


def test_area_of_use_is_a_box_in_the_crs_units():
    crs = working_crs(32633)
    assert crs.name == "WGS 84 / UTM zone 33N"
    x0, y0, x1, y1 = crs.bounds  # the zone's eastings at the equator, northings to 84 N, widened
    assert x0 < UTM_EASTING[0] and x1 > UTM_EASTING[1] and y0 < 0 and 9_300_000 < y1 < 9_500_000


# ----------------------------------------------------------------- the GeoTIFF's CRS


def _geo_keys(path):
    with tifffile.TiffFile(path) as tif:
        tags = {tag.code: tag.value for tag in tif.pages[0].tags.values()}
    return read_geo_keys(tags[34735], tags.get(34737, ""))


def test_geotiff_carries_the_epsg_code_the_citations_and_metres(tmp_path):
    grid = GeoGrid(534000.0, 4158000.0, 2.0, 6, 4, 32633)
    path = write_geotiff(tmp_path / "dem.tif", np.zeros(grid.shape), grid)
    keys = _geo_keys(path)
    assert keys[1024] == 1  # GTModelTypeGeoKey: projected
    assert keys[1025] == 1  # GTRasterTypeGeoKey: PixelIsArea
    assert keys[3072] == 32633  # ProjectedCSTypeGeoKey
    assert keys[1026] == keys[3073] == "WGS 84 / UTM zone 33N"  # GTCitationGeoKey, PCSCitationGeoKey
    assert keys[3076] == 9001  # ProjLinearUnitsGeoKey: metre
    assert read_geotiff(path)[1] == grid


def test_geotiff_without_citations_still_reads(tmp_path):
    """Files of earlier versions carry the code without the citations."""
    keys = (1, 1, 0, 4, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 32633, 3076, 0, 1, 9001)
    path = tmp_path / "old.tif"
    tifffile.imwrite(path, np.zeros((4, 6), np.float32), extratags=[
        (33550, "d", 3, (2.0, 2.0, 0.0), True), (33922, "d", 6, (0, 0, 0, 534000.0, 4158000.0, 0), True),
        (34735, "H", len(keys), keys, True)])
    assert read_geotiff(path)[1] == GeoGrid(534000.0, 4158000.0, 2.0, 6, 4, 32633)


def test_geogrid_refuses_a_crs_in_feet():
    with pytest.raises(InputError, match="GeoGrid: epsg: EPSG:2263 .* US survey feet"):
        GeoGrid(0.0, 10.0, 1.0, 2, 2, 2263)
