"""World points of the matches and their filtering (002 sections 2.4, 2.5, 4).

Owns triangulating every accepted match with the absolute cameras (the
midpoint of 002 section 2.4, exact and fast once the frame is Euclidean; for
points seen in three views the point closest to all their rays, 002 section
4), the ray-intersection distance that the DEM's error layer reports, and the
three filters: points behind a camera, points far outside the height range of
the ground control, and isolated points (a statistical outlier filter in 3-D).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from stereo.geometry.triangulation import ray_distance, triangulate
from stereo.robust import robust_sigma

# A point is too high or too low when it is farther outside the GCPs' height
# range than this many times the range (and at least HEIGHT_MARGIN_MIN_M).
HEIGHT_MARGIN_FACTOR = 1.0
HEIGHT_MARGIN_MIN_M = 20.0

# Statistical outlier filter: a point whose mean distance to its
# OUTLIER_NEIGHBOURS nearest neighbours exceeds the median of that distance by
# OUTLIER_SIGMAS robust sigmas is isolated.
OUTLIER_NEIGHBOURS = 8
OUTLIER_SIGMAS = 6.0


@dataclass(frozen=True)
class WorldPoints:
    """``xyz`` (N, 3) world points of the accepted matches, ``ray_error``
    (N,) the closest distance between the two rays in metres, and ``keep``
    (N,) the points that pass every filter; ``removed`` counts per filter."""

    xyz: np.ndarray
    ray_error: np.ndarray
    keep: np.ndarray
    removed: dict


def depth_sign(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Positive where the Euclidean points ``X`` (N, 3) are in front of the
    finite camera ``P = (M | p4)`` (the third coordinate of ``P X`` times the
    sign of ``det M``)."""
    w = X @ P[2, :3] + P[2, 3]
    return np.sign(w * np.linalg.det(P[:, :3]))


def isolated(xyz: np.ndarray, k: int = OUTLIER_NEIGHBOURS, sigmas: float = OUTLIER_SIGMAS) -> np.ndarray:
    """Points whose mean distance to their ``k`` nearest neighbours is an
    outlier among all points' (median + ``sigmas`` x 1.4826 MAD)."""
    if len(xyz) <= k:
        return np.zeros(len(xyz), bool)
    centred = xyz - xyz.mean(axis=0)
    dist, _ = cKDTree(centred).query(centred, k=k + 1, workers=-1)
    mean = dist[:, 1:].mean(axis=1)
    med = np.median(mean)
    mad = robust_sigma(mean - med)
    return mean > med + sigmas * max(mad, 1e-9)


def world_points(A1: np.ndarray, A2: np.ndarray, uv1: np.ndarray, uv2: np.ndarray, gcp_xyz: np.ndarray) -> WorldPoints:
    """Triangulate the matches with the absolute cameras and filter them.

    "Behind a camera" means on the other side of it from the ground control
    points, which are seen: with cameras nearly affine (satellites) the
    centre is so far away that the fitted one may lie beyond infinity, on
    the far side, and the plain sign of the depth says nothing.
    """
    X = triangulate(A1, A2, uv1, uv2, method="midpoint")
    finite = np.abs(X[:, 3]) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        xyz = X[:, :3] / X[:, 3:]
    xyz[~finite] = np.nan
    err = ray_distance(A1, A2, uv1, uv2)
    front = finite.copy()
    for A in (A1, A2):
        seen_side = np.sign(np.median(depth_sign(A, gcp_xyz)))
        front &= depth_sign(A, np.nan_to_num(xyz)) == seen_side
    return _filtered(xyz, err, front, gcp_xyz)


def _filtered(xyz: np.ndarray, err: np.ndarray, front: np.ndarray, gcp_xyz: np.ndarray) -> WorldPoints:
    """The height-range and isolation filters on the points in ``front``."""
    lo, hi = float(np.min(gcp_xyz[:, 2])), float(np.max(gcp_xyz[:, 2]))
    margin = max(HEIGHT_MARGIN_FACTOR * (hi - lo), HEIGHT_MARGIN_MIN_M)
    in_range = front & (xyz[:, 2] >= lo - margin) & (xyz[:, 2] <= hi + margin)
    lonely = np.zeros(len(xyz), bool)
    lonely[in_range] = isolated(xyz[in_range])
    keep = in_range & ~lonely
    removed = {
        "behind_camera": int(np.count_nonzero(~front)),
        "outside_height_range": int(np.count_nonzero(front & ~in_range)),
        "isolated": int(np.count_nonzero(lonely)),
    }
    return WorldPoints(xyz, err, keep, removed)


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


def world_points_many(cameras, uvs, gcp_xyz: np.ndarray) -> WorldPoints:
    """:func:`world_points` for tracks seen in two or more of ``V`` views.

    ``cameras``: V absolute (3, 4) cameras; ``uvs``: V (N, 2) arrays, NaN
    rows where a view does not see a track. Each point is the one closest
    to all its rays (:func:`rays_least_squares`); it must be in front of
    every camera that sees it, and pass the same filters as a pair's.
    """
    gcp_xyz = np.asarray(gcp_xyz, float)
    xyz, err = rays_least_squares(cameras, uvs, gcp_xyz.mean(axis=0))
    front = np.all(np.isfinite(xyz), axis=1)
    for A, uv in zip(cameras, uvs):
        seen = np.all(np.isfinite(uv), axis=1)
        seen_side = np.sign(np.median(depth_sign(A, gcp_xyz)))
        front &= ~seen | (depth_sign(A, np.nan_to_num(xyz)) == seen_side)
    return _filtered(xyz, err, front, gcp_xyz)
