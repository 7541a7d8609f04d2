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
from stereo.io.las import SCALE_M, LasWriter, intensity_from_grey, write_las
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


def without_date(raw: bytes) -> bytes:
    """A LAS file's bytes but its creation day and year (header bytes 90-93), which name the day it was written."""
    return raw[:90] + raw[94:]


def append_in_chunks(las, xyz, intensity, extra, sizes):
    edges = np.cumsum([0, *sizes, len(xyz) - sum(sizes)])
    for a, b in zip(edges[:-1], edges[1:]):
        las.append(xyz[a:b], intensity[a:b], {name: col[a:b] for name, col in extra.items()})


@pytest.mark.parametrize("suffix", [".laz", ".las"])
def test_chunks_make_the_file_of_the_whole_cloud(tmp_path, suffix):
    xyz, intensity, extra = utm_cloud(120_000)  # more than a LAZ chunk of 50 000 points
    whole = write_las(tmp_path / f"whole{suffix}", xyz, intensity=intensity, extra=extra, crs_wkt=crs_wkt(32633))
    with LasWriter(tmp_path / f"chunked{suffix}", offsets_from=xyz.min(axis=0)[None], extra_names=("score", "sigma"),
                   crs_wkt=crs_wkt(32633)) as las:
        append_in_chunks(las, xyz, intensity, extra, [1, 0, 49_999, 30_000])
    assert without_date(las.path.read_bytes()) == without_date(whole.read_bytes())
    back = laspy.read(las.path)
    got = np.column_stack([back.x, back.y, back.z])
    assert back.header.point_count == len(back.points) == 120_000
    np.testing.assert_array_equal(back.header.mins, got.min(axis=0))
    np.testing.assert_array_equal(back.header.maxs, got.max(axis=0))
    assert np.abs(back.header.mins - xyz.min(axis=0)).max() <= SCALE_M / 2
    assert back.header.parse_crs() == UTM33
    # The extra dimensions' ranges in their record are the fields' (laspy alone records each chunk's first value).
    ranges = {s.name.decode(): (s.min[0], s.max[0])
              for s in back.header.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs}
    assert ranges == {name: (col.astype(np.float32).min(), col.astype(np.float32).max())
                      for name, col in extra.items()}


def test_chunks_with_offsets_from_control_points(tmp_path):
    """Offsets fixed before the first chunk from points near the cloud (here the corners of the GCPs' extent,
    widened): the same points to the millimetre, the header's bounds and counts those of the points written."""
    xyz, intensity, extra = utm_cloud(5000, seed=2)
    corners = np.array([[359650.4, 7651420.7, 2150.2], [360300.0, 7652050.0, 2500.0]])
    with LasWriter(tmp_path / "p.laz", offsets_from=corners, extra_names=extra, crs_wkt=None) as las:
        append_in_chunks(las, xyz, intensity, extra, [2000, 1])
    np.testing.assert_array_equal(las.offsets, [359650.0, 7651420.0, 2150.0])
    back = laspy.read(las.path)
    got = np.column_stack([back.x, back.y, back.z])
    assert np.abs(got - xyz).max() <= SCALE_M / 2 + 1e-9
    np.testing.assert_array_equal(back.header.offsets, [359650.0, 7651420.0, 2150.0])
    np.testing.assert_array_equal([back.header.mins, back.header.maxs], [got.min(axis=0), got.max(axis=0)])
    assert back.header.point_count == 5000 and back.header.parse_crs() is None
    np.testing.assert_array_equal(back.intensity, intensity)
    assert list(back.point_format.extra_dimension_names) == ["score", "sigma"]
    for name, col in extra.items():
        np.testing.assert_array_equal(back[name], col.astype(np.float32))


def test_no_chunk_and_one_point(tmp_path):
    with LasWriter(tmp_path / "none.laz", offsets_from=np.empty((0, 3)), extra_names=("score",),
                   crs_wkt=crs_wkt(32633)):
        pass
    empty = write_las(tmp_path / "empty.laz", np.empty((0, 3)), intensity=np.empty(0, np.uint16),
                      extra={"score": np.empty(0)}, crs_wkt=crs_wkt(32633))
    assert without_date((tmp_path / "none.laz").read_bytes()) == without_date(empty.read_bytes())
    none = laspy.read(tmp_path / "none.laz")
    assert none.header.point_count == 0 and none.header.parse_crs() == UTM33
    xyz, intensity, extra = utm_cloud(1, seed=5)
    with LasWriter(tmp_path / "one.laz", offsets_from=xyz - 100.0, extra_names=extra, crs_wkt=None) as las:
        las.append(xyz, intensity, extra)
    one = laspy.read(las.path)
    assert one.header.point_count == 1
    np.testing.assert_allclose(one.header.mins, xyz[0], rtol=0, atol=SCALE_M / 2)
    np.testing.assert_array_equal(one.header.mins, one.header.maxs)


@pytest.mark.parametrize(
    "extra, message",
    [
        ({"score": np.zeros(5)}, "the chunk lacks the field 'sigma'"),
        ({"score": np.zeros(5), "sigma": np.zeros(5), "views": np.zeros(5)}, "the chunk has the field 'views'"),
    ],
)
def test_a_chunk_of_other_fields_is_refused_and_leaves_no_file(tmp_path, extra, message):
    xyz, intensity, good = utm_cloud(5)
    with pytest.raises(InputError, match=message) as raised:
        with LasWriter(tmp_path / "p.laz", offsets_from=xyz, extra_names=("score", "sigma"), crs_wkt=None) as las:
            las.append(xyz, intensity, good)
            las.append(xyz, intensity, extra)
    assert "p.laz" in str(raised.value)
    assert list(tmp_path.iterdir()) == []


def test_a_chunk_beyond_the_int32_range_of_the_offsets_is_refused(tmp_path):
    xyz, intensity, extra = utm_cloud(5)
    with pytest.raises(InputError, match=r"p\.laz: a point lies 765\d{4} m from the file's offset along y, more than "
                                         r"a LAS file at 0\.001 m holds \(2147484 m\)"):
        with LasWriter(tmp_path / "p.laz", offsets_from=np.zeros((1, 3)), extra_names=extra, crs_wkt=None) as las:
            las.append(xyz - xyz.min(axis=0), intensity, extra)  # a local frame near the offsets: fits
            las.append(xyz, intensity, extra)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="offsets_from: expected an"):
        LasWriter(tmp_path / "p.laz", offsets_from=np.zeros(3), extra_names=(), crs_wkt=None)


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
