"""The three-view reconstruction steps that a pair does not have (002 section 4).

Owns two things. First, the ground control observations of three views made
consistent with the matches, the three-view form of
:mod:`stereo.recon.gcp_refine`: a GCP clicked in two images has its pair of
clicks moved onto the dense match field of those two images, so that its
parallax comes from the matcher rather than from the clicks (on a synthetic
triplet, 0.3 px clicks left as they are distort the model's heights by
several decimetres). With three images a GCP may be clicked in any two or
all three. Each GCP is refined once, by the first pair of images (in the
order given, left-right first) in which it is clicked in both; a click in a
further image ``k`` is then moved towards where the dense matching of the
pair's first image with ``k`` takes the refined position, weighted as
:func:`~stereo.recon.gcp_refine.refine_observations` weighs (the clicks'
noise, from their epipolar distances, against the match field's, from its
local fit).

Second, the DEM from points of two reliabilities (:func:`dem_two_tiers`):
the confirmed triples make the elevation grid, and the points seen in two
views only fill the holes it leaves. The two-view points lie where one view
is occluded, or where the matchings disagree; on the Pleiades triplet,
mixed in with the triples they cost the DEM 0.013 m of NMAD against the
reference DSM (0.574 against 0.561 m), left out 1.6 % of completeness
(97.85 against 99.44 %), measured with the matcher's NCC costs of the time.
"""

from __future__ import annotations

import numpy as np

from stereo.dem.grid import grid_for_points, rasterize
from stereo.dem.layers import DemProduct, fill_dem, filter_dem
from stereo.geometry.residuals import epipolar_distance
from stereo.match.threeway import field_at
from stereo.recon.gcp_refine import field_weight, refine_observations, refine_pairs


def refine_gcp_observations(ids: np.ndarray, view: np.ndarray, uv: np.ndarray, fields, step: int) -> np.ndarray:
    """GCP observations ``uv`` (M, 2) moved towards the match fields.

    Parameters
    ----------
    ids : (M,) array
        GCP id of each observation.
    view : (M,) int array
        Index of the image each observation is in.
    uv : (M, 2) array
    fields : sequence of ``((a, b), uv_a, uv_b, Q)``
        The dense matches ``uv_a <-> uv_b`` ((N, 2) each, ``uv_a`` on the
        matching grid of image ``a``) of views ``a`` and ``b`` with their
        ``Q`` (``u_b^T Q u_a = 0``), in order of preference.
    step : int
        The matching grid's step (px).

    Returns
    -------
    (M, 2) array
    """
    out = np.array(uv, dtype=float, copy=True)
    refined: dict = {}  # GCP id -> the pair of views (a, b) that refined it
    for (a, b), uv_a, uv_b, Q in fields:
        both = [g for g in np.intersect1d(ids[view == a], ids[view == b]).tolist() if g not in refined]
        sel = np.isin(view, (a, b)) & np.isin(ids, both)
        if not sel.any():
            continue
        moved, _ = refine_observations(ids[sel], np.where(view[sel] == a, 0, 1), uv[sel], uv_a, uv_b, Q)
        out[sel] = moved
        refined.update(dict.fromkeys(both, (a, b)))
    by_pair = {pair: (uv_a, uv_b, Q) for pair, uv_a, uv_b, Q in fields}
    # Clicks in a further view k, grouped by (a, k): a the first view of the refining pair.
    further: dict = {}
    for i, (gid, k) in enumerate(zip(ids.tolist(), view.tolist())):
        if gid in refined and k not in refined[gid] and (refined[gid][0], k) in by_pair:
            further.setdefault((refined[gid][0], k), []).append(i)
    for (a, k), rows in further.items():
        rows_k = np.array(rows)
        rows_a = np.array([np.flatnonzero((view == a) & (ids == ids[i]))[0] for i in rows])
        uv_a, uv_k, Q = by_pair[(a, k)]
        target = field_at(uv_a, uv_k, step, out[rows_a])
        _, _, ok, fit_rms = refine_pairs(out[rows_a], uv[rows_k], uv_a, uv_k)
        click = float(np.sqrt(np.mean(epipolar_distance(Q, uv[rows_a], uv[rows_k]) ** 2) / 2.0))
        w = field_weight(click, fit_rms, ok & np.all(np.isfinite(target), axis=1))
        out[rows_k] = uv[rows_k] + w[:, None] * (np.nan_to_num(target) - uv[rows_k])
    return out


def dem_two_tiers(xyz: np.ndarray, reliable: np.ndarray, resolution: float, error: np.ndarray,
                  fill_max_px: int = 5, median_px: int = 0, smooth_sigma: float = 0.0,
                  epsg: int | None = None) -> DemProduct:
    """The DEM stage (:func:`~stereo.dem.make_dem`) with the ``reliable``
    (N,) points of ``xyz`` (N, 3) first.

    Both sets are gridded and their holes filled on one grid (over all the
    points); a cell takes the reliable points' elevation (measured or
    filled) where it has one, else that of all the points together. The
    count, error and filled layers follow the elevation they go with; the
    median filter and the smoothing act on the merged grid.
    """
    grid = grid_for_points(xyz, resolution, epsg)

    def layers(subset: np.ndarray) -> tuple[np.ndarray, ...]:
        """Elevation (filled), count, error and filled mask of ``subset``'s points."""
        if not subset.any():
            return (np.full(grid.shape, np.nan), np.zeros(grid.shape, np.int32),
                    np.full(grid.shape, np.nan, np.float32), np.zeros(grid.shape, bool))
        raster = rasterize(xyz[subset], grid, error[subset])
        dem, filled = fill_dem(raster.dem, grid.resolution, fill_max_px)
        return dem, raster.count, raster.error, filled

    first, every = layers(np.asarray(reliable, bool)), layers(np.ones(len(xyz), bool))
    use_first = np.isfinite(first[0])
    dem, count, err, filled = (np.where(use_first, a, b) for a, b in zip(first, every))
    dem = filter_dem(dem, median_px, smooth_sigma)
    return DemProduct(
        grid=grid, dem=dem, count=count.astype(np.int32), error=err.astype(np.float32),
        filled=filled.astype(np.uint8), cells_valid=int(np.count_nonzero(np.isfinite(dem))),
        cells_filled=int(np.count_nonzero(filled)),
    )
