"""Scoring an output DEM against a pair's truth or a reference DSM.

Owns :func:`resample_to_grid` (bilinear resampling from one north-up grid
onto another through their georeferencing, reprojecting the cell centres
when their CRSs differ, as after ``stereo run --crs``), :func:`visible_cells` (the
truth cells that both cameras see), :func:`epipolar_rms` (the RMS symmetric
epipolar distance of a ``Q`` over true correspondences) and
:func:`score_dem`, which puts them together for ``stereo eval`` and for the
batch and tuning commands.

Two modes:

* truth (a synthetic pair's ``truth/dem.tif`` with ``truth/cameras.json``):
  the scored cells are those whose centre projects inside the left and the
  right image and whose ray, cast back from each camera through that
  projection, first meets the truth surface at the cell (within a quarter
  of a cell); the ray caster of :mod:`stereo.synth` does the casting;
* reference (``--ref FILE``, or a real pair's ``truth/ref_dsm.tif``): the
  scored cells are the reference's valid cells, and the "true"
  correspondences of the epipolar figure come from ``truth/cameras_fit.json``
  when present.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np

from stereo.errors import InputError, InputFileError
from stereo.eval.metrics import STAT_KEYS, dem_error_stats
from stereo.geometry.residuals import epipolar_distance
from stereo.io.crs import reproject_xy
from stereo.io.geotiff import GeoGrid, read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.io.run_geometry import read_run_fundamental
from stereo.geometry.projection import inside_image, project
from stereo.synth.raycast import RayCaster
from stereo.synth.terrain import Heightfield
from stereo.synth.visibility import visible

# A truth cell is seen when the ray through its projection first meets the
# surface within this fraction of a cell of its centre.
VISIBILITY_TOLERANCE_CELLS = 0.25
# Fractional cell coordinates this close to an integer are that integer
# (grids that coincide up to rounding resample exactly).
_SNAP = 1e-6

# The error statistics of metrics.STAT_KEYS, with completeness in place of
# the count, then the epipolar figure and what was scored.
RESULT_KEYS = ("completeness_pct", *STAT_KEYS[1:], "q_epipolar_rms_px", "cells_scored", "reference")


def resample_to_grid(array: np.ndarray, source: GeoGrid, target: GeoGrid) -> np.ndarray:
    """``array`` (on ``source``) at the cell centres of ``target``.

    Bilinear where the neighbours that carry weight are all valid (the four
    around a point, fewer when it falls on a row or column of centres), NaN
    elsewhere and outside the source's outermost cell centres.

    Returns
    -------
    (target.height, target.width) float64 array
    """
    array = np.asarray(array, dtype=float)
    if array.shape != source.shape:
        raise InputError(f"resample_to_grid: array shape {array.shape} does not match its grid {source.shape}")
    if source.epsg is not None and target.epsg is not None and source.epsg != target.epsg:
        return _reprojected(array, source, target)
    x, _ = target.colrow_to_xy(np.arange(target.width), 0.0)
    _, y = target.colrow_to_xy(0.0, np.arange(target.height))
    col, _ = source.xy_to_colrow(x, source.y_max)
    _, row = source.xy_to_colrow(source.x_min, y)
    col = np.where(np.abs(col - np.rint(col)) < _SNAP, np.rint(col), col)
    row = np.where(np.abs(row - np.rint(row)) < _SNAP, np.rint(row), row)
    h, w = source.shape
    c_in = (col >= 0) & (col <= w - 1)
    r_in = (row >= 0) & (row <= h - 1)
    c0 = np.clip(np.floor(col), 0, w - 1).astype(np.intp)
    r0 = np.clip(np.floor(row), 0, h - 1).astype(np.intp)
    fc = np.clip(col - c0, 0.0, 1.0)[None, :]
    fr = np.clip(row - r0, 0.0, 1.0)[:, None]
    c1 = np.minimum(c0 + 1, w - 1)
    r1 = np.minimum(r0 + 1, h - 1)
    a = array[r0[:, None], c0[None, :]]
    # A neighbour of zero weight must not spoil the value with its NaN.
    b = np.where(fc > 0, array[r0[:, None], c1[None, :]], 0.0)
    c = np.where(fr > 0, array[r1[:, None], c0[None, :]], 0.0)
    d = np.where((fc > 0) & (fr > 0), array[r1[:, None], c1[None, :]], 0.0)
    value = (a * (1 - fc) + b * fc) * (1 - fr) + (c * (1 - fc) + d * fc) * fr
    return np.where(r_in[:, None] & c_in[None, :], value, np.nan)


def _reprojected(array: np.ndarray, source: GeoGrid, target: GeoGrid) -> np.ndarray:
    """:func:`resample_to_grid` across CRSs: the target's cell centres
    reprojected to the source's CRS (:func:`~stereo.io.crs.reproject_xy`),
    then bilinear with the same rule (NaN where a neighbour of weight is)."""
    X, Y = target.cell_centres()
    xyz = reproject_xy(np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)]), target.epsg, source.epsg)
    col, row = source.xy_to_colrow(xyz[:, 0], xyz[:, 1])
    h, w = source.shape
    inside = (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
    c0 = np.clip(np.floor(col), 0, w - 1).astype(np.intp)
    r0 = np.clip(np.floor(row), 0, h - 1).astype(np.intp)
    fc, fr = np.clip(col - c0, 0.0, 1.0), np.clip(row - r0, 0.0, 1.0)
    c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
    a = array[r0, c0]
    b = np.where(fc > 0, array[r0, c1], 0.0)
    c = np.where(fr > 0, array[r1, c0], 0.0)
    d = np.where((fc > 0) & (fr > 0), array[r1, c1], 0.0)
    value = (a * (1 - fc) + b * fc) * (1 - fr) + (c * (1 - fc) + d * fc) * fr
    return np.where(inside, value, np.nan).reshape(target.shape)


def visible_cells(dem: np.ndarray, grid: GeoGrid, cameras: dict, sizes: dict, views=("left", "right")) -> np.ndarray:
    """``(H, W)`` bool: the valid cells of ``dem`` whose centre every camera
    of ``views`` sees (see the module docstring).

    Parameters
    ----------
    dem : (H, W) array, NaN = no data
    grid : GeoGrid
    cameras : {view: (3, 4) array}
    sizes : {view: (width, height)}
    """
    z = np.asarray(dem, dtype=np.float32)
    valid = np.isfinite(z)
    seen = np.zeros(z.shape, dtype=bool)
    if not valid.any():
        return seen
    caster = RayCaster(Heightfield(z, grid))
    rows, cols = np.nonzero(valid)
    x, y = grid.colrow_to_xy(cols, rows)
    X = np.column_stack([x, y, z[rows, cols].astype(float)])
    # Rays are cast only for the cells that project inside every image.
    ok = np.ones(len(X), dtype=bool)
    for name in views:
        ok &= inside_image(project(cameras[name], X), sizes[name])
    for name in views:
        ok[ok] = visible(caster, cameras[name], sizes[name], X[ok], VISIBILITY_TOLERANCE_CELLS * grid.resolution)
    seen[rows[ok], cols[ok]] = True
    return seen


@functools.lru_cache(maxsize=8)
def _visible_cached(dem_path: str, dem_mtime: int, cameras_key: tuple, sizes_key: tuple) -> np.ndarray:
    """:func:`visible_cells` of a truth file, computed once per process (the
    batch and tuning commands score one pair many times)."""
    dem, grid = read_geotiff(dem_path)
    cameras = {name: np.array(P) for name, P in cameras_key}
    mask = visible_cells(dem, grid, cameras, dict(sizes_key))
    mask.setflags(write=False)
    return mask


def epipolar_rms(Q, cameras: dict, sizes: dict, X: np.ndarray) -> float:
    """RMS symmetric epipolar distance (px) of ``Q`` (``u_right^T Q u_left = 0``)
    over the projections of world points ``X`` ``(N, 3)`` by the left and
    right ``cameras``, keeping those inside both images (``sizes``)."""
    uv_l = project(cameras["left"], X)
    uv_r = project(cameras["right"], X)
    keep = inside_image(uv_l, sizes["left"]) & inside_image(uv_r, sizes["right"])
    if not keep.any():
        return math.nan
    d = epipolar_distance(Q, uv_l[keep], uv_r[keep])
    return float(np.sqrt(np.mean(d * d)))


def _span(grid, axis: str) -> str:
    """The grid's extent along ``axis`` ('x' or 'y') as text, metres."""
    lo, hi = ((grid.x_min, grid.x_min + grid.width * grid.resolution) if axis == "x"
              else (grid.y_max - grid.height * grid.resolution, grid.y_max))
    return f"{lo:.1f} to {hi:.1f} m"


def score_dem(pair_folder, out_folder, ref=None, cells=None) -> dict:
    """Score ``<out_folder>/dem.tif`` against the truth of ``pair_folder``.

    Parameters
    ----------
    pair_folder : path-like
        A pair folder (``stereo.io.pairfolder``).
    out_folder : path-like
        An output folder with ``dem.tif`` (and optionally ``geometry.json``).
    ref : path-like or None
        A reference DSM to score against instead of the truth; by default a
        pair's ``truth/dem.tif``, else its ``truth/ref_dsm.tif``.
    cells : (H, W) bool array or None
        On the reference's grid: score only these of the cells the mode
        scores (e.g. those where two DEMs both have a value, to compare
        them on the same ground).

    Returns
    -------
    dict
        The keys of :data:`RESULT_KEYS`: ``completeness_pct`` (percent of
        the scored cells where the DEM has a value), the error statistics of
        :func:`~stereo.eval.metrics.dem_error_stats` (DEM minus reference,
        metres), ``q_epipolar_rms_px`` (None when ``geometry.json`` or the
        cameras are missing), ``cells_scored`` and ``reference`` (the file
        scored against); plus ``mode`` ("truth" or "reference"),
        ``cells_with_value`` and ``q_epipolar_note`` (why the epipolar
        figure is unavailable, else None).
    """
    pair = read_pair(pair_folder)
    out = Path(out_folder)
    if not out.is_dir():
        raise InputFileError(f"{out}: output folder not found; expected the folder `stereo run` wrote, with dem.tif")
    dem, dem_grid = read_geotiff(out / "dem.tif")
    if ref is not None:
        reference, mode = Path(ref), "reference"
    elif pair.truth_dem is not None:
        reference, mode = pair.truth_dem, "truth"
    elif pair.ref_dsm is not None:
        reference, mode = pair.ref_dsm, "reference"
    else:
        raise InputError(f"{pair.folder}: nothing to score against: expected truth/dem.tif or truth/ref_dsm.tif "
                         "in the pair, or --ref FILE")
    ref_z, ref_grid = read_geotiff(reference)
    sizes = {name: (img.width, img.height) for name, img in zip(pair.views, pair.images, strict=True)}
    cameras = pair.truth_cameras
    if mode == "truth":
        if cameras is None and pair.truth_problem is not None:
            raise InputFileError(pair.truth_problem)
        if cameras is None:
            raise InputError(f"{pair.folder}: truth/dem.tif needs truth/cameras.json to tell which cells both "
                             "cameras see")
        cameras_key = tuple((name, tuple(map(tuple, np.asarray(P, dtype=float)))) for name, P in
                            sorted(cameras.items()) if name in ("left", "right"))
        sizes_key = tuple(sorted((k, v) for k, v in sizes.items() if k in ("left", "right")))
        scored = _visible_cached(str(Path(reference).resolve()), Path(reference).stat().st_mtime_ns, cameras_key,
                                 sizes_key)
    else:
        scored = np.isfinite(ref_z)
    if cells is not None:
        if np.shape(cells) != ref_z.shape:
            raise InputError(f"score_dem: cells of shape {np.shape(cells)} do not match the reference's grid "
                             f"{ref_z.shape} ({reference})")
        scored = scored & np.asarray(cells, bool)
    n_scored = int(scored.sum())
    if n_scored == 0:
        which = "valid and seen by both cameras" if mode == "truth" else "valid"
        among = " among the cells given" if cells is not None else ""
        raise InputError(f"{reference}: no reference cell{among} is {which}; nothing to score")
    estimate = resample_to_grid(dem, dem_grid, ref_grid)
    stats = dem_error_stats((estimate - ref_z)[scored])
    if stats["count"] == 0:
        raise InputError(f"{out / 'dem.tif'}: no cell of it falls on the reference's scored cells ({reference}): "
                         f"it spans x {_span(dem_grid, 'x')}, y {_span(dem_grid, 'y')}, the reference x "
                         f"{_span(ref_grid, 'x')}, y {_span(ref_grid, 'y')}; check the CRS and the GCPs")

    Q = read_run_fundamental(out, required=False)
    q_rms, q_note = None, None
    if Q is None:
        q_note = f"no {out / 'geometry.json'}"
    elif cameras is None:
        q_note = f"no true cameras in {pair.folder / 'truth'} (cameras.json or cameras_fit.json)"
    else:
        rows, cols = np.nonzero(scored)
        x, y = ref_grid.colrow_to_xy(cols, rows)
        value = epipolar_rms(Q, cameras, sizes, np.column_stack([x, y, ref_z[rows, cols]]))
        q_rms = None if math.isnan(value) else value
        q_note = "no scored cell projects inside both images" if q_rms is None else None

    result = {"completeness_pct": 100.0 * stats["count"] / n_scored}
    result.update({k: v for k, v in stats.items() if k != "count"})
    result.update({
        "q_epipolar_rms_px": q_rms,
        "cells_scored": n_scored,
        "reference": str(reference),
        "mode": mode,
        "cells_with_value": stats["count"],
        "q_epipolar_note": q_note,
    })
    return result
