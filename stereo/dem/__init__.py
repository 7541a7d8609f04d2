"""The elevation grid: 3-D world points to a north-up DEM and its layers.

:mod:`stereo.dem.grid` bins the points into cells (per-cell medians);
:mod:`stereo.dem.tin` interpolates the points' triangulation at cell centres;
:mod:`stereo.dem.layers` fills small holes, takes the triangles' planes on
slopes, filters, and writes the GeoTIFFs;
:mod:`stereo.dem.tiled` does it all tile by tile from an on-disk point store.
"""

from stereo.dem.grid import Raster, Window, grid_for_bounds, grid_for_points, rasterize
from stereo.dem.layers import (LAYER_FILES, DemProduct, fill_holes, make_dem, make_dem_window, median_filter, smooth,
                               write_layers)
from stereo.dem.tiled import TiledDem, make_dem_tiled

__all__ = [
    "LAYER_FILES",
    "DemProduct",
    "Raster",
    "TiledDem",
    "Window",
    "fill_holes",
    "grid_for_bounds",
    "grid_for_points",
    "make_dem",
    "make_dem_tiled",
    "make_dem_window",
    "median_filter",
    "rasterize",
    "smooth",
    "write_layers",
]
