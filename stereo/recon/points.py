"""World points of the matches and their filtering (002 sections 2.4, 2.5, 4).

Owns triangulating every accepted match with the absolute cameras (the
midpoint of 002 section 2.4, exact and fast once the frame is Euclidean; for
points seen in three views the point closest to all their rays, 002 section
4), the ray-intersection distance, each point's predicted height uncertainty
(:func:`height_sigma`: the matches' precision along their epipolar lines
through the cameras into height, what the DEM's error layer starts from), and
the three filters: points behind a camera, points far outside the height range
of the ground control, and isolated points (a statistical outlier filter in
3-D).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from stereo.geometry.cameras import fundamental_from_cameras
from stereo.geometry.triangulation import ray_distance, triangulate
from stereo.robust import robust_sigma

# A point is too high or too low when it is farther outside the GCPs' height
# range than this many times the range (and at least HEIGHT_MARGIN_MIN_M).
HEIGHT_MARGIN_FACTOR = 1.0
HEIGHT_MARGIN_MIN_M = 20.0

# Statistical outlier filter: a point whose mean distance to its
# OUTLIER_NEIGHBOURS nearest neighbours exceeds the median of that distance by
# OUTLIER_SIGMAS robust sigmas is isolated. Where the spacings hardly vary
# (flat ground seen square-on) this also takes the edges of the matched
# regions; they are kept out on purpose: beside the holes of hard scenes they
# are much worse than the rest (a floor of twice the median spacing kept them;
# the cells it added on the Pleiades pair and mountain_b8 were far worse than
# the others: scripts/compare_runs.py scores such added cells).
OUTLIER_NEIGHBOURS = 8
OUTLIER_SIGMAS = 6.0


@dataclass(frozen=True)
class WorldPoints:
    """``xyz`` (N, 3) world points of the accepted matches, ``ray_error``
    (N,) the closest distance between the two rays in metres, and ``keep``
    (N,) the points that pass every filter; ``removed`` counts per filter;
    ``sigma`` (N,) the predicted 1-sigma height uncertainty of each point in
    metres and ``height_per_px`` (N,) its height's change per pixel along
    the epipolar lines (:func:`height_sigma`; NaN where no precision was
    given)."""

    xyz: np.ndarray
    ray_error: np.ndarray
    keep: np.ndarray
    removed: dict
    sigma: np.ndarray | None = None
    height_per_px: np.ndarray | None = None


def depth_sign(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Positive where the Euclidean points ``X`` (N, 3) are in front of the
    finite camera ``P = (M | p4)`` (the third coordinate of ``P X`` times the
    sign of ``det M``)."""
    w = X @ P[2, :3] + P[2, 3]
    return np.sign(w * np.linalg.det(P[:, :3]))


def isolated(xyz: np.ndarray, k: int = OUTLIER_NEIGHBOURS, sigmas: float = OUTLIER_SIGMAS,
             measured: np.ndarray | None = None) -> np.ndarray:
    """Points whose mean distance to their ``k`` nearest neighbours
    (:func:`neighbour_spacing`) is an outlier among the ``measured`` points'
    (median + ``sigmas`` x 1.4826 MAD; None: all are)."""
    measured = np.ones(len(xyz), bool) if measured is None else np.asarray(measured, bool)
    if np.count_nonzero(measured) <= k:
        return np.zeros(len(xyz), bool)
    spacing = neighbour_spacing(xyz, k, measured)
    return spacing > isolation_threshold(spacing[measured], sigmas)


def neighbour_spacing(xyz: np.ndarray, k: int = OUTLIER_NEIGHBOURS, measured: np.ndarray | None = None
                      ) -> np.ndarray:
    """(N,) each point's mean distance to its ``k`` nearest neighbours (inf
    with ``k`` or fewer points). With ``measured`` (N,) bool, those points'
    neighbours are among themselves and the others' (fill points,
    :attr:`~stereo.match.pipeline.MatchResult.fill`) among all: fill points
    neither change which measured points are isolated nor the threshold."""
    measured = np.ones(len(xyz), bool) if measured is None else np.asarray(measured, bool)
    spacing = np.full(len(xyz), np.inf)
    if np.count_nonzero(measured) <= k:
        return spacing
    centre = xyz[measured].mean(axis=0)
    grid = xyz[measured] - centre
    spacing[measured] = _spacing_among(grid, grid, k)
    if not measured.all():
        spacing[~measured] = _spacing_among(xyz[~measured] - centre, xyz - centre, k)
    return spacing


def _spacing_among(query: np.ndarray, points: np.ndarray, k: int) -> np.ndarray:
    """Mean distance of each of ``query`` (points among ``points``) to its ``k`` nearest others."""
    dist, _ = cKDTree(points).query(query, k=k + 1, workers=-1)
    return dist[:, 1:].mean(axis=1)


def isolation_threshold(spacing: np.ndarray, sigmas: float = OUTLIER_SIGMAS) -> float:
    """The spacing above which a point is isolated: median + ``sigmas`` x
    1.4826 MAD of ``spacing`` (all the points', or a regular sample of them:
    a tiled run decides it over the whole image, since one tile's spacings
    vary less than the image's and would flag many times more points)."""
    spacing = np.asarray(spacing)[np.isfinite(spacing)]
    if not len(spacing):
        return np.inf
    med = np.median(spacing)
    return float(med + sigmas * max(robust_sigma(spacing - med), 1e-9))


def _midpoints(A1: np.ndarray, A2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
    """(N, 3) midpoints of the rays of the matches, NaN at infinity."""
    X = triangulate(A1, A2, uv1, uv2, method="midpoint")
    finite = np.abs(X[:, 3]) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = X[:, :3] / X[:, 3:]
    xyz[~finite] = np.nan
    return xyz


def height_sigma(cameras, uvs, precision, solve) -> tuple[np.ndarray, np.ndarray]:
    """The 1-sigma height uncertainty (N,) of each track from the precision
    of its matches, propagated through the cameras, and the height's change
    per pixel along the lines (N,, the root sum of squares of the views').

    A track's first view that sees it is its reference; a match measures
    where another view sees the track along the epipolar line of the
    reference observation (the dense search runs along those lines, 002
    section 3), to ``precision[k]`` px (1 sigma, pixels of view ``k``). The
    height's derivative with respect to a one-pixel shift along that line,
    ``dz/ds_k``, is a central difference of ``solve`` (the triangulation
    that made the points) over a shift of half a pixel either way, the line's
    direction taken from the absolute cameras' fundamental matrix; the views'
    terms add in quadrature, ``sigma_z**2 = sum_k (dz/ds_k precision[k])**2``.

    Parameters
    ----------
    cameras : sequence of V (3, 4) arrays
        Absolute (Euclidean) cameras.
    uvs : sequence of V (N, 2) arrays
        NaN rows where a view does not see a track.
    precision : sequence of V (N,) arrays or None
        NaN (or None for a whole view) where a view's position was not
        measured by a match (the reference view).
    solve : callable
        ``solve(uvs) -> (N, 3)`` world points of the tracks.

    Returns
    -------
    sigma, per_px : (N,) arrays
        Metres, and metres per pixel.
    """
    seen = np.array([np.all(np.isfinite(uv), axis=1) for uv in uvs])
    reference = np.argmax(seen, axis=0)
    total = np.zeros(len(reference))
    per_px = np.zeros(len(reference))
    for k, (A, uv, sigma) in enumerate(zip(cameras, uvs, precision)):
        if sigma is None:
            continue
        sigma = np.asarray(sigma, float)
        measured = seen[k] & (reference != k) & np.isfinite(sigma)
        if not measured.any():
            continue
        direction = np.zeros((len(uv), 2))
        for r in np.unique(reference[measured]):
            here = measured & (reference == r)
            lines = np.column_stack([uvs[r][here], np.ones(here.sum())]) @ fundamental_from_cameras(cameras[r], A).T
            along = np.column_stack([-lines[:, 1], lines[:, 0]])
            direction[here] = along / np.linalg.norm(along, axis=1, keepdims=True)
        ends = []
        for half in (0.5, -0.5):
            shifted = list(uvs)
            shifted[k] = np.where(measured[:, None], uv + half * direction, uv)
            ends.append(solve(shifted)[:, 2])
        slope = np.where(measured, ends[0] - ends[1], 0.0)
        total += np.square(slope * np.where(measured, sigma, 0.0))
        per_px += np.square(slope)
    return np.sqrt(total), np.sqrt(per_px)


def world_points(A1: np.ndarray, A2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, gcp_xyz: np.ndarray,
                 precision: np.ndarray | None = None, isolate: bool = True, measured: np.ndarray | None = None
                 ) -> WorldPoints:
    """Triangulate the matches with the absolute cameras and filter them;
    with ``precision`` (N,), the 1-sigma precision of ``uv2`` along its
    epipolar line (px), each point's height uncertainty too
    (:func:`height_sigma`).

    "Behind a camera" means on the other side of it from the ground control
    points, which are seen: with cameras nearly affine (satellites) the
    centre is so far away that the fitted one may lie beyond infinity, on
    the far side, and the plain sign of the depth says nothing. ``isolate``
    False leaves the isolation filter (:func:`isolated`) to the caller;
    ``measured`` (N,) bool: the grid's matches, whose spacings it judges
    (None: all; :func:`neighbour_spacing`).
    """
    xyz = _midpoints(A1, A2, uv1, uv2)
    finite = np.all(np.isfinite(xyz), axis=1)
    err = ray_distance(A1, A2, uv1, uv2)
    front = finite.copy()
    for A in (A1, A2):
        seen_side = np.sign(np.median(depth_sign(A, gcp_xyz)))
        front &= depth_sign(A, np.nan_to_num(xyz)) == seen_side
    sensitivity = None
    if precision is not None:
        sensitivity = height_sigma((A1, A2), (uv1, uv2), (None, precision), lambda uvs: _midpoints(A1, A2, *uvs))
    return _filtered(xyz, err, front, gcp_xyz, sensitivity, isolate, measured)


def _filtered(xyz: np.ndarray, err: np.ndarray, front: np.ndarray, gcp_xyz: np.ndarray,
              sensitivity: tuple[np.ndarray, np.ndarray] | None = None, isolate: bool = True,
              measured: np.ndarray | None = None) -> WorldPoints:
    """The height-range and isolation filters on the points in ``front``
    (the spacings of ``measured`` ones judged, :func:`isolated`)."""
    lo, hi = float(np.min(gcp_xyz[:, 2])), float(np.max(gcp_xyz[:, 2]))
    margin = max(HEIGHT_MARGIN_FACTOR * (hi - lo), HEIGHT_MARGIN_MIN_M)
    in_range = front & (xyz[:, 2] >= lo - margin) & (xyz[:, 2] <= hi + margin)
    lonely = np.zeros(len(xyz), bool)
    if isolate:
        lonely[in_range] = isolated(xyz[in_range], measured=None if measured is None else measured[in_range])
    keep = in_range & ~lonely
    removed = {
        "behind_camera": int(np.count_nonzero(~front)),
        "outside_height_range": int(np.count_nonzero(front & ~in_range)),
        "isolated": int(np.count_nonzero(lonely)),
    }
    sigma, per_px = sensitivity if sensitivity is not None else (np.full(len(xyz), np.nan),) * 2
    return WorldPoints(xyz, err, keep, removed, sigma, per_px)


def rays_least_squares(cameras, uvs, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point closest to all the rays of each track, and how far its rays miss it.

    002 section 4: with three views "the point P is required to be closest
    to three rays"; here, over the ``V`` views that see a point, it minimises
    the sum of squared distances from its rays ``c_k + s d_k``:
    ``sum_k (I - d_k d_k^T) (X - c_k) = 0``, one 3x3 system a point, solved
    relative to ``origin`` so that UTM-sized coordinates keep their digits.
    For two rays this is the midpoint of 002 section 2.4. The cameras must be
    Euclidean (absolute) with finite centres.

    Parameters
    ----------
    cameras : sequence of V (3, 4) arrays
    uvs : sequence of V (N, 2) arrays
        Image points of each track; NaN rows where a view does not see it.
    origin : (3,) array
        A point near the scene (e.g. the ground control's centroid).

    Returns
    -------
    xyz : (N, 3) array
        NaN where fewer than two rays are given or the rays are parallel.
    ray_error : (N,) array
        Twice the RMS distance of the point from its rays (for two rays,
        the length of their common perpendicular, as :func:`ray_distance`).
    """
    origin = np.asarray(origin, float)
    n = len(uvs[0])
    normal = np.zeros((n, 3, 3))
    rhs = np.zeros((n, 3))
    rays = []
    for P, uv in zip(cameras, uvs):
        seen = np.all(np.isfinite(uv), axis=1)
        M, p4 = P[:, :3], P[:, 3]
        offset = -np.linalg.solve(M, p4) - origin  # the camera centre, relative to origin
        d = np.linalg.solve(M, np.column_stack([np.where(seen[:, None], uv, 0.0), np.ones(n)]).T).T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        # Offsets of the rays from the origin, perpendicular to them: the far
        # centre of a satellite camera cancels here, not in the solve.
        perp = offset - np.einsum("ni,i->n", d, offset)[:, None] * d
        proj = np.eye(3) - d[:, :, None] * d[:, None, :]
        normal += np.where(seen[:, None, None], proj, 0.0)
        rhs += np.where(seen[:, None], perp, 0.0)
        rays.append((seen, d, perp))
    count = sum(r[0].astype(int) for r in rays)
    ok = (count >= 2) & (np.linalg.cond(normal) < 1e12)
    rel = np.full((n, 3), np.nan)
    rel[ok] = np.linalg.solve(normal[ok], rhs[ok][..., None])[..., 0]
    sq = np.zeros(n)
    for seen, d, perp in rays:
        gap = rel - perp - np.einsum("ni,ni->n", rel, d)[:, None] * d  # X minus its foot on the ray
        sq += np.where(seen, np.sum(gap**2, axis=1), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        err = 2.0 * np.sqrt(sq / count)
    return rel + origin, np.where(ok, err, np.nan)


def world_points_many(cameras, uvs, gcp_xyz: np.ndarray, precision=None) -> WorldPoints:
    """:func:`world_points` for tracks seen in two or more of ``V`` views.

    ``cameras``: V absolute (3, 4) cameras; ``uvs``: V (N, 2) arrays, NaN
    rows where a view does not see a track. Each point is the one closest
    to all its rays (:func:`rays_least_squares`); it must be in front of
    every camera that sees it, and pass the same filters as a pair's.
    ``precision``: V (N,) arrays (or None for a view), the precision of each
    view's position along the epipolar line of the track's first view, for
    :func:`height_sigma`.
    """
    gcp_xyz = np.asarray(gcp_xyz, float)
    origin = gcp_xyz.mean(axis=0)
    xyz, err = rays_least_squares(cameras, uvs, origin)
    sensitivity = None
    if precision is not None:
        sensitivity = height_sigma(cameras, uvs, precision,
                                   lambda shifted: rays_least_squares(cameras, shifted, origin)[0])
    front = np.all(np.isfinite(xyz), axis=1)
    for A, uv in zip(cameras, uvs):
        seen = np.all(np.isfinite(uv), axis=1)
        seen_side = np.sign(np.median(depth_sign(A, gcp_xyz)))
        front &= ~seen | (depth_sign(A, np.nan_to_num(xyz)) == seen_side)
    return _filtered(xyz, err, front, gcp_xyz, sensitivity)
