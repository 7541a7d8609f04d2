"""GeoTIFF tags, grid geometry and CRS strings (stereo.io.geotiff)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import tifffile

from stereo.errors import InputError, InputFileError
from stereo.io.geotiff import (GeoGrid, GeoTiffBlockWriter, geo_keys, overview_levels, parse_crs, read_geo_keys,
                               read_geotiff, write_geotiff)

GRID = GeoGrid(x_min=359746.0, y_max=7651923.0, resolution=0.5, width=37, height=23, epsg=32740)


def tags_of(path):
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        return {tag.code: tag.value for tag in page.tags.values()}, page.compression, page.is_tiled


def dem(grid=GRID, seed=0):
    rng = np.random.default_rng(seed)
    a = (2300 + 50 * rng.random(grid.shape)).astype(np.float32)
    a[3, 4] = np.nan
    return a


def test_written_tags_are_exactly_the_geotiff_ones(tmp_path):
    path = write_geotiff(tmp_path / "dem.tif", dem(), GRID)
    tags, compression, tiled = tags_of(path)
    assert tags[33550] == (0.5, 0.5, 0.0)
    assert tags[33922] == (0.0, 0.0, 0.0, 359746.0, 7651923.0, 0.0)
    name = "WGS 84 / UTM zone 40S|"
    assert tags[34735] == (1, 1, 0, 6, 1024, 0, 1, 1, 1025, 0, 1, 1, 1026, 34737, len(name), 0,
                           3072, 0, 1, 32740, 3073, 34737, len(name), len(name), 3076, 0, 1, 9001)
    assert tags[34737] == name + name
    assert tags[42113] == "nan"
    assert tags[258] == 32 and tags[339] == 3  # float32 samples
    assert compression == tifffile.COMPRESSION.ADOBE_DEFLATE and tiled


def test_local_crs_is_a_user_defined_model_with_citation_and_metres(tmp_path):
    grid = GeoGrid(0.0, 100.0, 2.0, 10, 5, None)
    path = write_geotiff(tmp_path / "local.tif", np.zeros(grid.shape), grid)
    tags, _, _ = tags_of(path)
    citation = "local metric frame|"
    assert tags[34735] == (1, 1, 0, 4, 1024, 0, 1, 32767, 1025, 0, 1, 1, 1026, 34737, len(citation), 0,
                           3076, 0, 1, 9001)
    assert tags[34737] == citation
    assert 3072 not in read_geo_keys(tags[34735], tags[34737])
    _, back = read_geotiff(path)
    assert back == grid


@pytest.mark.parametrize("epsg", [None, 32631, 2154])
def test_geo_key_directory_layout(epsg):
    values, ascii_params = geo_keys(epsg)
    header, entries = values[:4], np.reshape(values[4:], (-1, 4))
    assert header == (1, 1, 0, len(entries))
    assert list(entries[:, 0]) == sorted(entries[:, 0])
    keys = read_geo_keys(values, ascii_params)
    assert keys[1025] == 1 and keys[3076] == 9001
    assert keys.get(3072) == epsg


def test_round_trip_float_dem_with_nan(tmp_path):
    a = dem()
    path = write_geotiff(tmp_path / "dem.tif", a, GRID)
    back, grid = read_geotiff(path)
    assert grid == GRID
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, a)  # NaN positions equal too


@pytest.mark.parametrize("compression", ["lzw", None])
def test_round_trip_other_compressions(tmp_path, compression):
    a = dem(seed=1)
    back, grid = read_geotiff(write_geotiff(tmp_path / "d.tif", a, GRID, compression=compression))
    np.testing.assert_array_equal(back, a)
    assert grid == GRID


@pytest.mark.parametrize(
    "values, stored",
    [
        (np.arange(23 * 37, dtype=np.uint8), np.uint8),
        (np.arange(23 * 37, dtype=np.uint16), np.uint16),
        (np.arange(23 * 37, dtype=np.int32) - 400, np.int32),
        (np.arange(23 * 37, dtype=np.int64), np.int32),
        (np.arange(23 * 37) % 2 == 0, np.uint8),
        (np.linspace(0, 1, 23 * 37), np.float32),
    ],
)
def test_layer_dtypes(tmp_path, values, stored):
    path = write_geotiff(tmp_path / "layer.tif", values.reshape(GRID.shape), GRID)
    back, _ = read_geotiff(path)
    assert back.dtype == stored
    np.testing.assert_allclose(back, values.reshape(GRID.shape).astype(float), rtol=1e-7)
    tags, _, _ = tags_of(path)
    assert (42113 in tags) == (stored == np.float32)  # NaN nodata cannot mark an integer layer


def test_integer_nodata_and_float_nodata_value(tmp_path):
    count = np.zeros(GRID.shape, dtype=np.uint8)
    tags, _, _ = tags_of(write_geotiff(tmp_path / "c.tif", count, GRID, nodata=255))
    assert tags[42113] == "255"
    a = dem()
    a[0, 0] = -9999.0
    back, _ = read_geotiff(write_geotiff(tmp_path / "n.tif", a, GRID, nodata=-9999.0))
    assert np.isnan(back[0, 0]) and np.isnan(back[3, 4]) and np.isfinite(back[1, 1])
    with pytest.raises(InputError, match="nodata 300"):
        write_geotiff(tmp_path / "bad.tif", count, GRID, nodata=300)


def test_write_rejects_shape_mismatch_and_bad_dtype(tmp_path):
    with pytest.raises(InputError, match=r"does not match the grid"):
        write_geotiff(tmp_path / "x.tif", np.zeros((5, 5)), GRID)
    with pytest.raises(InputError, match="complex"):
        write_geotiff(tmp_path / "x.tif", np.zeros(GRID.shape, dtype=complex), GRID)


def write_raw(path, shape, extratags):
    tifffile.imwrite(path, np.ones(shape, dtype=np.float32), metadata=None, extratags=extratags)
    return path


def test_pixel_is_point_is_shifted_half_a_cell(tmp_path):
    keys = (1, 1, 0, 2, 1024, 0, 1, 1, 1025, 0, 1, 2)
    path = write_raw(tmp_path / "point.tif", (4, 6), [
        (33550, "d", 3, (2.0, 2.0, 0.0), True),
        (33922, "d", 6, (0.0, 0.0, 0.0, 1000.0, 5000.0, 0.0), True),
        (34735, "H", len(keys), keys, True),
    ])
    _, grid = read_geotiff(path)
    # The tiepoint names the centre of cell (0, 0): the corner is half a cell west and north.
    assert (grid.x_min, grid.y_max, grid.resolution) == (999.0, 5001.0, 2.0)
    x, y = grid.colrow_to_xy(0, 0)
    assert (float(x), float(y)) == (1000.0, 5000.0)


def test_tiepoint_at_another_raster_point_and_model_transformation(tmp_path):
    path = write_raw(tmp_path / "tie.tif", (4, 6), [
        (33550, "d", 3, (2.0, 2.0, 0.0), True),
        (33922, "d", 6, (3.0, 1.0, 0.0, 1006.0, 4998.0, 0.0), True),
    ])
    _, grid = read_geotiff(path)
    assert (grid.x_min, grid.y_max, grid.epsg) == (1000.0, 5000.0, None)
    matrix = (2.0, 0, 0, 1000.0, 0, -2.0, 0, 5000.0, 0, 0, 0, 0, 0, 0, 0, 1)
    path = write_raw(tmp_path / "mt.tif", (4, 6), [(34264, "d", 16, matrix, True)])
    _, grid = read_geotiff(path)
    assert (grid.x_min, grid.y_max, grid.resolution) == (1000.0, 5000.0, 2.0)


@pytest.mark.parametrize(
    "extratags, message",
    [
        ([], "not a georeferenced GeoTIFF"),
        ([(33550, "d", 3, (2.0, 1.0, 0.0), True), (33922, "d", 6, (0, 0, 0, 0, 0, 0), True)], "not square"),
        ([(33550, "d", 3, (1.0, 1.0, 0.0), True), (33922, "d", 6, (0, 0, 0, 5, 45, 0), True),
          (34735, "H", 8, (1, 1, 0, 1, 1024, 0, 1, 2), True)], "geographic"),
        ([(34264, "d", 16, (1.0, 0.2, 0, 0, 0.2, -1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1), True)], "rotated"),
    ],
)
def test_read_rejects_bad_georeferencing(tmp_path, extratags, message):
    path = write_raw(tmp_path / "bad.tif", (4, 6), extratags)
    with pytest.raises(InputFileError, match=message) as err:
        read_geotiff(path)
    assert "bad.tif" in str(err.value)


def test_single_row_grid_and_multiband_refusal(tmp_path):
    row = GeoGrid(0.0, 1.0, 1.0, 5, 1)
    back, grid = read_geotiff(write_geotiff(tmp_path / "row.tif", np.arange(5.0)[None], row))
    assert back.shape == (1, 5) and grid == row
    tags = [(33550, "d", 3, (1.0, 1.0, 0.0), True), (33922, "d", 6, (0, 0, 0, 0, 4, 0), True)]
    tifffile.imwrite(tmp_path / "rgb.tif", np.zeros((4, 6, 3), np.uint8), photometric="rgb", extratags=tags)
    with pytest.raises(InputFileError, match="rgb.tif: expected a single-band raster"):
        read_geotiff(tmp_path / "rgb.tif")


def test_read_rejects_missing_and_non_tiff(tmp_path):
    with pytest.raises(InputFileError, match="missing.tif: GeoTIFF not found"):
        read_geotiff(tmp_path / "missing.tif")
    (tmp_path / "junk.tif").write_bytes(b"not a tiff at all")
    with pytest.raises(InputFileError, match="junk.tif: not a readable TIFF"):
        read_geotiff(tmp_path / "junk.tif")


def test_cell_centres_and_xy_to_colrow_agree():
    X, Y = GRID.cell_centres()
    assert X.shape == Y.shape == GRID.shape
    assert X[0, 0] == GRID.x_min + 0.25 and Y[0, 0] == GRID.y_max - 0.25
    assert X[0, -1] == GRID.x_max - 0.25 and Y[-1, 0] == GRID.y_min + 0.25
    col, row = GRID.xy_to_colrow(X, Y)
    rows, cols = np.indices(GRID.shape)
    np.testing.assert_allclose(col, cols, atol=1e-9)
    np.testing.assert_allclose(row, rows, atol=1e-9)
    # Corners are half a cell outside the centres; the round trip is exact for fractions too.
    np.testing.assert_allclose(GRID.xy_to_colrow(GRID.x_min, GRID.y_max), (-0.5, -0.5))
    rng = np.random.default_rng(2)
    c, r = rng.uniform(-1, 40, 50), rng.uniform(-1, 25, 50)
    np.testing.assert_allclose(GRID.xy_to_colrow(*GRID.colrow_to_xy(c, r)), (c, r), atol=1e-9)
    t = GRID.transform
    assert t == (GRID.x_min, 0.5, 0.0, GRID.y_max, 0.0, -0.5)


def test_from_bounds_covers_the_box():
    grid = GeoGrid.from_bounds(100.0, 200.0, 110.0, 205.2, 0.5, epsg=32631)
    assert (grid.width, grid.height, grid.x_min, grid.y_max) == (20, 11, 100.0, 205.2)
    assert grid.y_min <= 200.0 and grid.x_max == 110.0
    with pytest.raises(InputError, match="x_max > x_min"):
        GeoGrid.from_bounds(1.0, 0.0, 1.0, 1.0, 0.5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(resolution=0.0), "resolution must be > 0"),
        (dict(resolution=math.nan), "resolution must be a finite number"),
        (dict(width=0), "width must be a positive integer"),
        (dict(height=2.5), "height must be a positive integer"),
        (dict(epsg=4326), "geographic"),
    ],
)
def test_geogrid_validation(kwargs, message):
    base = dict(x_min=0.0, y_max=10.0, resolution=1.0, width=4, height=3, epsg=None)
    with pytest.raises(InputError, match=message):
        GeoGrid(**{**base, **kwargs})


@pytest.mark.parametrize(
    "text, expected",
    [("EPSG:32740", 32740), ("epsg:32631", 32631), (" EPSG : 2154 ", 2154), ("EPSG:27700", 27700),
     ("local", None), ("LOCAL", None), (None, None)],
)
def test_parse_crs_accepts(text, expected):
    assert parse_crs(text) == expected


@pytest.mark.parametrize(
    "text, message",
    [
        ("WGS84", r"crs: expected 'EPSG:<code>'.* or 'local', got 'WGS84'"),
        ("epsg:4326", r"EPSG:4326 \(WGS 84\) is a geographic CRS with axes in degrees"),
        ("EPSG:4978", "is a geocentric CRS"),
        ("EPSG:32767", "is not in the EPSG database"),
        ("EPSG:900913", "cannot be written in a GeoTIFF"),
        (32740, "got 32740"),
        ("EPSG:", "got 'EPSG:'"),
    ],
)
def test_parse_crs_rejects(text, message):
    with pytest.raises(InputError, match=message):
        parse_crs(text)


@pytest.mark.parametrize(
    "folder, grid",
    [
        ("pleiades_pair", GeoGrid(359746.0, 7651923.0, 0.5, 721, 739, 32740)),
        ("pleiades_triplet", GeoGrid(698053.031, 4792984.069, 0.5, 865, 855, 32631)),
    ],
)
def test_shared_reference_dsm(shared_data, folder, grid):
    dsm, got = read_geotiff(shared_data / folder / "truth" / "ref_dsm.tif")
    assert got == grid
    assert dsm.shape == grid.shape and dsm.dtype == np.float32
    assert 0.05 < np.isnan(dsm).mean() < 0.6
    # The GCPs were taken at cell centres of this DSM: they land on whole cells with its heights.
    gcps = np.genfromtxt(shared_data / folder / "gcps.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    col, row = got.xy_to_colrow(gcps["x"], gcps["y"])
    np.testing.assert_allclose(col, np.round(col), atol=1e-6)
    np.testing.assert_allclose(row, np.round(row), atol=1e-6)
    heights = dsm[np.round(row).astype(int), np.round(col).astype(int)]
    np.testing.assert_allclose(heights, gcps["z"], atol=1e-3)


def test_gdal_reads_the_band_description_unit_nodata_crs_and_overviews(tmp_path):
    """What a GIS user sees, through GDAL (rasterio), where it is installed."""
    rasterio = pytest.importorskip("rasterio")
    grid = GeoGrid(500000.0, 4200000.0, 2.0, 600, 530, 32633)
    a = np.arange(grid.height * grid.width, dtype=np.float32).reshape(grid.shape) / 100
    a[:40, :60] = np.nan
    path = write_geotiff(tmp_path / "dem.tif", a, grid, description="elevation", unit="metre")
    counts = write_geotiff(tmp_path / "count.tif", np.full(grid.shape, -1, np.int32), grid, -1)
    numeric = write_geotiff(tmp_path / "n.tif", a, grid, nodata=-9999.0)
    with rasterio.open(path) as ds:
        assert ds.descriptions == ("elevation",) and ds.units == ("metre",)
        assert ds.crs.to_epsg() == 32633 and np.isnan(ds.nodata)
        assert ds.transform.c == 500000.0 and ds.transform.f == 4200000.0 and ds.transform.a == 2.0
        assert ds.overviews(1) == [2, 4] and ds.block_shapes == [(256, 256)]
        assert "TIFFTAG_RESOLUTIONUNIT" not in ds.tags() and "TIFFTAG_XRESOLUTION" not in ds.tags()
        np.testing.assert_array_equal(ds.read(1), a)
        # GDAL reads the first overview as the 2 x 2 block means of the valid cells.
        half = ds.read(1, out_shape=(265, 300))
        blocks = a.reshape(265, 2, 300, 2).transpose(0, 2, 1, 3).reshape(265, 300, 4)
        np.testing.assert_allclose(half[20:], blocks[20:].mean(axis=2), rtol=1e-6)
        assert np.isnan(half[:20, :30]).all()
    with rasterio.open(counts) as ds:
        assert ds.nodata == -1 and ds.descriptions == (None,) and ds.overviews(1) == [2, 4]
    with rasterio.open(numeric) as ds:
        assert ds.nodata == -9999.0
        assert np.count_nonzero(ds.read(1) == -9999.0) == 40 * 60
        assert np.count_nonzero(ds.read(1, out_shape=(265, 300)) == -9999.0) == 20 * 30

def test_cloud_optimized_layout(tmp_path):
    """Tiled, overviews as reduced-resolution IFDs after the full one, every
    IFD before the tiles, the smallest level's tiles first (the layout GDAL's
    COG driver writes and its validator checks), and no resolution tags."""
    grid = GeoGrid(500000.0, 4200000.0, 2.0, 613, 565, 32633)
    cols, rows = np.meshgrid(np.arange(grid.width), np.arange(grid.height))
    a = (2000 + 0.1 * cols - 0.2 * rows).astype(np.float32)  # a plane
    a[:100, :50] = np.nan
    path = write_geotiff(tmp_path / "dem.tif", a, grid, description="elevation", unit="metre")
    with tifffile.TiffFile(path) as tif:
        pages = list(tif.pages)
        assert [p.shape for p in pages] == [(565, 613), (283, 307), (142, 154)]
        assert [p.subfiletype for p in pages] == [0, 1, 1] and all(p.is_tiled for p in pages)
        assert all(p.tilewidth == p.tilelength == 256 for p in pages)
        ifds = [p.offset for p in pages]
        first_data = [min(p.dataoffsets) for p in pages]
        assert ifds[0] == 8 and ifds == sorted(ifds) and max(ifds) < min(first_data)
        assert first_data == sorted(first_data, reverse=True)  # smallest level first, full resolution last
        for p in pages:
            assert not {282, 283, 296} & set(p.tags.keys())
        assert {33550, 33922, 34735, 42112, 42113} <= set(pages[0].tags.keys())
        assert set(pages[1].tags.keys()) & {33550, 33922, 34735, 42112} == set()
        assert pages[1].tags[42113].value == "nan"
        np.testing.assert_array_equal(pages[0].asarray(), a)
        half = pages[1].asarray()
    # The overview's cell (i, j) covers 613 / 307 x 565 / 283 full cells (the georeferencing a reader gives
    # it): the area mean of a plane is the plane at its centre, in full-resolution cells.
    j, i = np.meshgrid(np.arange(307), np.arange(283))
    centre_col, centre_row = (j + 0.5) * 613 / 307 - 0.5, (i + 0.5) * 565 / 283 - 0.5
    np.testing.assert_allclose(half[51:, 26:], (2000 + 0.1 * centre_col - 0.2 * centre_row)[51:, 26:], atol=2e-3)
    assert np.isnan(half[:49, :24]).all()
    back, got = read_geotiff(path)
    assert got == grid and np.array_equal(back, a, equal_nan=True)


def test_numeric_nodata_stays_out_of_the_overviews(tmp_path):
    grid = GeoGrid(0.0, 1000.0, 1.0, 520, 300, None)
    a = np.full(grid.shape, 10.0, np.float32)
    a[:, :260] = np.nan
    path = write_geotiff(tmp_path / "n.tif", a, grid, nodata=-9999.0)
    with tifffile.TiffFile(path) as tif:
        full, half = tif.pages[0].asarray(), tif.pages[1].asarray()
    assert np.count_nonzero(full == -9999.0) == 300 * 260 and np.all(full[:, 260:] == 10.0)
    assert set(np.unique(half)) == {-9999.0, 10.0}
    back, _ = read_geotiff(path)
    assert np.array_equal(back, a, equal_nan=True)


def test_small_grid_has_no_overview(tmp_path):
    path = write_geotiff(tmp_path / "d.tif", dem(), GRID)
    with tifffile.TiffFile(path) as tif:
        assert len(tif.pages) == 1 and tif.pages[0].is_tiled


@pytest.mark.parametrize("shape, dtype, nodata", [((565, 613), np.float32, math.nan), ((700, 530), np.float32, -9999.0),
                                                   ((565, 613), np.int32, -1), ((300, 1100), np.uint8, 255),
                                                   ((90, 70), np.float32, math.nan)])
def test_block_writer_writes_write_geotiffs_file_from_blocks_in_any_order(tmp_path, shape, dtype, nodata):
    """Blocks that straddle tiles, in a shuffled order: the file (tags, tiles,
    overviews, layout) is write_geotiff's of the whole array, to the byte,
    and the writer's spool folder is gone."""
    rng = np.random.default_rng(7)
    grid = GeoGrid(500000.0, 4200000.0, 2.0, shape[1], shape[0], 32633)
    a = (rng.normal(size=shape) * 50 + 100).astype(dtype)
    if dtype == np.float32:
        a[rng.random(shape) < 0.2] = np.nan
        a[:120, :150] = np.nan  # a whole overview tile of no data
    whole = write_geotiff(tmp_path / "whole.tif", a, grid, nodata, description="d", unit="metre")
    origins = [(r, c) for r in range(0, shape[0], 97) for c in range(0, shape[1], 131)]
    rng.shuffle(origins)
    with GeoTiffBlockWriter(tmp_path / "blocks.tif", grid, dtype, nodata, description="d", unit="metre") as out:
        for r, c in origins:
            out.write(r, c, a[r: r + 97, c: c + 131])
    assert (tmp_path / "blocks.tif").read_bytes() == whole.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocks.tif", "whole.tif"]


def test_block_writer_refuses_blocks_off_the_grid_and_missing_cells_and_leaves_nothing(tmp_path):
    grid = GeoGrid(0.0, 100.0, 1.0, 300, 280, None)
    with pytest.raises(InputError, match=r"a block of shape \(10, 10\) at row 275, column 0 does not lie in the grid"):
        with GeoTiffBlockWriter(tmp_path / "a.tif", grid) as out:
            out.write(275, 0, np.zeros((10, 10)))
    with pytest.raises(InputError, match="the blocks written hold 83700 cells, the grid 84000; write every cell once"):
        with GeoTiffBlockWriter(tmp_path / "a.tif", grid) as out:
            out.write(0, 0, np.zeros((279, 300)))
    with pytest.raises(InputError, match="expected one of"):
        GeoTiffBlockWriter(tmp_path / "a.tif", grid, np.float64)
    with pytest.raises(InputFileError, match="no_such_folder/a.tif: cannot write GeoTIFF"):
        GeoTiffBlockWriter(tmp_path / "no_such_folder" / "a.tif", grid)
    assert list(tmp_path.iterdir()) == []


def test_overviews_of_odd_sides_are_the_area_means_a_reader_georeferences():
    """An odd side of 2 k + 1 cells halves to k + 1 cells, each 2 (2 k + 1) / (2 k + 2)
    cells wide: a ramp's overview is the ramp at those cells' centres (to the
    1e-3 cells by which the area mean of a staircase differs from it), and
    constant blocks with holes keep their value."""
    cols = np.arange(613, dtype=np.float32)
    ramp = np.tile(cols, (5, 1))
    half = overview_levels(np.tile(ramp, (60, 1)))[1]
    centre = (np.arange(307) + 0.5) * 613 / 307 - 0.5
    np.testing.assert_allclose(half[0], centre, atol=2e-3)
    holes = np.full((301, 513), 7.0, np.float32)
    holes[::3, ::2] = np.nan
    level = overview_levels(holes)[1]
    assert level.shape == (151, 257) and np.all(level == 7.0)
