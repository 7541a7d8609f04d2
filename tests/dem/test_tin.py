"""The triangulation's planes at cell centres (stereo.dem.tin) and where the DEM stage takes them."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from stereo.config import DemConfig
from stereo.dem import make_dem
from stereo.dem.grid import Window, grid_for_bounds, rasterize
from stereo.dem.layers import TIN_MAX_SLOPE, TIN_MIN_SLOPE, fill_dem, filter_dem, planar_on_slopes
from stereo.dem.tin import tin_at_centres

X0, Y0 = 512_340.0, 4_203_120.0
RES = 0.5


def _grid(width_m=60.0, height_m=40.0):
    return grid_for_bounds((X0, Y0, X0 + width_m, Y0 + height_m), RES, 32633)


def _sparse(surface, width_m=60.0, height_m=40.0, per_cell=0.25, seed=1):
    """Points at random positions, about ``per_cell`` a cell (the matches of a grid step of 2 px at a
    ground sampling of one cell leave 0.25)."""
    rng = np.random.default_rng(seed)
    n = int(per_cell * width_m * height_m / RES**2)
    x, y = X0 + rng.random(n) * width_m, Y0 + rng.random(n) * height_m
    return np.column_stack([x, y, surface(x, y)])


def steep(x, y):
    return 900.0 + 1.2 * (x - X0) - 0.7 * (y - Y0)


def gentle(x, y):
    return 900.0 + 0.1 * (x - X0) + 0.05 * (y - Y0)


def _truth(surface, grid):
    X, Y = grid.cell_centres()
    return surface(X, Y)


def test_the_triangulation_gives_a_plane_at_every_centre_it_covers():
    grid = _grid()
    xyz = _sparse(steep)
    tin, _ = tin_at_centres(xyz, grid, Window.of(grid), max_edge_cells=26.0)
    covered = np.isfinite(tin)
    assert covered[5:-5, 5:-5].all()
    np.testing.assert_allclose(tin[covered], _truth(steep, grid)[covered], rtol=0, atol=1e-6)


def test_long_and_steep_triangles_are_left_out():
    grid = _grid()
    xyz = _sparse(gentle, per_cell=1.0)
    # A gap 10 m (20 cells) wide across the grid: triangles bridging it have edges of 20 cells or more.
    gap = (xyz[:, 0] > X0 + 25) & (xyz[:, 0] < X0 + 35)
    tin, _ = tin_at_centres(xyz[~gap], grid, Window.of(grid), max_edge_cells=8.0)
    cols = np.arange(grid.width)
    inside_gap = (cols * RES + RES / 2 > 27) & (cols * RES + RES / 2 < 33)
    assert not np.isfinite(tin[:, inside_gap]).any()
    assert np.isfinite(tin[5:-5, 5:40]).all()
    # A 10 m wall: the triangles across it are steeper than TIN_MAX_SLOPE, the others not.
    wall = lambda x, y: gentle(x, y) + np.where(x > X0 + 30, 10.0, 0.0)  # noqa: E731
    xyz = _sparse(wall, per_cell=1.0)
    tin, walls = tin_at_centres(xyz, grid, Window.of(grid), max_edge_cells=26.0, max_slope=TIN_MAX_SLOPE)
    truth = _truth(wall, grid)
    covered = np.isfinite(tin)
    np.testing.assert_allclose(tin[covered], truth[covered], atol=1e-6)
    # The steep triangles bridge the wall (30 m east, between the centres of columns 59 and 60) on most
    # rows (on the others they pass between two centres), and lie nowhere else.
    assert walls[5:-5, 57:63].any(axis=1).mean() > 0.7 and not walls[:, :56].any() and not walls[:, 64:].any()
    assert not (covered & walls).any()
    # The DEM stage keeps the fill beside the wall, where the fill keeps the step.
    raster = rasterize(xyz, grid)
    filled, _ = fill_dem(raster.dem, RES, 12)
    out, _ = planar_on_slopes(filled, raster.count, xyz, grid, Window.of(grid), 12)
    beside = ndimage.binary_dilation(walls, np.ones((3, 3), bool))
    np.testing.assert_array_equal(out[beside], filled[beside])
    # And the planes elsewhere on either side, where the smoothed grid's slope reaches TIN_MIN_SLOPE.
    changed = np.isfinite(filled) & (out != filled)
    assert changed[:, 50:70].sum() > 50
    np.testing.assert_allclose(out[changed], truth[changed], atol=1e-3)


def test_on_a_steep_slope_the_dem_is_the_plane_where_the_medians_are_not():
    xyz = _sparse(steep)
    dem = make_dem(xyz, RES, DemConfig(median_px=0))
    X, Y = dem.grid.cell_centres()
    error = dem.dem - steep(X, Y)
    inner = np.zeros(error.shape, bool)
    inner[6:-6, 6:-6] = True
    sparse = inner & (dem.count <= 2)  # cells of more points keep their medians
    assert sparse.sum() > 0.99 * inner.sum()
    assert np.nanmax(np.abs(error[sparse])) < 1e-3
    # The per-cell medians and the harmonic fill alone: off by up to the slope times half a cell.
    raster = rasterize(xyz, dem.grid)
    filled, _ = fill_dem(raster.dem, RES, 12)
    assert np.nanpercentile(np.abs(filled - steep(X, Y))[inner], 90) > 0.1


def test_on_gentle_ground_and_in_dense_cells_the_medians_stay():
    grid = _grid()
    window = Window.of(grid)
    for surface, per_cell in ((gentle, 0.25), (steep, 16.0)):
        xyz = _sparse(surface, per_cell=per_cell)
        raster = rasterize(xyz, grid, window=window)
        filled, _ = fill_dem(raster.dem, RES, 12)
        out, planar = planar_on_slopes(filled, raster.count, xyz, grid, window, 12)
        changed = np.isfinite(filled) & (out != filled)
        assert not (changed & ~planar).any()
        if surface is gentle:
            assert TIN_MIN_SLOPE > 0.11 and not changed.any()
        else:
            # Cells of more than TIN_MAX_COUNT points keep their medians: only the sparse ones change.
            assert np.all(raster.count[changed] <= 2) and changed.sum() < 0.01 * np.isfinite(filled).sum()


def test_no_fill_no_triangulation():
    grid = _grid()
    xyz = _sparse(steep)
    raster = rasterize(xyz, grid)
    out, planar = planar_on_slopes(raster.dem, raster.count, xyz, grid, Window.of(grid), 0)
    np.testing.assert_array_equal(out, raster.dem)
    assert not planar.any()


def test_only_the_points_near_slopes_are_triangulated_and_the_planes_are_those_of_all_the_points():
    grid = _grid()
    window = Window.of(grid)
    # Steep west of 30 m, gentle east of it, continuous along the fold.
    fold = lambda x, y: 900.0 + 1.2 * np.minimum(x - X0, 30) + 0.05 * np.maximum(x - X0 - 30, 0)  # noqa: E731
    xyz = _sparse(fold)
    raster = rasterize(xyz, grid, window=window)
    filled, _ = fill_dem(raster.dem, RES, 12)
    out, _ = planar_on_slopes(filled, raster.count, xyz, grid, window, 12)
    every, _ = tin_at_centres(xyz, grid, window, 26.0, TIN_MAX_SLOPE)
    changed = np.isfinite(filled) & (out != filled)
    assert changed[:, :50].mean() > 0.8 and not changed[:, 75:].any()
    np.testing.assert_allclose(out[changed], every[changed].astype(np.float32), rtol=0, atol=1e-4)


def test_on_a_curved_slope_the_median_is_taken_off_the_trend():
    """The median filter of the cells whose square is planar works on the grid less its smoothed trend: a
    curve's ridge stays where the plain median of the heights cuts it."""
    grid = _grid()
    window = Window.of(grid)
    curved = lambda x, y: 900.0 + 1.0 * (y - Y0) + 4.0 * np.cos((x - X0) / 3.0)  # noqa: E731
    xyz = _sparse(curved)
    raster = rasterize(xyz, grid, window=window)
    filled, _ = fill_dem(raster.dem, RES, 12)
    out, planar = planar_on_slopes(filled, raster.count, xyz, grid, window, 12)
    truth = _truth(curved, grid)
    inner = ndimage.binary_erosion(planar, np.ones((5, 5), bool), border_value=1)
    assert inner.mean() > 0.5
    detrended = filter_dem(out, 5, 0.0, planar)
    plain = filter_dem(out, 5, 0.0)
    err_detrended = np.abs(detrended - truth)[inner]
    err_plain = np.abs(plain - truth)[inner]
    assert np.percentile(err_detrended, 90) < 0.5 * np.percentile(err_plain, 90)
    # Outside the planar cells the plain median stays.
    np.testing.assert_array_equal(detrended[~inner], plain[~inner])
