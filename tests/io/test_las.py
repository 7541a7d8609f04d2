"""LAS/LAZ point clouds (stereo.io.las), the grey values they carry, the
coloured PLY, and points.laz of a `stereo run`."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import laspy
import numpy as np
import pyproj
import pytest

from stereo.cli.main import main
from stereo.errors import InputError, InputFileError
from stereo.io.crs import crs_wkt
from stereo.io.images import Image
from stereo.io.las import SCALE_M, intensity_from_grey, write_las
from stereo.io.ply import read_ply, write_ply
from stereo.run import point_intensity

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"
UTM33 = pyproj.CRS.from_epsg(32633)


def utm_cloud(n=2000, seed=0):
    """Points with UTM-sized coordinates (zone 33N), intensities and extra fields."""
    rng = np.random.default_rng(seed)
    xyz = np.column_stack([
        rng.uniform(359700.0, 360200.0, n), rng.uniform(7651500.0, 7652000.0, n), rng.uniform(2200.0, 2400.0, n),
    ])
    intensity = rng.integers(0, 65536, n).astype(np.uint16)
    extra = {"score": rng.uniform(0.6, 1.0, n), "sigma": rng.uniform(0.0, 0.05, n)}
    return xyz, intensity, extra


@pytest.mark.parametrize("suffix", [".laz", ".las"])
def test_round_trip_keeps_utm_coordinates_crs_intensity_and_extras(tmp_path, suffix):
    xyz, intensity, extra = utm_cloud()
    path = write_las(tmp_path / f"points{suffix}", xyz, intensity=intensity, extra=extra, crs_wkt=crs_wkt(32633))
    las = laspy.read(path)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
    assert las.header.are_points_compressed == (suffix == ".laz")
    np.testing.assert_array_equal(las.header.offsets, np.floor(xyz.min(axis=0)))
    np.testing.assert_array_equal(las.header.scales, [SCALE_M] * 3)
    got = np.column_stack([las.x, las.y, las.z])
    assert np.abs(got - xyz).max() <= 0.001  # millimetres, on northings where float32 is off by decimetres
    assert las.header.parse_crs() == UTM33
    np.testing.assert_array_equal(las.intensity, intensity)
    assert list(las.point_format.extra_dimension_names) == ["score", "sigma"]
    for name, values in extra.items():
        assert las[name].dtype == np.float32
        np.testing.assert_array_equal(las[name], values.astype(np.float32))
    assert np.all(las.return_number == 1) and np.all(las.number_of_returns == 1)


def test_local_frame_has_no_crs_and_empty_cloud(tmp_path):
    xyz, intensity, extra = utm_cloud(50)
    las = laspy.read(write_las(tmp_path / "local.laz", xyz - xyz.min(axis=0), intensity=intensity, extra=extra,
                               crs_wkt=None))
    assert las.header.parse_crs() is None and len(las.points) == 50
    empty = laspy.read(write_las(tmp_path / "empty.laz", np.empty((0, 3)), intensity=np.empty(0, np.uint16),
                                 extra={"score": np.empty(0)}, crs_wkt=crs_wkt(32633)))
    assert len(empty.points) == 0 and empty.header.parse_crs() == UTM33


def test_intensity_from_grey():
    np.testing.assert_array_equal(intensity_from_grey([0, 1, 127.6, 255, np.nan], 8), [0, 256, 128 * 256, 65280, 0])
    np.testing.assert_array_equal(intensity_from_grey([0, 1000, 65535, 70000], 16), [0, 1000, 65535, 65535])
    with pytest.raises(InputError, match="bits must be 8 or 16"):
        intensity_from_grey([1], 12)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"xyz": np.zeros((5, 2))}, r"xyz: expected an \(N, 3\) array"),
        ({"xyz": np.full((5, 3), np.nan)}, "expected finite coordinates"),
        ({"intensity": np.zeros(5, np.float32)}, r"intensity: expected a \(5,\) uint16 array"),
        ({"extra": {"intensity": np.zeros(5)}}, "not a usable property name"),
        ({"extra": {"bad name": np.zeros(5)}}, "not a usable property name"),
        ({"extra": {"score": np.zeros(4)}}, r"score: expected shape \(5,\)"),
        ({"crs_wkt": "not a CRS"}, "crs_wkt is not a WKT"),
        ({"xyz": np.array([[0.0, 0, 0], [3e6, 0, 0]] + [[0.0, 0, 0]] * 3)}, "more than a LAS file"),
    ],
)
def test_write_rejects(tmp_path, change, message):
    args = {"xyz": np.zeros((5, 3)), "intensity": np.zeros(5, np.uint16), "extra": {"score": np.zeros(5)},
            "crs_wkt": None, **change}
    with pytest.raises(InputError, match=message):
        write_las(tmp_path / "p.laz", args.pop("xyz"), **args)


def test_unwritable_path_names_the_file(tmp_path):
    path = tmp_path / "missing" / "points.laz"
    with pytest.raises(InputFileError, match=r"missing[/\\]points\.laz: cannot write LAS"):
        write_las(path, np.zeros((3, 3)), intensity=np.zeros(3, np.uint16), extra={}, crs_wkt=None)


def test_grey_at_takes_the_nearest_pixel():
    image = Image(data=np.arange(12, dtype=np.float32).reshape(3, 4), bits=8)
    uv = np.array([[0.0, 0.0], [2.4, 1.6], [3.49, 2.49], [-0.6, 0.0], [np.nan, np.nan], [0.0, 3.0]])
    np.testing.assert_array_equal(image.grey_at(uv), [0.0, 10.0, 11.0, np.nan, np.nan, np.nan])


def test_point_intensity_takes_the_first_view_that_sees_the_point():
    left = Image(data=np.full((4, 4), 10.0, np.float32), bits=8)
    right = Image(data=np.full((4, 4), 20.0, np.float32), bits=8)
    third = Image(data=np.full((4, 4), 3000.0, np.float32), bits=16)
    nan = [np.nan, np.nan]
    uv = (np.array([[1.0, 1.0], nan, nan, [2.0, 2.0]]), np.array([[1.0, 1.0], [1.0, 2.0], nan, [0.0, 0.0]]),
          np.array([nan, [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]))
    matches = SimpleNamespace(uv=uv, seen=np.array([np.all(np.isfinite(a), axis=1) for a in uv]))
    pair = SimpleNamespace(images=(left, right, third))
    kept = np.array([True, True, True, False])
    np.testing.assert_array_equal(point_intensity(pair, matches, kept), [10 * 256, 20 * 256, 3000])


def test_coloured_ply_reads_with_plyfile(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    xyz, intensity, extra = utm_cloud(300)
    grey = (intensity >> 8).astype(np.uint8)
    path = write_ply(tmp_path / "points.ply", xyz, rgb=np.column_stack([grey, grey, grey]), **extra)
    vertex = plyfile.PlyData.read(str(path))["vertex"]
    names = [p.name for p in vertex.properties]
    assert names == ["x", "y", "z", "score", "sigma", "red", "green", "blue"]
    assert [vertex[n].dtype for n in ("x", "score", "red")] == [np.float64, np.float32, np.uint8]
    np.testing.assert_array_equal(np.column_stack([vertex["x"], vertex["y"], vertex["z"]]), xyz)
    for name in ("red", "green", "blue"):
        np.testing.assert_array_equal(vertex[name], grey)
    back = read_ply(path)  # the package's own reader takes the uchar properties too
    assert list(back) == names and back["red"].dtype == np.uint8
    with pytest.raises(InputError, match=r"rgb: expected a \(300, 3\) uint8 array"):
        write_ply(tmp_path / "bad.ply", xyz, rgb=np.zeros((300, 3)))
    with pytest.raises(InputError, match="not a usable property name"):
        write_ply(tmp_path / "bad.ply", xyz, red=np.zeros(300))


@pytest.fixture(scope="module")
def quick_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("las") / "quick"
    assert main(["run", str(QUICK), "--out", str(out), "--no-report"]) == 0
    return out


def test_run_writes_points_laz_with_the_crs(quick_out):
    las = laspy.read(quick_out / "points.laz")
    ply = read_ply(quick_out / "points.ply")
    assert las.header.parse_crs() == UTM33  # sample_pairs/quick/pair.yaml: EPSG:32633
    assert las.header.are_points_compressed and len(las.points) == len(ply["x"]) > 1000
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]),
                               np.column_stack([ply["x"], ply["y"], ply["z"]]), rtol=0, atol=0.001)
    for name in ("score", "sigma"):
        np.testing.assert_array_equal(las[name], ply[name])
    assert list(ply)[:4] == ["x", "y", "z", "score"]
    np.testing.assert_array_equal(las.intensity >> 8, ply["red"])
    assert np.array_equal(ply["red"], ply["green"]) and np.array_equal(ply["red"], ply["blue"])
    assert np.all(las.intensity % 256 == 0) and np.unique(las.intensity).size > 10  # 8-bit grey, scaled by 256


def test_run_output_with_points_laz_is_replaced_by_force(quick_out):
    assert main(["run", str(QUICK), "--out", str(quick_out), "--no-report", "--force", "--quiet"]) == 0
    assert (quick_out / "points.laz").is_file()
