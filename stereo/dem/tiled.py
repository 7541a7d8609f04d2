"""The DEM made tile by tile from an on-disk point store, for grids larger than memory.

Owns :func:`make_dem_tiled` (the DEM stage over a
:class:`~stereo.io.pointstore.PointStore`, written as it goes, giving a
:class:`TiledDem`) and :func:`halo_cells` (how far beyond a tile the stage
reads). :func:`~stereo.dem.layers.make_dem` makes the whole grid at once,
in memory that grows with the grid; this makes it in tiles of
``tile_cells`` cells a side, each with a halo of :func:`halo_cells` cells
read from the store with it, by :func:`~stereo.dem.layers.make_dem_window`
(the function :func:`~stereo.dem.layers.make_dem` runs on the whole grid),
the halo then cut off; the four layers go to
:class:`~stereo.io.geotiff.GeoTiffBlockWriter` as the tiles are made, each
a COG with overviews, the bytes :func:`~stereo.dem.layers.write_layers`
writes. Memory is that of one tile with its halo and of the preview,
whatever the grid.

A tile's cells are those of the whole grid where every step reads no
farther than the halo; only the harmonic fill and the nearest-value
searches reach farther, by amounts the halo makes negligible (see
:func:`halo_cells`): with the fill's solver converged the tiled DEM is the
whole one to float32 rounding, and the counts, the filled cells and the
error layer are the whole one's. The solver stops at a relative residual
(``layers._CG_RTOL``) of the system it is given, the whole grid's or a
tile's, so at that tolerance the filled cells of either differ from the
converged fill, and from each other, by the solver's own inexactness
(``tests/dem/test_tiled.py`` states by how much).
"""

from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo.config import DemConfig
from stereo.dem.footprint import ViewFootprint
from stereo.dem.grid import Window, grid_for_bounds
from stereo.dem.layers import (FILL_POINTS_ONLY, INTERPOLATED, LAYER_FILES, MEDIAN_TREND_SIGMA, NEAREST_PX,
                               TIN_SLOPE_SIGMA, DemProduct, layer_arrays, layer_specs, make_dem_window)
from stereo.dem.uncertainty import STEP_WINDOW, WINDOW
from stereo.errors import InputError, InputFileError, NotEnoughMatchesError
from stereo.io.geotiff import GeoGrid, GeoTiffBlockWriter
from stereo.io.pointstore import PointStore, StoreView
from stereo.tasks import run_tasks

# The largest power of two whose tile, with its halo, keeps make_dem_window's peak well under
# 1 GB (issue 18 asks a whole run in 2 GB); make_dem_window's memory grows with the window's
# cells. scripts/bench_dem_tiles.py measures the peak (BENCHMARKS.md).
TILE_CELLS = 1024
PREVIEW_MAX = 2048
# The harmonic fill's solution in a gap max_px cells wide that the halo's edge cuts off decays
# as exp(-pi d / max_px) at d cells from the cut: 4 (max_px + 1) cells leave exp(-4 pi) ~ 4e-6 of
# the heights across the cut, below the solver's tolerance.
FILL_REACH_FACTOR = 4
_KEY_BINS = 1 << 16


@dataclass(frozen=True)
class TiledDem:
    """What :func:`make_dem_tiled` made.

    Attributes
    ----------
    grid : GeoGrid
        The DEM's grid, :func:`~stereo.dem.grid.grid_for_points`' of the store's points.
    paths : dict
        ``{layer: path}`` of the four GeoTIFFs (:data:`~stereo.dem.layers.LAYER_FILES`).
    cells_valid, cells_filled, cells_measured, cells_empty : int
        Cells with an elevation, of them filled and measured, and without one.
    cells_fill_points : int
        Of the measured cells, those of a pair's fill points alone
        (:data:`~stereo.dem.layers.FILL_POINTS_ONLY`).
    error_summary : dict
        ``stereo.run.error_summary``'s figures of the error layer (median and
        90th percentile sigma over the valid cells, medians over the measured
        and the filled ones, metres, 4 decimals; None where there are no such
        cells), exact: over every cell, not a sample.
    preview : DemProduct
        The four layers at every ``stride``-th cell (row and column; the
        cell in the middle of each ``stride`` x ``stride`` block), on a grid of
        ``stride`` times the resolution with the DEM's corner: for the
        report's figures. With ``stride`` 1 it is the whole DEM. Its counts
        are those of its own cells.
    stride : int
        Cells of the DEM per cell of the preview.
    tiles : int
        Tiles made.
    halo : int
        Cells read beyond each side of a tile (:func:`halo_cells`).
    """

    grid: GeoGrid
    paths: dict[str, Path]
    cells_valid: int
    cells_filled: int
    cells_measured: int
    cells_empty: int
    cells_fill_points: int
    error_summary: dict
    preview: DemProduct
    stride: int
    tiles: int
    halo: int


def _made(tasks: list[DemTile], executor):
    """``(core, cells)`` of every task, as they are made (:func:`make_tile`);
    a tile that fails is an error naming it."""
    def where(i: int) -> str:
        core = tasks[i].core
        return (f"DEM: tile {i + 1} of {len(tasks)} (rows {core.row0}-{core.row0 + core.height - 1}, "
                f"columns {core.col0}-{core.col0 + core.width - 1} of the grid)")

    return (result for _, result in run_tasks(make_tile, tasks, executor, where))


def halo_cells(dem: DemConfig) -> int:
    """Cells beyond a tile whose points a tile's cells depend on, with the
    ``dem`` section's fill and filters: the fill's reach (the disc opening of
    ``fill_max_px + 1`` cells reads that far, the edge-keeping values a few
    :data:`~stereo.dem.layers.NEAREST_PX` squares, the harmonic fill
    :data:`FILL_REACH_FACTOR` times the opening's width, beyond which a cut
    changes it by less than its solver's tolerance) plus the slope test of
    :func:`~stereo.dem.layers.planar_on_slopes` (four Gaussian sigmas of
    :data:`~stereo.dem.layers.TIN_SLOPE_SIGMA`, one cell beside the walls;
    its triangles are shorter than the opening's width) plus the filters' (half
    the median's square and the reach of its trend on the planar cells, four
    Gaussian sigmas of :data:`~stereo.dem.layers.MEDIAN_TREND_SIGMA` and
    half the square again; four Gaussian sigmas as ``scipy.ndimage`` truncates
    it), and at least the error layer's (its :data:`~stereo.dem.uncertainty.WINDOW`
    and :data:`~stereo.dem.uncertainty.STEP_WINDOW` squares about the nearest
    measured cell, within the opening's radius of a filled cell)."""
    side = dem.fill_max_px + 1
    planar = int(4.0 * TIN_SLOPE_SIGMA + 0.5) + 1
    fill = max(FILL_REACH_FACTOR * side, side + 5 * NEAREST_PX) + planar if dem.fill_max_px else 0
    fill = max(fill, FILL_REACH_FACTOR * dem.edge_fill_px)  # the band along the images' edges (edge_reach)
    trend = int(4.0 * MEDIAN_TREND_SIGMA + 0.5) + dem.median_px // 2 if dem.median_px else 0
    filters = dem.median_px // 2 + trend + int(4.0 * dem.smooth_sigma + 0.5)
    error = side // 2 + 2 * (WINDOW + STEP_WINDOW)
    return max(fill + filters, error)


def _tiles(grid: GeoGrid, tile: int):
    """The tiles of ``grid`` row by row, as windows."""
    for row0 in range(0, grid.height, tile):
        for col0 in range(0, grid.width, tile):
            yield Window(row0, col0, min(tile, grid.height - row0), min(tile, grid.width - col0))


def _with_halo(core: Window, grid: GeoGrid, halo: int) -> Window:
    row0, col0 = max(0, core.row0 - halo), max(0, core.col0 - halo)
    row1 = min(grid.height, core.row0 + core.height + halo)
    col1 = min(grid.width, core.col0 + core.width + halo)
    return Window(row0, col0, row1 - row0, col1 - col0)


def _box(window: Window, grid: GeoGrid) -> tuple[float, float, float, float]:
    """The ground box of ``window``'s cells and one cell more around (the
    window's cells take exactly their points from it, by the grid's rule)."""
    res = grid.resolution
    return (grid.x_min + (window.col0 - 1) * res, grid.y_max - (window.row0 + window.height + 1) * res,
            grid.x_min + (window.col0 + window.width + 1) * res, grid.y_max - (window.row0 - 1) * res)


def _sortable(values: np.ndarray) -> np.ndarray:
    """uint32 keys of float32 ``values`` in the order of the values."""
    bits = np.ascontiguousarray(values, np.float32).view(np.uint32)
    return np.where(bits & np.uint32(0x80000000), ~bits, bits | np.uint32(0x80000000))


def _unsortable(key: int) -> float:
    bits = np.uint32(key)
    bits = bits & np.uint32(0x7FFFFFFF) if bits & np.uint32(0x80000000) else ~bits
    return float(np.array([bits], np.uint32).view(np.float32)[0])


class _ErrorSummary:
    """``stereo.run.error_summary`` of an error layer seen tile by tile,
    exact in bounded memory: the order statistics it needs are found by
    their keys' (:func:`_sortable`) high 16 bits, counted as the tiles pass,
    then their low 16 bits, counted over the keys spooled to disk."""

    def __init__(self, folder: Path):
        self._files = {name: open(folder / f"{name}.keys", "w+b") for name in ("measured", "filled")}
        self._high = {name: np.zeros(_KEY_BINS, np.int64) for name in self._files}

    def add(self, error: np.ndarray, filled: np.ndarray) -> None:
        valid = np.isfinite(error)
        for name, cells in (("measured", valid & ~filled), ("filled", valid & filled)):
            keys = _sortable(error[cells])
            self._high[name] += np.bincount(keys >> 16, minlength=_KEY_BINS)
            keys.tofile(self._files[name])

    def summary(self) -> dict:
        classes = {"valid": ("measured", "filled"), "measured": ("measured",), "filled": ("filled",)}
        high = {c: sum(self._high[n] for n in names) for c, names in classes.items()}
        # The order statistics np.median and np.percentile(..., 90) interpolate between.
        wanted = {}
        for c, q in (("valid", 0.5), ("valid", 0.9), ("measured", 0.5), ("filled", 0.5)):
            n = int(high[c].sum())
            if n:
                h = q * (n - 1)
                wanted[(c, q)] = (n, h, sorted({math.floor(h), math.ceil(h)}))
        bins = {}  # (class, high bits) -> rank within the bin, per rank wanted
        for c, q in wanted:
            cumulative = np.cumsum(high[c])
            for rank in wanted[(c, q)][2]:
                b = int(np.searchsorted(cumulative, rank, side="right"))
                bins[(c, rank)] = (b, rank - (int(cumulative[b - 1]) if b else 0))
        low = {key: np.zeros(_KEY_BINS, np.int64) for key in {(c, b) for (c, _), (b, _) in bins.items()}}
        for name, fh in self._files.items():
            fh.flush()
            fh.seek(0)
            while True:
                keys = np.fromfile(fh, np.uint32, count=1 << 22)
                if not len(keys):
                    break
                for (c, b), counts in low.items():
                    if name in classes[c]:
                        counts += np.bincount(keys[(keys >> 16) == b] & 0xFFFF, minlength=_KEY_BINS)

        def value(c: str, rank: int) -> float:
            b, within = bins[(c, rank)]
            j = int(np.searchsorted(np.cumsum(low[(c, b)]), within, side="right"))
            return _unsortable((b << 16) | j)

        def figure(c: str, q: float) -> float | None:
            if (c, q) not in wanted:
                return None
            _, h, ranks = wanted[(c, q)]
            lo = value(c, ranks[0])
            hi = value(c, ranks[-1])
            return round(lo + (h - math.floor(h)) * (hi - lo), 4)

        return {"median_sigma_m": figure("valid", 0.5), "p90_sigma_m": figure("valid", 0.9),
                "measured_median_sigma_m": figure("measured", 0.5), "filled_median_sigma_m": figure("filled", 0.5)}

    def close(self) -> None:
        for fh in self._files.values():
            fh.close()


@dataclass(frozen=True)
class DemTile:
    """One tile of :func:`make_dem_tiled`, picklable: the store's points
    (``view``), the grid, the tile's own cells ``core`` and the ``window``
    it is made in (``core`` and the halo), the config and the orientation term."""

    view: StoreView
    grid: GeoGrid
    window: Window
    core: Window
    dem: DemConfig
    orientation_sigma: float
    footprint: ViewFootprint | None = None


def make_tile(tile: DemTile) -> tuple[Window, dict[str, np.ndarray]]:
    """The layers of ``tile``'s own cells (``dem``, ``count``, ``error``,
    ``filled``), made by :func:`~stereo.dem.layers.make_dem_window` over its
    window from the points the store holds there."""
    window, core, grid = tile.window, tile.core, tile.grid
    xyz, values = tile.view.read_box(*_box(window, grid))
    product = make_dem_window(xyz, grid, window, tile.dem, sigma=values.get("sigma"),
                              orientation_sigma=tile.orientation_sigma, reliable=values.get("reliable"),
                              fill=values.get("fill"),
                              footprint=tile.footprint)
    own = (slice(core.row0 - window.row0, core.row0 - window.row0 + core.height),
           slice(core.col0 - window.col0, core.col0 - window.col0 + core.width))
    return core, {name: getattr(product, name)[own] for name in ("dem", "count", "error", "filled")}


def make_dem_tiled(store: PointStore, resolution: float, dem: DemConfig | None = None, *,
                   orientation_sigma: float = 0.0, epsg: int | None = None, out_dir, nodata: float = math.nan,
                   tile_cells: int = TILE_CELLS, preview_max: int = PREVIEW_MAX, executor=None,
                   footprint: ViewFootprint | None = None) -> TiledDem:
    """The DEM stage over the points of ``store``, tile by tile, written to
    ``out_dir`` as :func:`~stereo.dem.layers.write_layers` writes it.

    The grid is :func:`~stereo.dem.grid.grid_for_points`' of the store's
    points (from their bounds). Each tile of ``tile_cells`` cells a side,
    row by row, reads the points of itself and its halo
    (:func:`halo_cells`) from the store, makes its layers by
    :func:`~stereo.dem.layers.make_dem_window` (with the store's ``sigma``,
    ``reliable`` and ``fill`` fields where it has them, as ``make_dem``'s
    ``sigma``, ``reliable`` and ``fill``), keeps its own cells and hands them to the four
    layers' :class:`~stereo.io.geotiff.GeoTiffBlockWriter`; the error
    layer's summary and the preview are gathered as the tiles pass.

    Parameters
    ----------
    store : PointStore
        The points (at least one) and their fields.
    resolution : float
        Cell side, metres.
    dem : DemConfig or None
        ``fill_max_px``, ``median_px`` and ``smooth_sigma`` (None: the defaults).
    orientation_sigma, footprint
        As for :func:`~stereo.dem.layers.make_dem_window`.
    epsg : int or None
        CRS of the grid.
    out_dir : path-like
        An existing folder; ``dem.tif``, ``dem_count.tif``, ``dem_error.tif``
        and ``dem_filled.tif`` are written into it (and the writers'
        temporary folders, removed when done).
    nodata : float
        The DEM layer's no-data value (NaN, or a number such as -9999).
    tile_cells : int
        Side of a tile in cells (>= 16); memory grows with its square.
    preview_max : int
        Largest side of the preview in cells (>= 1).
    executor : object or None
        Where the tiles are made (:func:`make_tile`), in any order: an
        executor of :mod:`stereo.batch.executor`, whose workers read the
        store's files; None: in this process, row by row.

    Raises
    ------
    NotEnoughMatchesError
        For a store without points.
    InputError
        For bad arguments or a grid of too many cells (as ``grid_for_points``).
    """
    dem = dem or DemConfig()
    for name, value, least in (("tile_cells", tile_cells, 16), ("preview_max", preview_max, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
            raise InputError(f"make_dem_tiled: {name} must be an integer >= {least}, got {value!r}")
    if store.bounds is None:
        raise NotEnoughMatchesError("make_dem_tiled: the point store holds no points; at least one is needed")
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputFileError(f"{out_dir}: not a folder; the DEM's layers are written into an existing one")
    grid = grid_for_bounds(store.bounds, resolution, epsg)
    halo = halo_cells(dem)
    stride = max(1, math.ceil(max(grid.shape) / preview_max))
    rows = np.minimum(np.arange(math.ceil(grid.height / stride)) * stride + stride // 2, grid.height - 1)
    cols = np.minimum(np.arange(math.ceil(grid.width / stride)) * stride + stride // 2, grid.width - 1)
    shape = (len(rows), len(cols))
    preview = {"dem": np.full(shape, np.nan, np.float32), "count": np.zeros(shape, np.int32),
               "error": np.full(shape, np.nan, np.float32), "filled": np.zeros(shape, np.uint8)}
    specs = layer_specs(nodata)
    paths = {name: out_dir / LAYER_FILES[name] for name in specs}
    counts = {"valid": 0, "filled": 0, "fill_points": 0}
    spool = Path(tempfile.mkdtemp(prefix=".dem-tiles.", dir=out_dir))
    writers: list[GeoTiffBlockWriter] = []
    summary = _ErrorSummary(spool)
    try:
        writers = [GeoTiffBlockWriter(paths[name], grid, spec.dtype, spec.nodata, description=spec.description,
                                      unit=spec.unit) for name, spec in specs.items()]
        tasks = [DemTile(store.view(), grid, _with_halo(core, grid, halo), core, dem, orientation_sigma, footprint)
                 for core in _tiles(grid, tile_cells)]
        for core, cells in _made(tasks, executor):
            for array, writer in zip(layer_arrays(**cells).values(), writers):
                writer.write(core.row0, core.col0, array)
            filled = cells["filled"] == INTERPOLATED  # FILL_POINTS_ONLY cells are measured
            counts["valid"] += int(np.count_nonzero(np.isfinite(cells["dem"])))
            counts["filled"] += int(np.count_nonzero(filled))
            counts["fill_points"] += int(np.count_nonzero(cells["filled"] == FILL_POINTS_ONLY))
            summary.add(cells["error"], filled)
            pr = np.flatnonzero((rows >= core.row0) & (rows < core.row0 + core.height))
            pc = np.flatnonzero((cols >= core.col0) & (cols < core.col0 + core.width))
            for name, array in cells.items():
                preview[name][np.ix_(pr, pc)] = array[np.ix_(rows[pr] - core.row0, cols[pc] - core.col0)]
        tiles = len(tasks)
        for writer in writers:
            writer.close()
        figures = summary.summary()
    except BaseException:
        for writer in writers:
            writer.abort()
        raise
    finally:
        summary.close()
        shutil.rmtree(spool, ignore_errors=True)
    preview_product = DemProduct(
        grid=GeoGrid(grid.x_min, grid.y_max, grid.resolution * stride, len(cols), len(rows), grid.epsg), **preview,
        cells_valid=int(np.count_nonzero(np.isfinite(preview["dem"]))),
        cells_filled=int(np.count_nonzero(preview["filled"] == INTERPOLATED)),
        cells_fill_points=int(np.count_nonzero(preview["filled"] == FILL_POINTS_ONLY)))
    cells = grid.width * grid.height
    return TiledDem(grid=grid, paths=paths, cells_valid=counts["valid"], cells_filled=counts["filled"],
                    cells_measured=counts["valid"] - counts["filled"], cells_empty=cells - counts["valid"],
                    cells_fill_points=counts["fill_points"],
                    error_summary=figures, preview=preview_product, stride=stride, tiles=tiles, halo=halo)
