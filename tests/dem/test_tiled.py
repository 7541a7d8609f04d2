"""The DEM made tile by tile from a point store against make_dem on the same points (stereo.dem.tiled)."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

import stereo.dem.layers as layers_module
import stereo.dem.tiled as tiled_module
from stereo.config import DemConfig
from stereo.dem import DemProduct, make_dem, write_layers
from stereo.dem.tiled import halo_cells, make_dem_tiled
from stereo.errors import InputError, InputFileError, NotEnoughMatchesError
from stereo.io.geotiff import read_geotiff
from stereo.io.pointstore import PointStore
from stereo.run import error_summary

X0, Y0 = 512_340.0, 4_203_120.0
W, H = 300, 260  # metres, cells of 1 m
TILE = 64  # 5 x 5 tiles, every hole and the step crossing some border
CONFIG = DemConfig(fill_max_px=12, median_px=5, smooth_sigma=1.0)
ORIENTATION = 0.05
CONVERGED = 1e-10  # the fill's solver tolerance at which it is converged to float32 rounding


def scene(seed=0):
    """Hills with a 12 m roof, 0.8 points per cell with a small round hole on a
    tile border, a long strip 8 m wide crossing many borders, a wide hole, a
    gap beside the roof's edge and a corner of sparse points; per-point sigma,
    and a zone of two-view (unreliable) points besides a random fifth."""
    rng = np.random.default_rng(seed)
    n = int(W * H * 0.8)
    x, y = rng.random(n) * W, rng.random(n) * H
    z = 2150 + 30 * np.sin(x / 45) * np.cos(y / 35) + 0.02 * x + 12 * ((x > 100) & (x < 160) & (y > 90) & (y < 130))
    keep = (np.hypot(x - 63, y - 70) >= 4) & ~((np.abs(x - 0.7 * y - 20) < 4) & (y > 20) & (y < 240))
    keep &= ~((x > 200) & (x < 250) & (y > 150) & (y < 200)) & ~((x > 155) & (x < 166) & (y > 85) & (y < 140))
    keep &= ~((x < 60) & (y > 180)) | (rng.random(n) < 0.15)
    x, y, z = x[keep], y[keep], z[keep] + rng.normal(0, 0.1, keep.sum())
    sigma = (0.05 + 0.1 * rng.random(len(x))).astype(np.float32)
    reliable = ~((x > 120) & (x < 260) & (y < 80)) & (rng.random(len(x)) < 0.8)
    return np.column_stack([X0 + x, Y0 + y, z]), sigma, reliable


def tiled(tmp_path, xyz, sigma, reliable, name, fill=None, **kwargs):
    """make_dem_tiled of the points appended in nine shuffled chunks, and its layers read back."""
    folder = tmp_path / name
    folder.mkdir()
    with PointStore(tmp_path / f"{name}.store", 40.0) as store:
        order = np.random.default_rng(1).permutation(len(xyz))
        for chunk in np.array_split(order, 9):
            fields = {"sigma": sigma[chunk]}
            if reliable is not None:
                fields["reliable"] = reliable[chunk]
            if fill is not None:
                fields["fill"] = fill[chunk]
            store.append(xyz[chunk], **fields)
        result = make_dem_tiled(store, 1.0, CONFIG, orientation_sigma=ORIENTATION, epsg=32633, out_dir=folder,
                                tile_cells=TILE, **kwargs)
    return result, {name: read_geotiff(path)[0] for name, path in result.paths.items()}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The whole and the tiled DEMs of :func:`scene`, at the fill's default
    tolerance and converged, and the tiled one's layers read back."""
    tmp_path = tmp_path_factory.mktemp("tiled")
    xyz, sigma, reliable = scene()
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        for label, rtol in (("default", layers_module._CG_RTOL), ("converged", CONVERGED)):
            mp.setattr(layers_module, "_CG_RTOL", rtol)
            whole = make_dem(xyz, 1.0, CONFIG, sigma=sigma, reliable=reliable, orientation_sigma=ORIENTATION,
                             epsg=32633)
            result, files = tiled(tmp_path, xyz, sigma, reliable, label)
            out[label] = (whole, result, files)
    return out


def borders(shape, width=1):
    """Cells within ``width`` cells of an inner tile border."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    near = np.zeros(shape, bool)
    for k in range(TILE, max(shape), TILE):
        near |= (np.abs(rows - k + 0.5) < width) | (np.abs(cols - k + 0.5) < width)
    return near


def test_the_tiled_dem_has_make_dems_grid_counts_and_layers(runs):
    whole, result, files = runs["default"]
    assert result.grid == whole.grid and result.tiles == 25 and result.halo == halo_cells(CONFIG)
    # The counts are equal exactly: the halo holds everything the opening and the anchoring read.
    assert (result.cells_valid, result.cells_filled) == (whole.cells_valid, whole.cells_filled)
    assert result.cells_measured == whole.cells_valid - whole.cells_filled
    assert result.cells_empty == whole.dem.size - whole.cells_valid > 2000
    outside = ~np.isfinite(whole.dem)
    assert np.array_equal(np.isnan(files["dem"]), outside)
    assert np.array_equal(files["count"], np.where(outside, -1, whole.count))
    assert np.array_equal(files["filled"], np.where(outside, 255, whole.filled))
    # The error layer reads the raw heights only (not the fill's values): equal to float32 rounding.
    np.testing.assert_allclose(files["error"], whole.error, rtol=1e-6, atol=1e-7)
    assert result.error_summary == error_summary(whole)


def test_with_the_fill_converged_the_tiled_elevations_are_make_dems_to_a_float32_step(runs):
    """Both solves converged, the tiles' cells are the whole grid's on every cell
    to 2 float32 steps at 2150 m (the fill's and filters' float32 sums about
    another mean height): the halo is wide enough for the fill, the opening
    and the filters."""
    whole, _, files = runs["converged"]
    np.testing.assert_allclose(files["dem"], whole.dem, rtol=0, atol=2 * 2.0**-12)


def test_a_halo_too_narrow_for_the_fill_shows(tmp_path, monkeypatch):
    """The check above can fail: with a halo of one opening's width the
    harmonic fill, cut off at the halo's edge, errs by more than it allows
    (by millimetres: on the scene's slopes the triangles' planes, which the
    cut does not reach, replace most of the fill)."""
    xyz, sigma, reliable = scene()
    monkeypatch.setattr(layers_module, "_CG_RTOL", CONVERGED)
    monkeypatch.setattr(tiled_module, "halo_cells", lambda dem: dem.fill_max_px + 1)
    whole = make_dem(xyz, 1.0, CONFIG, sigma=sigma, reliable=reliable, orientation_sigma=ORIENTATION, epsg=32633)
    _, files = tiled(tmp_path, xyz, sigma, reliable, "narrow")
    assert np.nanmax(np.abs(files["dem"] - whole.dem)) > 2 * (2 * 2.0**-12)


def test_at_the_default_tolerance_the_tiled_dem_is_as_close_to_the_converged_one_as_make_dems(runs):
    """The fill's solver stops at a relative residual (layers._CG_RTOL), so
    make_dem's filled cells lie up to ~0.15 m from the converged fill on this
    scene, and the tiled ones, solved on smaller systems, differ from those
    by as much; the tiles' are closer to the converged fill, not farther."""
    converged = runs["converged"][0].dem
    whole, _, files = runs["default"]
    off_tiled, off_whole = np.abs(files["dem"] - converged), np.abs(whole.dem - converged)
    assert np.nanmax(off_tiled) <= np.nanmax(off_whole) < 0.25
    assert np.nanpercentile(off_tiled, 99) <= np.nanpercentile(off_whole, 99) < 0.01
    assert np.nanmean(off_tiled) <= np.nanmean(off_whole) < 1e-3


@pytest.mark.parametrize("label", ["default", "converged"])
def test_no_seam_along_the_tile_borders(runs, label):
    """The tiled DEM's difference from make_dem's on the cells either side of
    a tile border is no larger than elsewhere, and so are the steps from
    cell to cell across the borders."""
    whole, _, files = runs[label]
    near = borders(whole.dem.shape)
    diff = np.abs(files["dem"] - whole.dem)
    assert np.nanmax(diff[near]) <= np.nanmax(diff[~near])
    across = np.abs(np.diff(files["dem"], axis=1) - np.diff(whole.dem, axis=1))
    on_border = np.zeros(across.shape, bool)
    on_border[:, TILE - 1::TILE] = True
    assert np.nanmax(across[on_border]) <= np.nanmax(across[~on_border])


def test_the_files_are_write_layers_of_the_tiled_arrays_to_the_byte(runs, tmp_path):
    """With a preview of every cell (stride 1) the preview is the tiled DEM;
    write_layers of it writes the tiled files' bytes (tags, overviews, layout)."""
    _, result, files = runs["default"]
    preview = result.preview
    assert result.stride == 1 and preview.grid == result.grid
    assert preview.cells_valid == result.cells_valid and preview.cells_filled == result.cells_filled
    np.testing.assert_array_equal(preview.dem, files["dem"])
    paths = write_layers(tmp_path, preview)
    for name, path in paths.items():
        assert path.read_bytes() == result.paths[name].read_bytes(), name
    assert sorted(p.name for p in result.paths["dem"].parent.iterdir()) == sorted(p.name for p in paths.values())


def test_the_two_tier_merge_of_reliable_points_is_make_dems(runs, tmp_path):
    """Without the reliable field the DEM differs in the zone of two-view
    points (the merge matters here) and is then make_dem's without it."""
    xyz, sigma, _ = scene()
    whole, _, files = runs["default"]
    alike = make_dem(xyz, 1.0, CONFIG, sigma=sigma, orientation_sigma=ORIENTATION, epsg=32633)
    result, plain = tiled(tmp_path, xyz, sigma, None, "plain")
    assert np.nanmax(np.abs(alike.dem - whole.dem)) > 0.05
    assert (result.cells_valid, result.cells_filled) == (alike.cells_valid, alike.cells_filled)
    np.testing.assert_allclose(plain["error"], alike.error, rtol=1e-6, atol=1e-7)
    assert np.nanpercentile(np.abs(plain["dem"] - alike.dem), 99) < 0.01


def test_the_preview_takes_the_middle_cell_of_each_block_and_a_numeric_nodata(tmp_path, runs):
    xyz, sigma, reliable = scene()
    _, full, files = runs["default"]
    result, coarse = tiled(tmp_path, xyz, sigma, reliable, "coarse", preview_max=100, nodata=-9999.0)
    assert result.stride == 3 and result.preview.grid.resolution == 3.0
    assert result.preview.dem.shape == (math.ceil(H / 3), W // 3)
    rows = np.minimum(np.arange(math.ceil(H / 3)) * 3 + 1, H - 1)
    np.testing.assert_array_equal(result.preview.dem, files["dem"][np.ix_(rows, np.arange(1, W, 3))])
    np.testing.assert_array_equal(result.preview.filled, np.where(files["filled"] == 255, 0, files["filled"])[
        np.ix_(rows, np.arange(1, W, 3))])
    assert isinstance(result.preview, DemProduct)
    # dem.tif holds -9999 where the DEM has no elevation, which read_geotiff turns back into NaN.
    np.testing.assert_array_equal(coarse["dem"], files["dem"])
    raw, _ = read_geotiff(result.paths["dem"], nodata_to_nan=False)
    assert np.count_nonzero(raw == -9999.0) == full.cells_empty
    assert result.error_summary == full.error_summary


def test_memory_is_set_by_the_tile_not_the_grid(tmp_path):
    """Sparse points over a 1 M and a 4 M cell grid, tiles of 256 cells: the
    traced peak hardly grows with the grid (make_dem holds about 300 bytes a
    cell, 1.2 GB for the larger grid; its four layers alone are 52 MB)."""
    rng = np.random.default_rng(5)
    peaks = []
    for side in (1024, 2048):
        xy = rng.random((side * side // 50, 2)) * side
        xyz = np.column_stack([X0 + xy[:, 0], Y0 + xy[:, 1], 100 + 0.01 * xy[:, 0]])
        out = tmp_path / str(side)
        out.mkdir()
        with PointStore(tmp_path / f"{side}.store", 256.0) as store:
            store.append(xyz, sigma=np.full(len(xyz), 0.1, np.float32))
            tracemalloc.start()
            result = make_dem_tiled(store, 1.0, DemConfig(fill_max_px=3), out_dir=out, tile_cells=256,
                                    preview_max=256)
            peaks.append(tracemalloc.get_traced_memory()[1])
            tracemalloc.stop()
        assert result.grid.width * result.grid.height >= (side - 1) ** 2 and result.cells_valid > 0
    assert peaks[1] < 1.25 * peaks[0] and peaks[1] < 40e6


def test_bad_arguments(tmp_path):
    with PointStore(tmp_path / "store", 10.0) as store:
        with pytest.raises(NotEnoughMatchesError, match="the point store holds no points"):
            make_dem_tiled(store, 1.0, out_dir=tmp_path)
        store.append(np.array([[X0, Y0, 1.0], [X0 + 5, Y0 + 5, 2.0]]))
        with pytest.raises(InputError, match="tile_cells must be an integer >= 16, got 8"):
            make_dem_tiled(store, 1.0, out_dir=tmp_path, tile_cells=8)
        with pytest.raises(InputError, match="preview_max must be an integer >= 1, got 0"):
            make_dem_tiled(store, 1.0, out_dir=tmp_path, preview_max=0)
        with pytest.raises(InputFileError, match="missing: not a folder"):
            make_dem_tiled(store, 1.0, out_dir=tmp_path / "missing")
        with pytest.raises(InputError, match="resolution must be a positive number"):
            make_dem_tiled(store, -1.0, out_dir=tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == []


def test_tiles_made_by_worker_processes_in_any_order_give_the_same_files(runs, tmp_path):
    from stereo.batch.executor import LocalExecutor

    _, result, files = runs["default"]
    xyz, sigma, reliable = scene()
    pooled, pooled_files = tiled(tmp_path, xyz, sigma, reliable, "pooled", executor=LocalExecutor(2))
    for name in files:
        assert pooled.paths[name].read_bytes() == result.paths[name].read_bytes(), name
    assert pooled.error_summary == result.error_summary and pooled.cells_valid == result.cells_valid


def test_fill_points_take_only_the_cells_the_others_leave_empty(tmp_path):
    """A pair's fill points, tiled as make_dem grids them: the cells the
    others measure keep their elevation, the fill points fill the wide hole."""
    xyz, sigma, _ = scene()
    rng = np.random.default_rng(5)
    fill_xyz = xyz[rng.choice(len(xyz), 4000, replace=False)] + [0.3, 0.3, 5.0]  # 5 m wrong, to show where they go
    fill_xyz[:, :2] = np.minimum(fill_xyz[:, :2], xyz[:, :2].max(axis=0))  # on the same grid
    hole = np.column_stack([X0 + 200 + 50 * rng.random(500), Y0 + 150 + 50 * rng.random(500), np.full(500, 2150.0)])
    every = np.vstack([xyz, fill_xyz, hole])
    fill = np.arange(len(every)) >= len(xyz)
    sigmas = np.concatenate([sigma, np.full(len(fill_xyz) + len(hole), 0.1, np.float32)])
    use, _ = layers_module.in_empty_cells(every, fill, *_grid_and_window(every))
    assert use[~fill].all() and use[len(xyz) + len(fill_xyz):].all()
    plain = make_dem(xyz, 1.0, CONFIG, sigma=sigma, orientation_sigma=ORIENTATION, epsg=32633)
    whole = make_dem(every, 1.0, CONFIG, sigma=sigmas, orientation_sigma=ORIENTATION, epsg=32633, fill=fill)
    measured = plain.count > 0
    common = measured & (whole.count == plain.count)
    assert common.sum() > 0.95 * measured.sum()  # the few that differ are the hole's rim
    rows, cols = np.nonzero(common)
    assert np.median(np.abs(whole.dem - plain.dem)[rows, cols]) < 0.01
    assert whole.cells_valid > plain.cells_valid
    # dem_filled.tif tells the cells of fill points alone: the wide hole's, none the grid's points measure.
    alone = whole.filled == layers_module.FILL_POINTS_ONLY
    assert whole.cells_fill_points == alone.sum() > 1000 and not (alone & (plain.count > 0)).any()
    assert plain.cells_fill_points == 0
    result, files = tiled(tmp_path, every, sigmas, None, "fill", fill=fill)
    assert (result.cells_valid, result.cells_filled, result.cells_fill_points) == \
        (whole.cells_valid, whole.cells_filled, whole.cells_fill_points)
    np.testing.assert_array_equal(files["filled"], np.where(np.isfinite(whole.dem), whole.filled, 255))
    assert np.nanpercentile(np.abs(files["dem"] - whole.dem), 99) < 0.01


def _grid_and_window(xyz):
    from stereo.dem.grid import Window, grid_for_points

    grid = grid_for_points(xyz, 1.0, 32633)
    return grid, Window.of(grid)
