"""The DEM stage: grid the points, fill small holes, filter, write the layers.

Owns :func:`fill_holes` (the narrow gaps: edge-keeping values next to the
data, harmonic interpolation beyond), :func:`edge_reach` (the band along
the images' edges that no correlation window fits, filled too; which cells
the images see is :mod:`stereo.dem.footprint`'s), :func:`planar_on_slopes` (the
triangulation's planes in place of both on slopes), :func:`median_filter`
(NaN-aware), :func:`smooth` (NaN-aware Gaussian smoothing), :func:`make_dem`
(the whole stage, giving a :class:`DemProduct`; the stage on a window of the
grid is :func:`make_dem_window`, its fill and filters :func:`fill_dem` and
:func:`filter_dem`) and :func:`write_layers` (its four GeoTIFFs on one grid,
as :func:`layer_arrays` and :func:`layer_specs` give them). The
points-to-cells step is :mod:`stereo.dem.grid`, the triangulation
:mod:`stereo.dem.tin`, the error layer :mod:`stereo.dem.uncertainty`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.linalg import cg, spsolve

from stereo.config import DemConfig
from stereo.dem.footprint import ViewFootprint
from stereo.dem.grid import Window, cell_index, grid_for_points, rasterize
from stereo.dem.tin import tin_at_centres
from stereo.dem.uncertainty import error_layer
from stereo.errors import InputError
from stereo.io.geotiff import GeoGrid, write_geotiff

# dem_filled.tif's value of a cell whose elevation is that of a pair's fill
# points alone (stereo.match.dense.fill_points): measured, but by the less
# precise matches beside failed grid points, which err several times more than
# the grid's (scripts/compare_runs.py scores such added cells); a user masks
# them with this value, a reader that takes the layer as a flag takes them as
# filled.
FILL_POINTS_ONLY = 2
# ... and of a cell filled by interpolation (fill_holes, the edge band).
INTERPOLATED = 1

LAYER_FILES = {
    "dem": "dem.tif",
    "count": "dem_count.tif",
    "error": "dem_error.tif",
    "filled": "dem_filled.tif",
}

# Relative residual of the conjugate-gradient fill, on elevations taken
# relative to their mean (so the tolerance is on relief, not on altitude).
# 1e-4 keeps the fill of the sample pairs' DEMs (``sample_pairs/hills`` has
# the most filled cells) within millimetres of the converged fill, far below
# the matches' noise, in much less time than 1e-6.
_CG_RTOL = 1e-4
# Gaps at most a few cells wide converge in tens of iterations, even for
# millions of unknowns.
_CG_MAX_ITERS = 2000

# make_dem's gaps within this many cells of a measured one, beside a step,
# take edge-keeping values (fill_holes' nearest_px and step); the matches of a
# grid step of two pixels leave most cells at a ground sampling of one pixel
# empty, each within two cells of a point. A step: the nearest values of the
# square around the cell span more than STEP_CELLS cell sides of height.
NEAREST_PX = 2
STEP_CELLS = 2.0
# Where the ground slopes more than TIN_MIN_SLOPE (m/m, the gradient of the
# filled grid smoothed over TIN_SLOPE_SIGMA cells), a cell of at most
# TIN_MAX_COUNT points takes the elevation of the points' triangulation at its
# centre (planar_on_slopes); triangles steeper than TIN_MAX_SLOPE are walls,
# not ground: the cells they cover and their neighbours keep the fill.
# scripts/bench_corpus.py decides the four (figures in BENCHMARKS.md).
TIN_MIN_SLOPE = 0.3
TIN_SLOPE_SIGMA = 2.0
TIN_MAX_SLOPE = 5.0
TIN_MAX_COUNT = 2
# The points within this many cells of such a cell are triangulated: the
# triangles over a cell's centre are those of all the points' triangulation
# but where a wide gap lies within this reach.
TIN_POINT_MARGIN = 4
# The median filter of those cells is taken of the grid less its trend, the
# grid smoothed over this many cells (filter_dem; scripts/bench_corpus.py).
MEDIAN_TREND_SIGMA = 2.0
MEDIAN_SIZES = (0, 3, 5)  # the sizes median_filter takes (OpenCV's float median has 3 and 5)


@dataclass(frozen=True)
class DemProduct:
    """The elevation grid and its companion layers, all on ``grid``.

    Attributes
    ----------
    grid : GeoGrid
    dem : (height, width) float32 array
        Elevation (metres), NaN where unknown.
    count : (height, width) int32 array
        Points per cell (0 for empty and filled cells).
    error : (height, width) float32 array
        Predicted 1-sigma height uncertainty of the cell's elevation
        (metres, :func:`~stereo.dem.uncertainty.error_layer`), NaN where the
        DEM has no elevation.
    filled : (height, width) uint8 array
        :data:`INTERPOLATED` where the elevation was interpolated by :func:`fill_holes`,
        :data:`FILL_POINTS_ONLY` where it is the median of a pair's fill
        points alone (:func:`in_empty_cells`), 0 where grid matches measured it.
    cells_valid : int
        Cells with an elevation (measured or filled).
    cells_filled : int
        Cells filled by interpolation.
    cells_fill_points : int
        Cells measured by fill points alone (:data:`FILL_POINTS_ONLY`).
    """

    grid: GeoGrid
    dem: np.ndarray
    count: np.ndarray
    error: np.ndarray
    filled: np.ndarray
    cells_valid: int
    cells_filled: int
    cells_fill_points: int = 0


def _as_grid_array(dem, name: str) -> np.ndarray:
    arr = np.asarray(dem)
    if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.floating):
        raise InputError(f"{name}: expected a 2-D float array (NaN = no data), got {arr.dtype} of shape {arr.shape}")
    return arr


def _disc(side: int) -> np.ndarray:
    """A ``side`` x ``side`` uint8 disc: the cells whose centre lies within
    ``side / 2`` of the square's centre. Symmetric under every flip and
    quarter turn; OpenCV's elliptic element (``MORPH_ELLIPSE``) is not, and
    ends in one-cell tips at its top and bottom that poke into one-cell gaps
    between points, leaving them empty along the footprint's edge."""
    offset = np.arange(side) - (side - 1) / 2
    return (np.hypot(*np.meshgrid(offset, offset)) <= side / 2).astype(np.uint8)


def _wide_empty(empty: np.ndarray, side: int) -> np.ndarray:
    """The cells of ``empty`` that lie in some disc of ``side`` cells across
    (:func:`_disc`) of empty cells, the grid's exterior counting as empty:
    the morphological opening of ``empty`` by that disc (OpenCV erosion then
    dilation with mirrored anchors, on a copy padded by ``side`` so that
    discs reaching out of the grid count). A disc, not a square, so that
    what stays empty does not depend on how a hole is turned: a square
    opening leaves axis-aligned corners and stairs in a rotated hole."""
    kernel = _disc(side)
    anchor = side // 2
    padded = cv2.copyMakeBorder(empty.astype(np.uint8), side, side, side, side, cv2.BORDER_CONSTANT, value=1)
    fits = cv2.erode(padded, kernel, anchor=(anchor, anchor), borderType=cv2.BORDER_CONSTANT, borderValue=1)
    mirrored = side - 1 - anchor
    opened = cv2.dilate(fits, kernel, anchor=(mirrored, mirrored), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return opened[side:-side, side:-side].astype(bool)


def _neighbours(idx: np.ndarray, shape: tuple[int, int]):
    """For flat cell indices ``idx``: per 4-neighbour direction, the
    neighbour's flat index and whether it lies inside the grid."""
    h, w = shape
    row, col = np.divmod(idx, w)
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        r, c = row + dr, col + dc
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        yield np.where(inside, r * w + c, 0), inside


def _smooth_guess(values: np.ndarray, known: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    """Flat start for the solver: the Gaussian-weighted mean of the known
    cells around each cell (normalised convolution); it cuts the conjugate
    gradient iterations several times over."""
    weight = cv2.GaussianBlur(known.astype(np.float32), (0, 0), sigma)
    total = cv2.GaussianBlur(np.where(known, values, 0.0).astype(np.float32), (0, 0), sigma)
    mean = float(values[known].mean())
    with np.errstate(divide="ignore", invalid="ignore"):
        guess = np.where(weight > 1e-6, total / weight, mean)
    return guess.astype(np.float64).ravel()


def _harmonic_fill(values: np.ndarray, unknown: np.ndarray) -> np.ndarray:
    """Solve the discrete Laplace equation on the ``unknown`` cells: each
    becomes the mean of its 4-neighbours, finite neighbours fixed (Dirichlet),
    NaN neighbours that are not unknown and the grid's exterior left out
    (a zero normal gradient, Neumann). One sparse symmetric positive definite
    system for every hole, solved by Jacobi-preconditioned conjugate
    gradients (each unknown is a few cells from data, so it converges in
    tens of iterations even for millions of cells), or directly should it
    not converge. Every 4-connected
    component of ``unknown`` must touch a finite cell.

    Between data on all sides a harmonic fill reproduces planes exactly and
    obeys the maximum principle: a noisy rim cannot make it overshoot, where
    a biharmonic fill extrapolates the noise. On smooth synthetic relief with
    small square holes, scikit-image's ``inpaint_biharmonic`` fits a clean rim
    better, but with noise on the cells as in a matched DEM it errs more than
    the harmonic fill, so the harmonic fill is used.
    """
    flat = values.ravel()
    known = np.isfinite(flat)
    ref = float(np.mean(flat[known]))
    idx = np.flatnonzero(unknown)
    n = idx.size
    number = np.full(flat.size, -1, dtype=np.int64)
    number[idx] = np.arange(n)
    diagonal = np.zeros(n)
    rhs = np.zeros(n)
    rows, cols = [np.arange(n)], [np.arange(n)]  # the diagonal first, its values filled below
    for nb, inside in _neighbours(idx, values.shape):
        j = np.where(inside, number[nb], -1)
        fixed = inside & known[nb]
        diagonal += (j >= 0) | fixed
        rhs[fixed] += flat[nb[fixed]] - ref
        rows.append(np.flatnonzero(j >= 0))
        cols.append(j[j >= 0])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    data = np.concatenate([diagonal, np.full(rows.size - n, -1.0)])
    A = sparse.csr_array((data, (rows, cols)), shape=(n, n))
    x, info = cg(A, rhs, x0=_smooth_guess(values, known.reshape(values.shape))[idx] - ref, rtol=_CG_RTOL,
                 atol=0.0, M=sparse.diags_array(1.0 / diagonal), maxiter=_CG_MAX_ITERS)
    if info != 0:  # not converged (never seen): solve directly
        x = spsolve(A.tocsc(), rhs)
    out = values.astype(np.float64, copy=True)
    out.ravel()[idx] = x + ref
    return out


def fill_holes(dem, max_px: int, nearest_px: int = 0, step: float = 0.0, reach: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Fill the gaps of ``dem`` that are at most ``max_px`` cells wide, and
    the empty cells of ``reach`` (bool, the grid's shape) however wide.

    An empty (NaN) cell stays empty when it lies in a disc of ``max_px + 1``
    cells across of empty cells, the grid's exterior counting as empty (the
    morphological opening of the empty cells by that disc): wide holes and
    the outside of the data's footprint, which always hold such discs, stay
    NaN; every other empty cell is filled. So a hole is filled exactly when
    no such disc fits in it (strips up to ``max_px`` cells wide of any
    length, round holes up to ``max_px`` across), the corners of a wider
    hole are rounded off whichever way it is turned (a square would leave
    axis-aligned corners in a rotated hole). The gaps between points sparser
    than the cells are filled too: they all connect to the outside and would
    never be filled by a rule on enclosed holes. Indentations of the footprint (and notches at the
    grid edge) narrower than ``max_px + 1`` cells are filled too, with a zero
    normal gradient where they open onto the wide region; no value leaves
    the range of its neighbours (the maximum principle), but there the error
    grows to about the slope times the indentation's depth. Gaps with no
    4-connected path to a valid cell stay NaN. ``max_px = 0`` fills nothing.

    Filling only enclosed holes (NaN regions not touching the grid border)
    fills nothing once points are sparser than the cells (as on
    ``sample_pairs/quick``, whose cells are wider than its matches' spacing):
    the DEM then covers a small part of the truth's footprint, where this
    rule covers most of it at the same error (``scripts/bench_run.py``
    scores the completeness; figures in BENCHMARKS.md).

    The values come from :func:`_harmonic_fill`. 002 section 3 fills the
    missing points of its terrain model by "Rayleigh interpolation" without
    defining it; the harmonic fill minimises the Dirichlet energy of the
    surface (Rayleigh's principle), which is our reading of the phrase, not
    the paper's statement.

    Except beside a step, within ``nearest_px`` cells (Euclidean, to half a
    cell) of a valid cell: there a gap cell takes the median, over the
    ``(2 nearest_px + 1)``-square around it, of the grid filled by nearest
    valid cells, when that square's nearest values span more than ``step``
    (elevation units). A harmonic fill across a roof's edge makes a ramp
    from the roof down to the ground, which the median of the nearest
    values does not: each cell takes one side's height. On slopes the
    harmonic fill is the better one (it keeps planes; the nearest values
    make stairs), hence the step test, applied only beside steps: on
    ``sample_pairs/urban`` (roofs and walls) these values lower the DEM's
    NMAD, most near the steps, and on the smooth ``hills`` they would cost
    accuracy if used at every cell near the data. The harmonic cells beyond
    take these as their rim. The span alone cannot tell a step from a slope
    steeper than ``step`` over the square, so on steep ridges and cliffs
    (``stereo synth --terrain mountain``) the values cost a little accuracy;
    a test on the largest jump between neighbours does not help there,
    since a slope's stairs pass it where the square is cut by the grid's
    edge or a wide hole. The defaults are chosen on ``scripts/bench_run.py``'s
    pairs (urban, hills, the Pleiades pair); its figures are in BENCHMARKS.md.

    Parameters
    ----------
    dem : (height, width) float array
        NaN = no data.
    max_px : int
        Widest gap filled, in cells.
    nearest_px : int
        Reach of the edge-keeping values, in cells; 0: harmonic everywhere.
    step : float
        Least span of the nearest values, in elevation units, that calls
        for them.
    reach : (height, width) bool array or None
        Empty cells filled even where they lie in a wide hole or outside the
        footprint (the band along the images' edges that the windows do not
        fit, :func:`edge_reach`), when connected to a valid cell through
        cells that are filled.

    Returns
    -------
    filled_dem : (height, width) array of dem's dtype
    filled_mask : (height, width) bool array
        True exactly at the cells that were filled.
    """
    dem = _as_grid_array(dem, "fill_holes: dem")
    if isinstance(max_px, bool) or not isinstance(max_px, (int, np.integer)) or max_px < 0:
        raise InputError(f"fill_holes: max_px must be an integer >= 0, got {max_px!r}")
    if isinstance(nearest_px, bool) or not isinstance(nearest_px, (int, np.integer)) or nearest_px < 0:
        raise InputError(f"fill_holes: nearest_px must be an integer >= 0, got {nearest_px!r}")
    if isinstance(step, bool) or not isinstance(step, (int, float, np.number)) \
            or not (math.isfinite(step) and step >= 0):
        raise InputError(f"fill_holes: step must be a number >= 0, got {step!r}")
    empty = ~np.isfinite(dem)
    none = np.zeros(dem.shape, dtype=bool)
    if (max_px == 0 and reach is None) or not empty.any() or empty.all():
        return dem.copy(), none
    gap = empty & ~_wide_empty(empty, int(max_px) + 1)
    if reach is not None:
        gap |= empty & np.asarray(reach, bool)
    # Only gaps that reach a valid cell have a value to take.
    labels, n = ndimage.label(gap)
    anchored = np.zeros(n + 1, dtype=bool)
    anchored[labels[gap & ndimage.binary_dilation(~empty)]] = True
    mask = anchored[labels]
    if not mask.any():
        return dem.copy(), none
    out = dem.copy()
    harmonic = mask
    if nearest_px > 0:
        near, values = _nearest_median(dem, nearest_px, step)
        near &= mask
        out[near] = values[near]
        harmonic = mask & ~near
    if harmonic.any():
        out = _harmonic_fill(out, harmonic).astype(dem.dtype)
    return out, mask


def _nearest_median(dem: np.ndarray, reach: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    """The empty cells within ``reach`` cells of a valid one whose
    ``(2 reach + 1)``-square spans more than ``step`` once ``dem`` is filled
    by the nearest valid cells (OpenCV's labelled distance transform), and
    per cell the median over that square of the filled grid."""
    valid = np.isfinite(dem)
    distance, label = cv2.distanceTransformWithLabels((~valid).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                                      labelType=cv2.DIST_LABEL_PIXEL)
    value_of = np.zeros(int(label.max()) + 1, np.float32)
    value_of[label[valid]] = dem[valid]
    nearest = value_of[label]
    # Elevations relative to their mean: float32 keeps millimetres there.
    ref = float(dem[valid].mean())
    nearest -= np.float32(ref)
    square = np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)
    span = cv2.dilate(nearest, square) - cv2.erode(nearest, square)
    near = ~valid & (distance <= reach + 0.5) & (span > step)
    return near, cv2.medianBlur(nearest, 2 * reach + 1).astype(np.float64) + ref


def planar_on_slopes(dem: np.ndarray, count: np.ndarray, xyz: np.ndarray, grid: GeoGrid, window: Window,
                     max_px: int) -> tuple[np.ndarray, np.ndarray]:
    """``dem`` (the window's filled grid of per-cell medians, ``count``
    points per cell) with the valid cells on slopes steeper than
    :data:`TIN_MIN_SLOPE` that hold at most :data:`TIN_MAX_COUNT` points set
    to the elevation at their centre of the Delaunay triangulation of the
    points ``xyz`` (:func:`stereo.dem.tin.tin_at_centres`, triangles with
    edges up to the widest filled gap, ``2 (max_px + 1)`` cells, and slopes
    up to :data:`TIN_MAX_SLOPE`), but for the cells within one of a steeper
    triangle (a wall); and the bool mask of the cells it set.

    A cell's few points lie anywhere in it, up to the slope times half a
    cell off its centre's elevation, and the harmonic fill between them
    keeps each one's offset as a dimple around it: on the steep scenes of
    ``scripts/bench_corpus.py``, the exact matches (the truth's) gridded
    this way have about half the height error of the matched DEM. The
    triangles' planes pass through the points, so a slope costs them
    nothing. On flatter ground the offsets are below the matches' noise,
    which the harmonic fill averages over more points than a triangle's
    three; and beside walls the triangles that bridge a step make ramps, and
    those beside it spread the matches that blend the roof with the ground,
    where the fill's edge-keeping values (:func:`fill_holes`) take one side
    and vote the blends out: there the fill stays."""
    none = np.zeros(dem.shape, bool)
    if max_px == 0 or not np.isfinite(dem).any():
        return dem, none
    gy, gx = np.gradient(smooth(dem, TIN_SLOPE_SIGMA).astype(np.float64), grid.resolution)
    with np.errstate(invalid="ignore"):
        sloped = (np.hypot(gx, gy) > TIN_MIN_SLOPE) & (count <= TIN_MAX_COUNT)
    if not sloped.any():
        return dem, none
    # Only the points near those cells are triangulated (the triangulation
    # takes most of the stage's time; flat ground needs none of it).
    side = 2 * TIN_POINT_MARGIN + 1
    near = cv2.dilate(sloped.astype(np.uint8), np.ones((side, side), np.uint8)).astype(bool)
    cell, inside = cell_index(xyz, grid, window)
    pick = np.flatnonzero(inside)[near.ravel()[cell]]
    tin, walls = tin_at_centres(xyz[pick], grid, window, 2.0 * (max_px + 1), TIN_MAX_SLOPE)
    beside_walls = cv2.dilate(walls.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    use = sloped & ~beside_walls & np.isfinite(tin) & np.isfinite(dem)
    return np.where(use, tin, dem).astype(dem.dtype), use


def median_filter(dem, size: int) -> np.ndarray:
    """NaN-aware median filter: each valid cell becomes the median of the
    valid cells of the ``size``-square around it (the lower of the two middle
    values for an even count); NaN cells stay NaN. ``size`` is 0 (a copy),
    3 or 5.

    A median keeps steps (a roof's edge stays where it is, at full height)
    and planes, and removes the matches' cell-to-cell noise: on every pair of
    ``scripts/bench_run.py`` (urban most, then hills and the Pleiades pair)
    the 5-cell median gives a lower DEM NMAD than none or 3 cells (figures in
    BENCHMARKS.md).
    """
    dem = _as_grid_array(dem, "median_filter: dem")
    if isinstance(size, bool) or size not in MEDIAN_SIZES:
        raise InputError(f"median_filter: size must be one of {', '.join(map(str, MEDIAN_SIZES))}, got {size!r}")
    valid = np.isfinite(dem)
    if size == 0 or not valid.any():
        return dem.copy()
    ref = float(dem[valid].mean())
    relative = np.where(valid, dem - ref, 0.0).astype(np.float32)
    out = cv2.medianBlur(relative, size).astype(np.float64)
    # Cells whose square holds an empty cell or leaves the grid: the median of
    # their valid cells, taken exactly (a thin rim around the holes).
    half = size // 2
    cut = cv2.dilate((~valid).astype(np.uint8), np.ones((size, size), np.uint8), borderType=cv2.BORDER_CONSTANT,
                     borderValue=1).astype(bool) & valid
    rows, cols = np.nonzero(cut)
    padded = np.pad(np.where(valid, relative, np.inf), half, constant_values=np.inf)
    dr, dc = np.mgrid[0:size, 0:size]
    window = np.sort(padded[rows[:, None] + dr.ravel(), cols[:, None] + dc.ravel()], axis=1)
    count = np.isfinite(window).sum(axis=1)
    out[rows, cols] = window[np.arange(len(rows)), (count - 1) // 2]
    out[~valid] = np.nan
    return (out + ref).astype(dem.dtype)


def smooth(dem, sigma: float) -> np.ndarray:
    """NaN-aware Gaussian smoothing by normalised convolution.

    Each valid cell becomes the Gaussian-weighted mean of the valid cells
    around it (weights renormalised over the valid ones, so holes and the
    grid edge do not pull it down); NaN cells stay NaN. ``sigma`` is in
    cells; ``0`` returns a copy.
    """
    dem = _as_grid_array(dem, "smooth: dem")
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float, np.number)) \
            or not (math.isfinite(sigma) and sigma >= 0):
        raise InputError(f"smooth: sigma must be a number of cells >= 0, got {sigma!r}")
    if sigma == 0:
        return dem.copy()
    valid = np.isfinite(dem)
    if not valid.any():
        return dem.copy()
    # Elevations relative to their mean keep the weighted sums well scaled.
    ref = float(np.mean(dem[valid]))
    num = ndimage.gaussian_filter(np.where(valid, dem - ref, 0.0), sigma, mode="constant")
    den = ndimage.gaussian_filter(valid.astype(np.float64), sigma, mode="constant")
    out = np.full(dem.shape, np.nan)
    out[valid] = num[valid] / den[valid] + ref
    return out.astype(dem.dtype)


def edge_reach(dem: np.ndarray, grid: GeoGrid, footprint: ViewFootprint | None, cells: int, max_px: int
               ) -> np.ndarray | None:
    """The empty cells of ``dem`` (on ``grid``) within ``cells`` of a valid
    one that the images see but the correlation windows cannot match, at
    the height of the nearest valid cell
    (:meth:`~stereo.dem.footprint.ViewFootprint.edge_band`), among those
    that the fill of gaps up to ``max_px`` cells wide leaves (only they are
    projected: the others are most of a sparse grid's cells); None without a
    ``footprint`` or with ``cells`` 0.

    The band is half a window wide, about as many cells as pixels at the
    usual cell of one ground sample (the default of ``dem.edge_fill_px``).
    On ``scripts/bench_corpus.py``'s scenes it raised the completeness of
    nearly every scene, most the easy ones that were short of OpenCV's only
    there, for about a percent of their NMAD (figures in BENCHMARKS.md)."""
    empty = ~np.isfinite(dem)
    if footprint is None or cells == 0 or not empty.any() or empty.all():
        return None
    distance, (ri, ci) = ndimage.distance_transform_edt(empty, return_indices=True)
    rows, cols = np.nonzero(_wide_empty(empty, max_px + 1) & (distance <= cells))
    reach = np.zeros(dem.shape, bool)
    if len(rows):
        x, y = grid.colrow_to_xy(cols, rows)
        reach[rows, cols] = footprint.edge_band(np.column_stack([x, y, dem[ri[rows, cols], ci[rows, cols]]]))
    return reach


def fill_dem(dem, resolution: float, max_px: int, reach: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fill_holes` as the DEM stage runs it on a grid of
    ``resolution`` metres: edge-keeping values within :data:`NEAREST_PX`
    cells of the data beside steps of more than :data:`STEP_CELLS` cell
    sides, and the cells of ``reach`` (:func:`edge_reach`) filled too."""
    return fill_holes(dem, max_px, NEAREST_PX, STEP_CELLS * resolution, reach)


def filter_dem(dem, median_px: int, smooth_sigma: float, planar: np.ndarray | None = None) -> np.ndarray:
    """The DEM stage's filters of a filled grid: :func:`median_filter`, then
    :func:`smooth`; float32.

    At the cells whose whole median square is ``planar`` (the cells
    :func:`planar_on_slopes` set), the median is taken of the grid less
    its trend (the grid smoothed over :data:`MEDIAN_TREND_SIGMA` cells,
    :func:`smooth`), and the trend added back: on a slope that curves, the
    median of the heights cuts the ridges and fills the valleys, the median
    of what is left once the curve is taken off removes the noise only.
    Elsewhere the trend would carry a step's smear into the median, which
    keeps steps as they are; a square reaching one cell past the planar ones
    cost the towns of ``scripts/bench_corpus.py`` up to 1 % of their NMAD."""
    plain = median_filter(dem, median_px)
    if planar is not None and median_px:
        inner = cv2.erode(planar.astype(np.uint8), np.ones((median_px, median_px), np.uint8)).astype(bool)
        if inner.any():
            trend = smooth(dem, MEDIAN_TREND_SIGMA)
            plain = np.where(inner, trend + median_filter(dem - trend, median_px), plain)
    return smooth(plain, smooth_sigma).astype(np.float32)


def in_empty_cells(xyz: np.ndarray, fill: np.ndarray, grid: GeoGrid, window: Window
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool: of the points ``xyz``, those to grid on the cells
    ``window`` of ``grid``: every one not ``fill`` (N,), and the ``fill``
    points in the cells none of the others falls in; and the window's cells
    (its shape, bool) that those fill points take.

    A pair's fill points (:func:`stereo.match.dense.fill_points`) are less
    precise than its grid's matches: a cell the grid measures keeps the
    grid's heights alone, and the fill points take the holes, narrowing
    them until the fill bridges them. As a second tier instead (``reliable``:
    the grid's matches gridded and filled first) they err as much on the
    corpus of ``scripts/bench_corpus.py``, and the DEM stage, made twice,
    takes longer (``scripts/bench_run.py``'s Pleiades pair)."""
    cell, inside = cell_index(xyz, grid, window)
    index = np.full(len(xyz), -1, np.int64)
    index[inside] = cell
    taken = np.zeros(window.width * window.height + 1, bool)
    taken[index[~fill & inside]] = True
    alone = fill & inside & ~taken[index]
    cells = np.zeros(window.width * window.height, bool)
    cells[index[alone]] = True
    return ~fill | alone, cells.reshape(window.shape)


def make_dem(xyz, resolution: float, dem: DemConfig | None = None, *, sigma=None, orientation_sigma: float = 0.0,
             reliable=None, fill=None, epsg: int | None = None, footprint: ViewFootprint | None = None) -> DemProduct:
    """The DEM stage: :func:`~stereo.dem.grid.grid_for_points`, then
    :func:`make_dem_window` over the whole grid.

    Parameters
    ----------
    xyz : (N, 3) array
        Finite world points, metres.
    resolution : float
        Cell side, metres.
    dem : DemConfig or None
        ``fill_max_px``, ``median_px`` and ``smooth_sigma`` (None: the
        defaults); its ``resolution`` is the caller's to resolve.
    sigma, orientation_sigma, reliable, fill, footprint
        As for :func:`make_dem_window`.
    epsg : int or None
        CRS of the grid.
    """
    xyz = np.asarray(xyz)
    grid = grid_for_points(xyz, resolution, epsg)
    return make_dem_window(xyz, grid, Window.of(grid), dem, sigma=sigma, orientation_sigma=orientation_sigma,
                           reliable=reliable, fill=fill, footprint=footprint)


def make_dem_window(xyz, grid: GeoGrid, window: Window, dem: DemConfig | None = None, *, sigma=None,
                    orientation_sigma: float = 0.0, reliable=None, fill=None, footprint: ViewFootprint | None = None
                    ) -> DemProduct:
    """The DEM stage on the cells ``window`` of ``grid``:
    :func:`~stereo.dem.grid.rasterize` (per-cell medians), :func:`fill_dem`,
    :func:`~stereo.dem.uncertainty.error_layer` and :func:`filter_dem`, with
    the ``dem`` section's fill and filters; points outside the window are
    left out. :func:`make_dem` runs it on the whole grid,
    :func:`stereo.dem.tiled.make_dem_tiled` on tiles with a halo; the
    window's edge is the grid's edge to every step (the fill's opening
    counts what lies beyond as empty, the filters leave it out).

    With ``reliable``, the DEM is made of points of two reliabilities (the
    confirmed triples of three views, 002 section 4): both the reliable
    points and all the points are gridded and their holes filled on one grid
    (over all the points); a cell takes the reliable points' elevation
    (measured or filled) where it has one, else that of all the points
    together. The count, error and filled layers follow the elevation they
    go with; the median filter and the smoothing act on the merged grid. The
    two-view points lie where one view is occluded or the matchings
    disagree: mixed in with the triples they cost accuracy, left out they
    cost completeness (``scripts/bench_run.py``'s triplets decide it).

    Parameters
    ----------
    xyz : (N, 3) array
        Finite world points, metres (any number, none in the window too).
    grid : GeoGrid
        The grid whose cells the points fall in (:func:`~stereo.dem.grid.rasterize`).
    window : Window
        The cells made; the product lies on their grid.
    dem : DemConfig or None
        ``fill_max_px``, ``median_px`` and ``smooth_sigma`` (None: the defaults).
    sigma : (N,) array or None
        Per-point 1-sigma height uncertainty (metres,
        :func:`~stereo.recon.points.height_sigma`), which the error layer
        starts from (None: the layer has the spread and fill terms only).
    orientation_sigma : float
        The GCPs' residual in height (metres), the error layer's orientation
        term (:func:`~stereo.dem.uncertainty.error_terms`).
    reliable : (N,) bool array or None
        The points gridded first; None (or all true): every point alike.
    fill : (N,) bool array or None
        Points that enter only the cells none of the others falls in (a
        pair's fill points, :func:`in_empty_cells`); None: none.
    footprint : ViewFootprint or None
        The run's cameras and images: the fill also covers the band along
        the images' edges that they see and the windows cannot match, up to
        ``dem.edge_fill_px`` cells from the data (:func:`edge_reach`); None: not.
    """
    dem = dem or DemConfig()
    xyz = np.asarray(xyz)
    fill_only = np.zeros(window.shape, bool)
    if fill is not None and np.any(fill):
        use, fill_only = in_empty_cells(xyz, np.asarray(fill, bool), grid, window)
        xyz = xyz[use]
        sigma = None if sigma is None else np.asarray(sigma)[use]
        reliable = None if reliable is None else np.asarray(reliable)[use]

    def layers(subset: np.ndarray | None) -> tuple[np.ndarray, ...]:
        """Elevation (filled), count, error, filled mask and planar mask (:func:`planar_on_slopes`) of
        ``subset``'s points (None: all)."""
        if len(xyz) == 0 or (subset is not None and not subset.any()):
            return (np.full(window.shape, np.nan), np.zeros(window.shape, np.int32),
                    np.full(window.shape, np.nan, np.float32), np.zeros(window.shape, bool),
                    np.zeros(window.shape, bool))
        raster = (rasterize(xyz, grid, sigma, window) if subset is None
                  else rasterize(xyz[subset], grid, None if sigma is None else np.asarray(sigma)[subset], window))
        reach = edge_reach(raster.dem, window.grid(grid), footprint, dem.edge_fill_px, dem.fill_max_px)
        filled_dem, filled = fill_dem(raster.dem, grid.resolution, dem.fill_max_px, reach)
        filled_dem, planar = planar_on_slopes(filled_dem, raster.count, xyz if subset is None else xyz[subset], grid,
                                              window, dem.fill_max_px)
        err = error_layer(raster.dem, raster.error, np.isfinite(filled_dem), orientation_sigma)
        return filled_dem, raster.count, err, filled, planar

    every = layers(None)
    if reliable is not None and not np.all(reliable):
        first = layers(np.asarray(reliable, bool))
        use_first = np.isfinite(first[0])
        every = tuple(np.where(use_first, a, b) for a, b in zip(first, every))
    elevation, count, err, filled, planar = every
    elevation = filter_dem(elevation, dem.median_px, dem.smooth_sigma, planar)
    filled = np.where(fill_only & np.isfinite(elevation), FILL_POINTS_ONLY, filled.astype(np.uint8))
    return DemProduct(
        grid=window.grid(grid), dem=elevation, count=count.astype(np.int32),
        error=err.astype(np.float32), filled=filled.astype(np.uint8),
        cells_valid=int(np.count_nonzero(np.isfinite(elevation))),
        cells_filled=int(np.count_nonzero(filled == INTERPOLATED)),
        cells_fill_points=int(np.count_nonzero(filled == FILL_POINTS_ONLY)),
    )


@dataclass(frozen=True)
class LayerSpec:
    """How :func:`write_layers` stores a layer: the file's dtype, no-data
    value, band description and unit."""

    dtype: type
    nodata: float
    description: str
    unit: str | None


def layer_specs(nodata: float = math.nan) -> dict[str, LayerSpec]:
    """``{layer: LayerSpec}`` of the four layers, ``nodata`` the DEM's (see :func:`write_layers`)."""
    return {
        "dem": LayerSpec(np.float32, nodata, "elevation", "metre"),
        "count": LayerSpec(np.int32, -1, "points in the cell", None),
        "error": LayerSpec(np.float32, math.nan, "predicted height uncertainty (1 sigma)", "metre"),
        "filled": LayerSpec(np.uint8, 255, "1: filled by interpolation, 2: measured by fill points only, "
                                              "0: measured", None),
    }


def layer_arrays(dem: np.ndarray, count: np.ndarray, error: np.ndarray, filled: np.ndarray) -> dict[str, np.ndarray]:
    """``{layer: array}`` of the four layers as :func:`write_layers` stores
    them (the count and filled layers no data where the DEM has none), of a
    whole grid or of any window of it."""
    outside = ~np.isfinite(dem)
    return {
        "dem": dem.astype(np.float32),
        "count": np.where(outside, -1, count).astype(np.int32),
        "error": error.astype(np.float32),
        "filled": np.where(outside, 255, filled).astype(np.uint8),
    }


def write_layers(out_dir, product: DemProduct, nodata: float = math.nan) -> dict[str, Path]:
    """Write the four layers of ``product`` into the folder ``out_dir``.

    ``dem.tif`` (float32, ``nodata`` no data: NaN, or a number such as
    -9999 for the readers that want one), ``dem_count.tif`` (int32, -1 no data),
    ``dem_error.tif`` (float32, NaN no data) and ``dem_filled.tif`` (uint8,
    1 = filled, 0 = measured, 255 no data), all on ``product.grid``, each band
    described with its unit. The count and filled layers have no data where
    the DEM has none, so that "no point in a cell the DEM covers" and "outside
    the DEM" differ. Returns ``{layer: path}``.
    """
    out_dir = Path(out_dir)
    arrays = layer_arrays(product.dem, product.count, product.error, product.filled)
    return {name: write_geotiff(out_dir / LAYER_FILES[name], arrays[name], product.grid, spec.nodata,
                                description=spec.description, unit=spec.unit)
            for name, spec in layer_specs(nodata).items()}
