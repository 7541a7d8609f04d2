"""World points of the matches and their filtering (002 sections 2.4, 2.5).

Owns triangulating every accepted match with the absolute cameras (the
midpoint of 002 section 2.4, exact and fast once the frame is Euclidean),
the ray-intersection distance that the DEM's error layer reports, and the
three filters: points behind a camera, points far outside the height range of
the ground control, and isolated points (a statistical outlier filter in 3-D).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from stereo.geometry.triangulation import ray_distance, triangulate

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
    dist, _ = cKDTree(centred).query(centred, k=k + 1)
    mean = dist[:, 1:].mean(axis=1)
    med = np.median(mean)
    mad = 1.4826 * np.median(np.abs(mean - med))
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
