"""The DEM stage against known surfaces (stereo.dem)."""

from __future__ import annotations

import math

import numpy as np
import tifffile
import pytest

from stereo.config import DemConfig
from stereo.dem import (DemProduct, fill_holes, grid_for_points, make_dem, median_filter, rasterize, smooth,
                        write_layers)
from stereo.dem.grid import _sorted_within_cells
from stereo.errors import InputError, NotEnoughMatchesError
from stereo.io.geotiff import GeoGrid, read_geotiff

X0, Y0 = 512_340.0, 4_203_120.0  # UTM-sized, multiples of every resolution used


def plane(x, y):
    return 2150.0 + 0.05 * (x - X0) - 0.03 * (y - Y0)


def hills(x, y):
    return 2150.0 + 30.0 * np.sin((x - X0) / 45.0) * np.cos((y - Y0) / 35.0) + 0.02 * (x - X0)


def hills_laplacian(x, y):
    """The Laplacian of :func:`hills` (metres per square metre)."""
    return -30.0 * (1 / 45.0**2 + 1 / 35.0**2) * np.sin((x - X0) / 45.0) * np.cos((y - Y0) / 35.0)


def sample(surface, n, width_m, height_m, seed=0):
    """``n`` points at random positions in ``[X0, X0 + width) x [Y0, Y0 + height)`` on ``surface``."""
    rng = np.random.default_rng(seed)
    x = X0 + rng.random(n) * width_m
    y = Y0 + rng.random(n) * height_m
    return np.column_stack([x, y, surface(x, y)])


def surface_grid(surface, shape=(40, 50), resolution=1.0):
    grid = GeoGrid(X0, Y0 + shape[0] * resolution, resolution, shape[1], shape[0], 32633)
    X, Y = grid.cell_centres()
    return grid, surface(X, Y)


# --- grid_for_points -------------------------------------------------------


@pytest.mark.parametrize("resolution", [0.5, 0.3, 2.0, 7.0])
def test_grid_is_aligned_to_the_resolution_and_covers_every_point(resolution):
    xyz = sample(plane, 5000, 123.4, 77.7, seed=1) + [0.123, 0.456, 0.0]
    grid = grid_for_points(xyz, resolution, epsg=32633)
    assert math.isclose(grid.x_min / resolution, round(grid.x_min / resolution), abs_tol=1e-6)
    assert math.isclose(grid.y_max / resolution, round(grid.y_max / resolution), abs_tol=1e-6)
    x, y = xyz[:, 0], xyz[:, 1]
    # Tight: the first and last cells hold points.
    assert grid.x_min <= x.min() < grid.x_min + resolution
    assert grid.y_max - resolution < y.max() <= grid.y_max
    assert grid.x_max - resolution <= x.max() < grid.x_max
    assert grid.y_min < y.min() <= grid.y_min + resolution
    assert grid.epsg == 32633
    assert rasterize(xyz, grid).count.sum() == len(xyz)


def test_grids_of_overlapping_point_sets_share_one_lattice():
    a = grid_for_points(sample(plane, 500, 60, 60, seed=2), 0.5)
    b = grid_for_points(sample(plane, 500, 60, 60, seed=3) + [17.3, -9.1, 0], 0.5)
    assert (b.x_min - a.x_min) / 0.5 == pytest.approx(round((b.x_min - a.x_min) / 0.5), abs=1e-9)
    assert (b.y_max - a.y_max) / 0.5 == pytest.approx(round((b.y_max - a.y_max) / 0.5), abs=1e-9)


def test_points_on_cell_edges_fall_in_the_cell_east_and_south_of_the_edge():
    xyz = np.array([[X0, Y0, 1.0], [X0 + 2.0, Y0 + 3.0, 2.0], [X0 + 1.0, Y0 + 1.0, 3.0]])
    grid = grid_for_points(xyz, 1.0)
    assert (grid.x_min, grid.y_max, grid.width, grid.height) == (X0, Y0 + 3.0, 3, 4)
    raster = rasterize(xyz, grid)
    assert raster.count.sum() == 3
    assert raster.dem[3, 0] == 1.0 and raster.dem[0, 2] == 2.0 and raster.dem[2, 1] == 3.0


def test_grid_refuses_bad_input():
    xyz = sample(plane, 10, 5, 5)
    for bad in (0.0, -1.0, math.nan, True, "1"):
        with pytest.raises(InputError, match="resolution"):
            grid_for_points(xyz, bad)
    with pytest.raises(NotEnoughMatchesError, match="no 3-D points"):
        grid_for_points(np.empty((0, 3)), 1.0)
    with pytest.raises(InputError, match="NaN"):
        grid_for_points(np.vstack([xyz, [np.nan, 0, 0]]), 1.0)
    with pytest.raises(InputError, match="stray points"):
        grid_for_points(np.vstack([xyz, [X0 + 1e7, Y0 + 1e7, 0]]), 0.5)


# --- rasterize ---------------------------------------------------------------


def test_dense_plane_gives_the_plane_at_cell_centres_within_a_centimetre():
    xyz = sample(plane, 40 * 50 * 300, 50.0, 40.0, seed=4)
    grid = grid_for_points(xyz, 1.0)
    assert grid.shape == (40, 50)
    raster = rasterize(xyz, grid)
    X, Y = grid.cell_centres()
    assert raster.dem.dtype == np.float32 and raster.count.dtype == np.int32
    assert np.all(np.isfinite(raster.dem))
    assert np.max(np.abs(raster.dem - plane(X, Y))) < 0.01
    assert raster.count.sum() == len(xyz)
    assert np.all(np.isnan(raster.error))


def test_hills_are_reproduced_within_the_sampling_error():
    xyz = sample(hills, 30 * 40 * 400, 40.0, 30.0, seed=5)
    grid = grid_for_points(xyz, 1.0)
    diff = rasterize(xyz, grid).dem - hills(*grid.cell_centres())
    # Slopes up to ~1.1: the points of a 1 m cell spread up to 0.3 m (std)
    # around its centre value; the median of 400 of them has a std of at most
    # 1.25 * 0.3 / 20 = 2 cm.
    assert np.sqrt(np.mean(diff**2)) < 0.02
    assert np.max(np.abs(diff)) < 0.08


def test_medians_ignore_ten_percent_of_fifty_metre_blunders():
    rng = np.random.default_rng(106)
    xyz = sample(plane, 20 * 20 * 200, 20.0, 20.0, seed=6)
    blunder = rng.random(len(xyz)) < 0.10
    xyz[blunder, 2] += 50.0
    grid = grid_for_points(xyz, 1.0)
    raster = rasterize(xyz, grid)
    truth = plane(*grid.cell_centres())
    assert np.max(np.abs(raster.dem - truth)) < 0.02
    # A mean would have moved by about 5 m.
    mean = np.bincount(np.ravel_multi_index(_rows_cols(xyz, grid), grid.shape), xyz[:, 2], grid.width * grid.height)
    assert np.median(mean.reshape(grid.shape) / raster.count - truth) > 4.0


def _rows_cols(xyz, grid):
    col = np.floor((xyz[:, 0] - grid.x_min) / grid.resolution).astype(int)
    row = np.floor((grid.y_max - xyz[:, 1]) / grid.resolution).astype(int)
    return row, col


def test_medians_counts_and_errors_equal_a_per_cell_reference():
    rng = np.random.default_rng(7)
    n = 3000
    xyz = sample(plane, n, 12.0, 9.0, seed=7)
    xyz = xyz[(xyz[:, 0] > X0 + 4.5) | (xyz[:, 1] > Y0 + 3.0)]  # empty cells in the south-west
    n = len(xyz)
    xyz[:, 2] = np.round(rng.normal(100.0, 5.0, n))  # many ties
    error = np.round(rng.random(n), 1)
    grid = grid_for_points(xyz, 1.5)
    raster = rasterize(xyz, grid, error=error)
    row, col = _rows_cols(xyz, grid)
    for r in range(grid.height):
        for c in range(grid.width):
            here = (row == r) & (col == c)
            assert raster.count[r, c] == here.sum()
            if here.any():
                assert raster.dem[r, c] == np.float32(np.median(xyz[here, 2]))
                assert raster.error[r, c] == np.float32(np.median(error[here]))
            else:
                assert np.isnan(raster.dem[r, c]) and np.isnan(raster.error[r, c])
    counts = raster.count[raster.count > 0]
    assert (raster.count == 0).sum() >= 6 and (counts % 2 == 0).any() and (counts % 2 == 1).any()


def test_points_outside_a_given_grid_are_ignored():
    xyz = sample(plane, 1000, 20.0, 20.0, seed=8)
    grid = GeoGrid(X0, Y0 + 10.0, 1.0, 10, 10)
    raster = rasterize(xyz, grid)
    inside = (xyz[:, 0] < X0 + 10.0) & (xyz[:, 1] < Y0 + 10.0)
    assert raster.count.sum() == inside.sum()


def test_rasterize_refuses_bad_errors():
    xyz = sample(plane, 10, 5, 5)
    grid = grid_for_points(xyz, 1.0)
    with pytest.raises(InputError, match=r"error: expected shape \(10,\)"):
        rasterize(xyz, grid, error=np.ones(9))
    with pytest.raises(InputError, match="NaN or infinite"):
        rasterize(xyz, grid, error=np.r_[np.ones(9), np.inf])


@pytest.mark.parametrize("huge", [False, True])
def test_sort_within_cells_equals_lexsort(huge):
    rng = np.random.default_rng(9)
    cell = rng.integers(0, 50, 2000) + (2**61 if huge else 0)  # huge: the int64 key would overflow
    values = np.round(rng.normal(size=2000), 1)
    assert np.array_equal(_sorted_within_cells(cell, values), values[np.lexsort((values, cell))])


def test_many_points_are_all_counted():
    # (speed is measured by scripts/bench_run.py, not here)
    n = 200_000
    xyz = sample(hills, n, 1000.0, 1000.0, seed=10)
    error = np.random.default_rng(10).random(n)
    raster = rasterize(xyz, grid_for_points(xyz, 2.0), error=error)
    assert raster.count.sum() == n
    assert np.nanmax(raster.error) <= 1.0 and np.nanmin(raster.error) >= 0.0


# --- fill_holes --------------------------------------------------------------


def test_small_holes_are_filled_exactly_on_a_plane_and_large_ones_left():
    grid, truth = surface_grid(plane, (60, 70))
    dem = truth.astype(np.float32)
    holes = np.zeros(grid.shape, bool)
    holes[10:13, 10:13] = True       # 3 x 3
    holes[30, 40] = True             # one cell
    holes[45:47, 5:35] = True        # a crack 2 cells wide, 30 long
    big = np.zeros(grid.shape, bool)
    big[20:40, 45:65] = True         # 20 x 20
    dem[holes | big] = np.nan
    filled, mask = fill_holes(dem, 5)
    assert filled.dtype == np.float32
    assert np.array_equal(mask & ~big, holes)
    assert np.max(np.abs(filled[holes] - truth[holes])) < 0.05
    # The big hole keeps its inside; only its corners, where no disc of 6 cells fits, are filled (with a
    # zero normal gradient towards the hole, so within a few cells' rise of the plane).
    assert np.max(np.abs(filled[mask & big] - truth[mask & big])) < 0.2
    rows, cols = np.nonzero(mask & big)
    assert len(rows) and np.all(np.minimum(np.minimum(rows - 20, 39 - rows) + np.minimum(cols - 45, 64 - cols), 9) < 4)
    assert np.all(np.isnan(filled[big & ~mask])) and (big & ~mask).sum() > 0.95 * big.sum()
    assert np.array_equal(filled[~mask], dem[~mask], equal_nan=True)


@pytest.mark.parametrize(("max_px", "filled_sizes", "kept_sizes"), [(5, (1, 3, 5), (7, 9)), (3, (1, 2, 3), (5, 7))])
def test_hole_width_threshold(max_px, filled_sizes, kept_sizes):
    _, truth = surface_grid(plane, (30, 120))
    dem = truth.copy()
    sizes = {}
    for i, size in enumerate(filled_sizes + kept_sizes):
        c = 5 + 14 * i
        dem[10:10 + size, c:c + size] = np.nan
        sizes[size] = (slice(10, 10 + size), slice(c, c + size))
    filled, mask = fill_holes(dem, max_px)
    for size in filled_sizes:
        assert mask[sizes[size]].all(), size
    for size in kept_sizes:  # a disc fits: the inside stays empty, at most the corners are filled
        rows, cols = sizes[size]
        inside = (slice(rows.start + 1, rows.stop - 1), slice(cols.start + 1, cols.stop - 1))
        assert not mask[inside].any() and np.isnan(filled[inside]).all(), size
        assert mask[sizes[size]].sum() <= 4 * 3, size


def test_wide_regions_at_the_border_stay_nan_and_narrow_notches_are_filled():
    _, truth = surface_grid(plane, (30, 30))
    dem = truth.copy()
    dem[:, 24:] = np.nan            # the outside: a band 6 wide along the eastern edge
    dem[25:, :2] = np.nan           # a corner, 2 wide but open onto the exterior in both directions
    dem[0, 10:12] = np.nan          # a notch in the northern edge
    dem[10, 10] = np.nan            # enclosed
    filled, mask = fill_holes(dem, 5)
    # The corner's inner cell (25, 1) is the one no disc of 6 cells reaches from the exterior.
    assert np.argwhere(mask).tolist() == [[0, 10], [0, 11], [10, 10], [25, 1]]
    assert np.isnan(filled[:, 24:]).all() and np.isnan(filled[26:, :2]).all() and np.isnan(filled[25, 0])
    assert abs(filled[10, 10] - truth[10, 10]) < 1e-4  # the solver stops at a relative residual of 1e-4
    # The notch opens onto the exterior: a zero-gradient edge, so it is off by
    # about the slope times its depth, and never outside its neighbours' range.
    assert np.max(np.abs(filled[0, 10:12] - truth[0, 10:12])) < 0.06 * 1.0
    assert truth[:2, 9:13].min() <= filled[0, 10:12].min() and filled[0, 10:12].max() <= truth[:2, 9:13].max()


def test_gaps_between_sparse_points_are_filled_inside_the_footprint_only():
    # One cell in nine has a value (points sparser than the cells), inside a
    # disc of radius 40 cells: all gaps connect to the outside of the disc.
    _, truth = surface_grid(plane, (100, 100))
    rows, cols = np.mgrid[0:100, 0:100]
    radius = np.hypot(rows - 50, cols - 50)
    dem = np.where((rows % 3 == 1) & (cols % 3 == 1) & (radius <= 40), truth, np.nan)
    filled, mask = fill_holes(dem, 5)
    assert np.isfinite(filled[radius <= 37]).all()  # the outermost points lie within 3 cells of the disc's edge
    err = np.abs(filled - truth)
    # Exact between data; the zero-gradient edge of the footprint costs up to
    # slope x distance there (0.06 x 1 m, a disc reaching the cells between the
    # outermost points a little less than a square would: up to 1.5 m) and fades
    # within a few cells.
    assert np.max(err[radius <= 20]) < 1e-4  # the solver stops at a relative residual of 1e-4
    assert np.max(err[radius <= 30]) < 1e-3
    assert np.nanmax(err) < 0.09
    assert not mask[radius > 40 + 5 * math.sqrt(2)].any()  # at most max_px beyond the footprint
    assert np.nanmin(filled) >= np.nanmin(dem) and np.nanmax(filled) <= np.nanmax(dem)
    assert np.array_equal(mask, np.isnan(dem) & np.isfinite(filled))


def test_unreachable_gaps_stay_nan():
    _, truth = surface_grid(plane, (20, 20))
    dem = np.full(truth.shape, np.nan)
    dem[10, 10] = truth[10, 10]      # one value in a wide empty grid
    filled, mask = fill_holes(dem, 5)
    assert not mask.any() and np.isnan(filled).sum() == 399


def test_holes_on_hills_are_within_the_harmonic_error_bound():
    grid, truth = surface_grid(hills, (80, 80))
    dem = truth.copy()
    for r, c in [(10, 10), (30, 50), (60, 20), (55, 65)]:
        dem[r:r + 5, c:c + 5] = np.nan
    filled, mask = fill_holes(dem, 5)
    assert mask.sum() == 100
    # The error e of a harmonic fill solves Laplace(e) = -Laplace(z), e = 0 on
    # the rim: |e| <= max|Laplace z| R^2 / 4 for a hole inside a disc of radius
    # R (here 3 sqrt(2) cells, the 5 x 5 hole and its rim).
    bound = np.max(np.abs(hills_laplacian(*grid.cell_centres()))) * (3 * math.sqrt(2)) ** 2 / 4
    err = np.abs(filled[mask] - truth[mask])
    assert err.max() < bound
    assert err.max() > 0.2 * bound  # the bound is not vacuous for this surface


def test_direct_solve_when_conjugate_gradients_stop_early(monkeypatch):
    _, truth = surface_grid(plane, (40, 40))
    dem = truth.copy()
    dem[10:15, 10:15] = np.nan
    monkeypatch.setattr("stereo.dem.layers._CG_MAX_ITERS", 1)
    filled, mask = fill_holes(dem, 5)
    assert mask.sum() == 25 and np.max(np.abs(filled[mask] - truth[mask])) < 1e-9


def test_fill_of_noisy_rim_does_not_overshoot():
    rng = np.random.default_rng(11)
    grid, truth = surface_grid(plane, (20, 20))
    dem = truth + rng.normal(0.0, 0.5, grid.shape)
    dem[8:13, 8:13] = np.nan
    filled, mask = fill_holes(dem, 5)
    rim = np.isfinite(dem[7:14, 7:14])
    assert filled[mask].min() >= dem[7:14, 7:14][rim].min()
    assert filled[mask].max() <= dem[7:14, 7:14][rim].max()


def test_max_px_zero_fills_nothing_and_bad_arguments_are_refused():
    _, truth = surface_grid(plane, (10, 10))
    dem = truth.copy()
    dem[5, 5] = np.nan
    filled, mask = fill_holes(dem, 0)
    assert not mask.any() and np.isnan(filled[5, 5])
    all_nan, mask = fill_holes(np.full((5, 5), np.nan), 5)
    assert not mask.any() and np.isnan(all_nan).all()
    with pytest.raises(InputError, match="max_px"):
        fill_holes(dem, -1)
    with pytest.raises(InputError, match="max_px"):
        fill_holes(dem, 2.5)
    with pytest.raises(InputError, match="2-D float"):
        fill_holes(np.zeros((3, 3), int), 5)


def _roof(shape=(40, 40), low=420.0, high=432.0):
    """A flat roof ``high`` on ground ``low``, its edge along a column."""
    dem = np.full(shape, low)
    dem[:, shape[1] // 2:] = high
    return dem


def test_gaps_beside_a_step_take_one_side_and_gaps_on_a_slope_stay_harmonic():
    roof = _roof()
    sparse = np.full(roof.shape, np.nan)
    sparse[::2, ::2] = roof[::2, ::2]  # one measured cell in four, as matches every other pixel leave them
    harmonic, mask = fill_holes(sparse, 5)
    near, near_mask = fill_holes(sparse, 5, nearest_px=2, step=2.0)
    assert np.array_equal(mask, near_mask) and np.array_equal(mask[:-1, :-1], np.isnan(sparse[:-1, :-1]))
    # The harmonic fill ramps across the edge; the nearest values keep it.
    between = lambda dem: (dem > 420.5) & (dem < 431.5)  # noqa: E731
    assert between(harmonic[mask]).sum() >= roof.shape[0]
    assert not between(near[mask]).any()
    away = mask.copy()
    away[:, 18:22] = False
    assert np.max(np.abs(near - roof)[away]) < 0.01  # the conjugate gradients' tolerance
    # On a slope below the step's rise the fill is the harmonic one.
    _, slope = surface_grid(plane, (40, 40))
    sparse = np.full(slope.shape, np.nan)
    sparse[::2, ::2] = slope[::2, ::2]
    filled, mask = fill_holes(sparse, 5, nearest_px=2, step=2.0)
    assert np.array_equal(filled, fill_holes(sparse, 5)[0], equal_nan=True)
    with pytest.raises(InputError, match="nearest_px"):
        fill_holes(sparse, 5, nearest_px=-1)
    with pytest.raises(InputError, match="step"):
        fill_holes(sparse, 5, nearest_px=2, step=float("nan"))


def _lower_median_reference(dem, size):
    """Per valid cell, the lower middle of the sorted valid values of its square."""
    from numpy.lib.stride_tricks import sliding_window_view

    half = size // 2
    padded = np.pad(np.where(np.isfinite(dem), dem, np.inf), half, constant_values=np.inf)
    window = np.sort(sliding_window_view(padded, (size, size)).reshape(dem.shape + (-1,)), axis=-1)
    count = np.isfinite(window).sum(axis=-1)
    out = np.take_along_axis(window, np.maximum(count - 1, 0)[..., None] // 2, axis=-1)[..., 0]
    return np.where(np.isfinite(dem), out, np.nan)


@pytest.mark.parametrize("size", [3, 5])
def test_median_filter_equals_the_median_of_each_cells_valid_neighbours(size):
    rng = np.random.default_rng(21)
    dem = 2150.0 + rng.normal(0.0, 3.0, (30, 40))
    dem[rng.random(dem.shape) < 0.2] = np.nan
    dem[5:12, 20:30] = np.nan
    out = median_filter(dem, size)
    assert np.array_equal(np.isnan(out), np.isnan(dem))
    assert np.nanmax(np.abs(out - _lower_median_reference(dem, size))) < 1e-3  # float32 relative to the mean


def test_median_filter_keeps_steps_and_planes_and_removes_noise():
    rng = np.random.default_rng(22)
    roof = _roof((60, 60))
    noisy = roof + rng.normal(0.0, 0.4, roof.shape)
    out = median_filter(noisy, 5)
    # The 12 m edge stays put: its cells lean by about the noise (0.4 m), no ramp.
    edge = (out - roof)[:, 27:33]
    assert np.abs(edge).max() < 2.0 and np.abs(edge.mean(axis=0)).max() < 0.5
    inner = np.s_[5:-5, [*range(5, 26), *range(34, 55)]]
    assert (out - roof)[inner].std() < 0.6 * (noisy - roof)[inner].std()
    _, slope = surface_grid(plane, (30, 30))
    assert np.max(np.abs(median_filter(slope, 5) - slope)[2:-2, 2:-2]) < 1e-3
    assert np.array_equal(median_filter(noisy, 0), noisy)
    with pytest.raises(InputError, match="size"):
        median_filter(noisy, 7)


# --- smooth ------------------------------------------------------------------


def test_smooth_keeps_planes_and_holes_and_reduces_noise():
    rng = np.random.default_rng(12)
    grid, truth = surface_grid(plane, (120, 120))
    dem = truth.copy()
    dem[60:70, 60:70] = np.nan
    assert np.array_equal(smooth(dem, 0), dem, equal_nan=True)
    out = smooth(dem, 2.0)
    assert np.array_equal(np.isnan(out), np.isnan(dem))
    inner = np.zeros(grid.shape, bool)
    inner[10:-10, 10:-10] = True
    inner[50:80, 50:80] = False  # cells whose window is cut by the hole lean one way
    assert np.max(np.abs(out[inner] - truth[inner])) < 1e-6
    constant = np.where(np.isnan(dem), np.nan, 2150.0)
    assert np.nanmax(np.abs(smooth(constant, 3.0) - 2150.0)) < 1e-9  # no pull towards 0 at holes or edges
    noise = rng.normal(0.0, 1.0, grid.shape)
    smoothed = smooth(noise, 2.0)[10:-10, 10:-10]
    # White noise through a Gaussian of sigma s keeps 1 / (2 sqrt(pi) s) of its std.
    assert smoothed.std() == pytest.approx(1 / (2 * math.sqrt(math.pi) * 2.0), rel=0.15)
    with pytest.raises(InputError, match="sigma"):
        smooth(dem, -1.0)


# --- make_dem and write_layers -----------------------------------------------


def _points_with_holes(seed=13):
    xyz = sample(plane, 60 * 60 * 40, 60.0, 60.0, seed=seed)
    col = np.floor(xyz[:, 0] - X0)
    row = np.floor(Y0 + 60.0 - xyz[:, 1])
    small = (row >= 10) & (row < 13) & (col >= 10) & (col < 13)
    large = (row >= 30) & (row < 50) & (col >= 30) & (col < 50)
    return xyz[~small & ~large], small, large


def test_make_dem_grids_fills_and_counts():
    xyz, _, _ = _points_with_holes()
    error = np.full(len(xyz), 0.25)
    product = make_dem(xyz, 1.0, DemConfig(fill_max_px=5, median_px=0), error=error, epsg=32633)
    assert isinstance(product, DemProduct)
    assert product.grid.shape == (60, 60) and product.grid.epsg == 32633
    expect = np.zeros((60, 60), np.uint8)
    expect[10:13, 10:13] = 1
    corners = (np.array([30, 30, 49, 49]), np.array([30, 49, 30, 49]))
    expect[corners] = 1  # the corner cells of the large hole, which no disc of 6 cells reaches
    assert np.array_equal(product.filled, expect)
    assert product.cells_filled == 9 + 4
    assert product.cells_valid == 60 * 60 - 400 + 4
    truth = plane(*product.grid.cell_centres())
    assert np.max(np.abs(product.dem[10:13, 10:13] - truth[10:13, 10:13])) < 0.05
    assert np.isnan(product.dem[30:50, 30:50]).sum() == 400 - 4
    assert product.count.sum() == len(xyz) and (product.count[10:13, 10:13] == 0).all()
    assert np.isnan(product.error[10:13, 10:13]).all()
    assert np.nanmax(np.abs(product.error - 0.25)) == 0.0
    assert product.dem.dtype == np.float32 and product.filled.dtype == np.uint8


def test_layers_decode_to_the_same_grid(tmp_path):
    xyz, _, _ = _points_with_holes(seed=14)
    product = make_dem(xyz, 1.0, DemConfig(fill_max_px=5, median_px=0, smooth_sigma=1.0),
                       error=np.abs(xyz[:, 2] - 2150.0) / 100, epsg=32633)
    paths = write_layers(tmp_path, product)
    assert sorted(p.name for p in paths.values()) == ["dem.tif", "dem_count.tif", "dem_error.tif", "dem_filled.tif"]
    outside = ~np.isfinite(product.dem)
    assert outside.any() and (~outside).any()
    nodata = {"dem": np.nan, "count": -1, "error": np.nan, "filled": 255}
    units = {"dem": "metre", "count": None, "error": "metre", "filled": None}
    for name, dtype in (("dem", np.float32), ("count", np.int32), ("error", np.float32), ("filled", np.uint8)):
        array, grid = read_geotiff(paths[name])
        assert grid == product.grid
        assert array.dtype == dtype
        expected = np.where(outside, nodata[name], getattr(product, name)) if name in ("count", "filled") \
            else getattr(product, name)
        assert np.array_equal(array, expected, equal_nan=True)
        with tifffile.TiffFile(paths[name]) as tif:
            tags = tif.pages[0].tags
            band = tags["GDAL_METADATA"].value
            assert '<Item name="DESCRIPTION" sample="0" role="description">' in band
            assert ('role="unittype">metre</Item>' in band) == (units[name] == "metre")
            assert tags["GDAL_NODATA"].value.strip("\x00") == ("nan" if name in ("dem", "error") else str(nodata[name]))


@pytest.mark.parametrize("angle", [0, 15, 30, 45, 60])
def test_a_turned_hole_loses_only_its_corners_whichever_way_it_is_turned(angle):
    """A 44 x 28 cell rectangular hole (wider than max_px), turned by ``angle``:
    what the disc opening fills is its four corners, rounded, about as much at
    every angle; a square opening filled nothing at 0 degrees and 144 cells,
    along axis-aligned stairs, from 30 degrees on."""
    n, a, b = 120, 44, 28
    rows, cols = np.mgrid[0:n, 0:n].astype(float)
    truth = 100 + 0.05 * cols + 0.02 * rows
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    along, across = c * (cols - n / 2) + s * (rows - n / 2), -s * (cols - n / 2) + c * (rows - n / 2)
    hole = (np.abs(along) <= a / 2) & (np.abs(across) <= b / 2)
    filled, mask = fill_holes(np.where(hole, np.nan, truth), 12)
    assert not (mask & ~hole).any() and 25 <= mask.sum() <= 50
    # Every filled cell lies near a corner of the rectangle, none along the middle of a side.
    corner_distance = np.hypot(a / 2 - np.abs(along), b / 2 - np.abs(across))
    assert corner_distance[mask].max() < 7.0  # the disc's radius (6.5 cells) and half a cell
    assert np.isnan(filled[hole & ~mask]).all()
