"""The band along the images' edges that the DEM's fill covers: which cells, and what they get."""

import numpy as np

from stereo.config import DemConfig
from stereo.dem import fill_holes, make_dem
from stereo.dem.footprint import EDGE_BAND_PX, ViewFootprint


def nadir_camera(x0, y0, gsd=1.0):
    """An affine camera looking straight down: pixel (u, v) = ((x - x0), (y0 - y)) / gsd."""
    return np.array([[1.0 / gsd, 0.0, 0.0, -x0 / gsd], [0.0, -1.0 / gsd, 0.0, y0 / gsd], [0.0, 0.0, 0.0, 1.0]])


def test_the_band_is_where_two_images_see_the_ground_near_one_of_their_edges():
    # Two 200 px images over x 1000-1200 and 1050-1250 (y 5000 down to 4800), 1 m pixels.
    fp = ViewFootprint((nadir_camera(1000, 5000), nadir_camera(1050, 5000)), ((200, 200), (200, 200)))
    x = np.array([1030.0, 1052.0, 1100.0, 1195.0, 1199.4, 1210.0, 1120.0])
    y = np.array([4900.0, 4900.0, 4900.0, 4900.0, 4900.0, 4900.0, 4803.0])
    band = fp.edge_band(np.column_stack([x, y, np.zeros(len(x))]))
    # seen once; near the second's left edge; deep inside both; near the first's right edge; at its last
    # pixel; past it (seen once); near the bottom edge of both
    np.testing.assert_array_equal(band, [False, True, False, True, True, False, True])
    assert EDGE_BAND_PX < 20.0


def test_the_fill_reaches_cells_open_to_the_outside_only_where_told():
    dem = np.full((40, 40), np.nan)
    rows, cols = np.mgrid[0:40, 0:40]
    plane = 2.0 + 0.1 * cols + 0.05 * rows
    dem[:, :30] = plane[:, :30]  # data on the left, nothing beyond column 30
    plain, plain_mask = fill_holes(dem, 12)
    assert not plain_mask[:, 30:].any()  # open to the outside: the fill leaves it
    reach = np.zeros(dem.shape, bool)
    reach[:, 30:34] = True
    out, mask = fill_holes(dem, 12, reach=reach)
    np.testing.assert_array_equal(mask, reach)
    # the harmonic fill with a free edge continues the last column's values
    np.testing.assert_allclose(out[:, 30:34], np.repeat(plane[:, 29:30], 4, axis=1), atol=0.15)


def test_make_dem_fills_the_band_the_images_see_and_leaves_the_rest():
    rng = np.random.default_rng(3)
    # points over x 1000-1194 (matched to 6 px of the images' right edge), y 4810-5000, on a gentle plane;
    # the images see x 1000-1200, y 4800-5000
    xy = rng.uniform([1000.0, 4810.0], [1194.0, 5000.0], (60000, 2))
    z = 100.0 + 0.02 * (xy[:, 0] - 1000.0)
    xyz = np.column_stack([xy, z])
    fp = ViewFootprint((nadir_camera(1000, 5000), nadir_camera(1000, 5000)), ((200, 200), (200, 200)))
    cfg = DemConfig(median_px=0)
    without = make_dem(xyz, 1.0, cfg)
    with_band = make_dem(np.vstack([xyz, [[1250.0, 4900.0, 101.0]]]), 1.0, cfg, footprint=fp)
    g = with_band.grid
    cols = np.arange(g.width)
    x, _ = g.colrow_to_xy(cols, np.zeros(g.width, int))
    row = g.height // 2
    band = (x > 1194.0) & (x < 1199.0)  # inside both images (whose outer edge is at 1199.5) and within the band
    outside = x > 1200.5
    assert np.isfinite(with_band.dem[row, band]).all() and with_band.filled[row, band].all()
    assert not np.isfinite(with_band.dem[row, outside & (x < 1240)]).any()
    np.testing.assert_allclose(with_band.dem[row, band], 100.0 + 0.02 * 194.0, atol=0.25)
    assert without.cells_valid < with_band.cells_valid
    off = make_dem(np.vstack([xyz, [[1250.0, 4900.0, 101.0]]]), 1.0, DemConfig(median_px=0, edge_fill_px=0),
                   footprint=fp)
    assert not np.isfinite(off.dem[row, band]).any()  # dem.edge_fill_px: 0 turns it off
