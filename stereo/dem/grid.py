"""From 3-D points to cells: the DEM lattice and the per-cell medians.

Owns :func:`grid_for_points` and :func:`grid_for_bounds` (a north-up
:class:`~stereo.io.geotiff.GeoGrid` over the points, or over their bounding
box, its edges on multiples of the resolution), :class:`Window` (a
rectangle of a grid's cells), :func:`cell_index` (the window's cell of each
point) and :func:`rasterize` (per cell of a grid or
of a window of it the point count, the median elevation and the median
per-point error, as a :class:`Raster`).

A point ``(x, y)`` falls in column ``floor((x - x_min) / res)`` and row
``floor((y_max - y) / res)`` (row 0 the northern edge), the cell whose outer
corner is ``(x_min + col res, y_max - row res)``; see
:mod:`stereo.io.geotiff` for the cell-centre convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stereo.errors import InputError, NotEnoughMatchesError
from stereo.geometry.checks import as_points
from stereo.io.geotiff import GeoGrid

# A grid larger than this many cells (0.8 GB for each float32 layer) comes
# from stray points or a resolution far too fine for the images, not from a
# survey of a few thousand pixels a side.
MAX_CELLS = 200_000_000


@dataclass(frozen=True)
class Raster:
    """Points binned into the cells of a grid.

    Attributes
    ----------
    dem : (height, width) float32 array
        Median elevation of the cell's points (metres), NaN where empty.
    count : (height, width) int32 array
        Number of points in the cell.
    error : (height, width) float32 array
        Median of the cell's per-point errors, NaN where empty or when no
        errors were given.
    """

    dem: np.ndarray
    count: np.ndarray
    error: np.ndarray


def _points(xyz) -> np.ndarray:
    xyz = as_points(xyz, "xyz", dim=3)
    if len(xyz) == 0:
        raise NotEnoughMatchesError("xyz: no 3-D points to put on a grid; at least one is needed")
    return xyz


@dataclass(frozen=True)
class Window:
    """The cells ``[row0, row0 + height) x [col0, col0 + width)`` of a grid."""

    row0: int
    col0: int
    height: int
    width: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    @property
    def slices(self) -> tuple[slice, slice]:
        """The window's cells of an array on the whole grid."""
        return slice(self.row0, self.row0 + self.height), slice(self.col0, self.col0 + self.width)

    @classmethod
    def of(cls, grid: GeoGrid) -> Window:
        """The whole of ``grid``."""
        return cls(0, 0, grid.height, grid.width)

    def grid(self, grid: GeoGrid) -> GeoGrid:
        """The window's cells as a grid of their own (``grid`` itself for the whole of it)."""
        if (self.row0, self.col0, self.height, self.width) == (0, 0, grid.height, grid.width):
            return grid
        return GeoGrid(grid.x_min + self.col0 * grid.resolution, grid.y_max - self.row0 * grid.resolution,
                       grid.resolution, self.width, self.height, grid.epsg)


def _lattice(lo, hi, resolution) -> tuple[float, float, float, int, int]:
    """``(x_min, y_max, resolution, width, height)`` of the grid over points
    spanning ``lo`` = (x, y) minima to ``hi`` = maxima."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, float, np.number)) \
            or not (math.isfinite(resolution) and resolution > 0):
        raise InputError(f"grid_for_points: resolution must be a positive number of metres, got {resolution!r}")
    res = float(resolution)
    x_min = math.floor(lo[0] / res) * res
    if x_min > lo[0]:  # the product rounded up past the point
        x_min -= res
    y_max = math.ceil(hi[1] / res) * res
    if y_max < hi[1]:
        y_max += res
    # The same expressions as rasterize's column and row of the extreme points.
    width = math.floor((hi[0] - x_min) / res) + 1
    height = math.floor((y_max - lo[1]) / res) + 1
    return x_min, y_max, res, width, height


def grid_shape(xyz, resolution: float) -> tuple[int, int]:
    """``(height, width)`` of :func:`grid_for_points`' grid, without making it."""
    xyz = _points(xyz)
    _, _, _, width, height = _lattice(xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0), resolution)
    return height, width


def grid_for_points(xyz, resolution: float, epsg: int | None = None, max_cells: int = MAX_CELLS) -> GeoGrid:
    """The north-up grid of ``resolution`` metres covering the points.

    Cell edges lie on integer multiples of ``resolution`` (``x_min`` and
    ``y_max`` are such multiples), so that grids of runs over the same area
    share one lattice and can be compared cell for cell. Every point falls in
    a cell under the rule of :func:`rasterize`.

    Parameters
    ----------
    xyz : (N, 3) array
        Finite world points (easting, northing, elevation), ``N >= 1``.
    resolution : float
        Cell side in metres, > 0.
    epsg : int or None
        EPSG code carried by the grid (``None``: a local metric frame).
    max_cells : int
        Refuse grids with more cells (points far outside the survey).

    Raises
    ------
    InputError
        For a bad resolution or a grid of more than ``max_cells`` cells.
    """
    xyz = _points(xyz)
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    return grid_for_bounds((lo[0], lo[1], hi[0], hi[1]), resolution, epsg, max_cells)


def grid_for_bounds(bounds, resolution: float, epsg: int | None = None, max_cells: int = MAX_CELLS) -> GeoGrid:
    """:func:`grid_for_points` of points whose extremes are ``bounds``
    ``(x_min, y_min, x_max, y_max)`` (finite, metres): the same grid, for
    points that are not held together (:class:`~stereo.io.pointstore.PointStore`)."""
    box = np.asarray(bounds, dtype=float)
    if box.shape != (4,) or not np.all(np.isfinite(box)) or box[2] < box[0] or box[3] < box[1]:
        raise InputError(f"grid_for_bounds: expected finite (x_min, y_min, x_max, y_max), got {bounds!r}")
    lo, hi = box[:2], box[2:]
    x_min, y_max, res, width, height = _lattice(lo, hi, resolution)
    if width * height > max_cells:
        raise InputError(
            f"grid_for_points: the points span {hi[0] - lo[0]:.6g} x {hi[1] - lo[1]:.6g} m, "
            f"{width} x {height} cells of {res:g} m, more than {max_cells}; remove the stray points "
            "or choose a coarser resolution"
        )
    return GeoGrid(x_min, y_max, res, width, height, epsg)


def cell_index(xyz: np.ndarray, grid: GeoGrid, window: Window) -> tuple[np.ndarray, np.ndarray]:
    """Flat index ``row * width + col`` in ``window`` of the points inside
    it, and the boolean mask of those points. The cell is the one of the
    whole grid, so that a window's cells hold exactly the points they hold
    in the grid, to the last bit of the arithmetic."""
    col = np.floor((xyz[:, 0] - grid.x_min) / grid.resolution) - window.col0
    row = np.floor((grid.y_max - xyz[:, 1]) / grid.resolution) - window.row0
    inside = (col >= 0) & (col < window.width) & (row >= 0) & (row < window.height)
    return row[inside].astype(np.int64) * window.width + col[inside].astype(np.int64), inside


def _sorted_within_cells(cell: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` ordered by ``(cell, value)``: the result of
    ``values[np.lexsort((values, cell))]``, about three times faster.

    The value's rank (one argsort of floats) and the cell combine into one
    exact int64 key ``cell * N + rank`` that a single integer sort orders;
    the rank is recovered from the key. Falls back to lexsort when the key
    would overflow.
    """
    n = len(values)
    by_value = np.argsort(values)
    if (int(cell.max()) + 1) * n >= 2**62:
        return values[np.lexsort((values, cell))]
    rank = np.empty(n, dtype=np.int64)
    rank[by_value] = np.arange(n, dtype=np.int64)
    key = np.sort(cell * n + rank)
    return values[by_value][key % n]


def _group_medians(cell: np.ndarray, values: np.ndarray, counts: np.ndarray, occupied: np.ndarray) -> np.ndarray:
    """Median of ``values`` per occupied cell (in cell order): the middle
    element of each cell's sorted run, the mean of the two middle ones for
    an even count."""
    ordered = _sorted_within_cells(cell, values)
    c = counts[occupied]
    start = np.cumsum(c) - c
    return 0.5 * (ordered[start + (c - 1) // 2] + ordered[start + c // 2])


def rasterize(xyz, grid: GeoGrid, error=None, window: Window | None = None) -> Raster:
    """Per-cell count, median elevation and median error of the points.

    Medians, not means, so that blunders among a cell's points (false
    matches) do not move its elevation. Points outside ``grid`` (or
    ``window``) are ignored.

    Parameters
    ----------
    xyz : (N, 3) array
        Finite world points (easting, northing, elevation), metres.
    grid : GeoGrid
        The cells, e.g. from :func:`grid_for_points`.
    error : (N,) array or None
        A finite per-point error (e.g. the ray-intersection distance, metres).
    window : Window or None
        The cells of ``grid`` to make (None: all); the raster has its shape.

    Returns
    -------
    Raster
    """
    xyz = _points(xyz)
    if error is not None:
        error = np.asarray(error, dtype=float)
        if error.shape != (len(xyz),):
            raise InputError(f"error: expected shape ({len(xyz)},) (one value per point), got {error.shape}")
        if not np.all(np.isfinite(error)):
            raise InputError(f"error: {int(np.count_nonzero(~np.isfinite(error)))} values are NaN or infinite")
    window = window or Window.of(grid)
    cell, inside = cell_index(xyz, grid, window)
    ncells = window.width * window.height
    counts = np.bincount(cell, minlength=ncells)
    occupied = counts > 0
    dem = np.full(ncells, np.nan, dtype=np.float32)
    err = np.full(ncells, np.nan, dtype=np.float32)
    if cell.size:
        dem[occupied] = _group_medians(cell, xyz[inside, 2], counts, occupied)
        if error is not None:
            err[occupied] = _group_medians(cell, error[inside], counts, occupied)
    return Raster(dem=dem.reshape(window.shape), count=counts.astype(np.int32).reshape(window.shape),
                  error=err.reshape(window.shape))
