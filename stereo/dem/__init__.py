"""The elevation grid: 3-D world points to a north-up DEM and its layers.

:mod:`stereo.dem.grid` bins the points into cells (per-cell medians);
:mod:`stereo.dem.layers` fills small holes, filters, and writes the GeoTIFFs.
"""

from stereo.dem.grid import Raster, grid_for_points, rasterize
from stereo.dem.layers import LAYER_FILES, DemProduct, fill_holes, make_dem, median_filter, smooth, write_layers

__all__ = [
    "LAYER_FILES",
    "DemProduct",
    "Raster",
    "fill_holes",
    "grid_for_points",
    "make_dem",
    "median_filter",
    "rasterize",
    "smooth",
    "write_layers",
]
