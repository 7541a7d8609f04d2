"""Dense matching on a regular grid over the overlap (002 section 3: "exhaustive
searching is done to compute match points on a closely spaced grid").

Owns running the coarse-to-fine epipolar search of :mod:`stereo.match.epipolar`
on one window (tile) of the first image at a time, with the matching window of
the second image, so that large images can be tiled and the tiles spread over
processes; the whole image is one tile by default.
"""

from __future__ import annotations

from dataclasses import dataclass, fields as dataclass_fields, replace

import numpy as np
from scipy.spatial import cKDTree

from stereo.config import MatchingConfig
from stereo.geometry.projection import apply_homography
from stereo.match.epipolar import ParallaxFields, fields_to_matches, grid_points, match_fields, warp_to_first
from stereo.match.pyramid import build_pyramid, mask_pyramid, pyramid_depth
from stereo.match.sgm import semi_global_settings
from stereo.match.slanted import slanted_measure, step_zone, with_backward


@dataclass(frozen=True)
class DenseMatches:
    """Grid points of the first image ``uv1`` with matches ``uv2`` (N, 2) on
    the searched epipolar lines, the matches ``across`` (N, 2) moved by their
    measured offsets across the lines, scores (N,), reject codes (N,)
    (0 = accepted) and whether each lies near a parallax step (N,),
    :func:`~stereo.match.slanted.step_zone`, and the 1-sigma precision (N,)
    of ``uv2`` along its epipolar line, in pixels of the second image
    (:func:`~stereo.match.epipolar.precision_along`)."""

    uv1: np.ndarray
    uv2: np.ndarray
    across: np.ndarray
    score: np.ndarray
    reason: np.ndarray
    near_step: np.ndarray
    precision: np.ndarray

    @classmethod
    def concatenate(cls, parts: list[DenseMatches]) -> DenseMatches:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclass_fields(cls)))


# The coarsest level's search covers the seeds' parallax as their neighbours
# predict it (leave-one-out) to this percentile of its error, in that level's
# pixels plus one, at least matching.search_radius and at most
# MAX_COARSE_RADIUS: over mountains the seeds' parallax varies by hundreds of
# pixels and a fixed radius misses the steep parts, while a much wider 1-D
# search at the coarsest level finds false peaks.
COARSE_PERCENTILE = 99.0
MAX_COARSE_RADIUS = 12
SEED_NEIGHBOURS = 7  # seeds that predict a parallax (_coarse_prediction), and each other (leave-one-out)


def coarse_search_radius(seed_uv: np.ndarray, seed_t: np.ndarray, level: int, matching: MatchingConfig) -> int:
    """The coarsest level's search radius (that level's px) from how well the
    seeds ``seed_uv`` (S, 2) with parallaxes ``seed_t`` (S,) predict each
    other (see :data:`COARSE_PERCENTILE`)."""
    if len(seed_t) <= SEED_NEIGHBOURS:
        return matching.search_radius
    _, idx = cKDTree(seed_uv).query(seed_uv, k=SEED_NEIGHBOURS + 1)
    error = np.abs(np.median(seed_t[idx[:, 1:]], axis=1) - seed_t)
    reach = np.percentile(error, COARSE_PERCENTILE) / 2.0**level
    return int(np.clip(np.ceil(reach) + 1, matching.search_radius, MAX_COARSE_RADIUS))


def _translation(du: float, dv: float) -> np.ndarray:
    return np.array([[1.0, 0.0, du], [0.0, 1.0, dv], [0.0, 0.0, 1.0]])


def predicted_parallax(uv1: np.ndarray, uv2: np.ndarray, M_I: np.ndarray, epipole1: np.ndarray) -> np.ndarray:
    """Parallax ``t`` (N,) of matches along the epipolar direction, in the
    frame of the second image warped back by ``M_I``: ``M_I^-1 u' = u + t d(u)``."""
    back = np.column_stack(apply_homography(np.linalg.inv(M_I), uv2[:, 0], uv2[:, 1]))
    ex, ey, ew = epipole1
    d = np.column_stack([ex - ew * uv1[:, 0], ey - ew * uv1[:, 1]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.einsum("ij,ij->i", back - uv1, d)


def _coarse_prediction(seed_uv: np.ndarray, seed_t: np.ndarray, shape: tuple[int, int], level: int) -> np.ndarray:
    """Seed parallaxes spread over the coarsest grid (median of the
    :data:`SEED_NEIGHBOURS` nearest seeds), in that level's pixels."""
    h, w = shape
    if len(seed_t) == 0:
        return np.zeros(shape, np.float32)
    v, u = np.mgrid[0:h, 0:w]
    grid = np.column_stack([u.ravel(), v.ravel()]) * 2.0**level
    k = min(SEED_NEIGHBOURS, len(seed_t))
    _, idx = cKDTree(seed_uv).query(grid, k=k)
    t = np.median(seed_t[idx.reshape(len(grid), k)], axis=1) / 2.0**level
    return t.reshape(shape).astype(np.float32)


def _refined_near_steps(fields: ParallaxFields, zone: np.ndarray, image1: np.ndarray, mask1: np.ndarray,
                        image2: np.ndarray, mask2: np.ndarray, H: np.ndarray, matching: MatchingConfig,
                        origin: tuple[int, int]) -> ParallaxFields:
    """``fields`` with the parallax of the grid points in the step ``zone``
    measured again by :func:`stereo.match.slanted.slanted_measure` in the
    first image, and with two planes, in the second image too
    (:func:`stereo.match.slanted.with_backward`), in windows of
    ``matching.discontinuity_refine_window`` px."""
    valid = fields.reason == 0
    rows, cols = grid_points(fields.parallax.shape, matching.grid_step, origin)
    keep = zone[rows, cols]
    rows, cols = rows[keep], cols[keep]
    window = matching.discontinuity_refine_window
    forward = slanted_measure(image1, valid, image2, mask2.astype(np.float32), H, fields.direction, fields.parallax,
                              rows, cols, window)
    warped, warped_mask = warp_to_first(image2, mask2, H, image1.shape)
    parallax = fields.parallax.copy()
    parallax[rows, cols] = with_backward(forward, rows, cols, fields.direction, warped, warped_mask, image1, mask1,
                                         fields.second_parallax, window)
    return replace(fields, parallax=parallax)


def match_region(
    image1: np.ndarray,
    mask1: np.ndarray,
    image2: np.ndarray,
    mask2: np.ndarray,
    M_I: np.ndarray,
    epipole1: np.ndarray,
    seed_uv: np.ndarray,
    seed_t: np.ndarray,
    matching: MatchingConfig,
    *,
    region: tuple[int, int, int, int] | None = None,
    coarse_radius: int | None = None,
) -> DenseMatches:
    """Dense epipolar matches of the grid points of ``region`` = (col0, row0,
    col1, row1) of the first image (default: all of it), on the grid, with
    the windows and the second choice at discontinuities of ``matching``.

    ``seed_uv`` (S, 2) with parallaxes ``seed_t`` (S,) (from the interest-point
    matches, :func:`predicted_parallax`) predict the parallax at the coarsest
    level, searched over ``+-coarse_radius`` px of that level (default
    ``matching.search_radius``; :func:`coarse_search_radius`). The tile is
    matched with a margin around it so that windows and coarse levels see the
    same context as for the whole image.
    """
    window, min_size, grid_step = matching.window, matching.pyramid_min_size, matching.grid_step
    semi_global = semi_global_settings(matching)
    h1, w1 = image1.shape
    c0, r0, c1, r1 = region if region is not None else (0, 0, w1, h1)
    margin = window + 2 * 2 ** pyramid_depth((r1 - r0, c1 - c0), min_size)
    a0, b0 = max(0, c0 - margin), max(0, r0 - margin)
    a1, b1 = min(w1, c1 + margin), min(h1, r1 + margin)
    crop1, cmask1 = image1[b0:b1, a0:a1], mask1[b0:b1, a0:a1]
    # The second image's window: where M_I takes the tile, widened by the margin.
    corners = np.array([[a0, b0], [a1, b0], [a0, b1], [a1, b1]], float)
    cu, cv = apply_homography(M_I, corners[:, 0], corners[:, 1])
    h2, w2 = image2.shape
    scale = max(1.0, np.sqrt(abs(np.linalg.det(M_I[:2, :2] / M_I[2, 2]))))
    m2 = int(np.ceil(margin * scale))
    p0 = int(np.clip(np.floor(cu.min()) - m2, 0, w2))
    q0 = int(np.clip(np.floor(cv.min()) - m2, 0, h2))
    p1 = int(np.clip(np.ceil(cu.max()) + m2, 0, w2))
    q1 = int(np.clip(np.ceil(cv.max()) + m2, 0, h2))
    empty = DenseMatches(np.empty((0, 2)), np.empty((0, 2)), np.empty((0, 2)), np.empty(0), np.empty(0, np.uint8),
                         np.empty(0, bool), np.empty(0))
    if p1 - p0 < window or q1 - q0 < window:
        return empty
    crop2, cmask2 = image2[q0:q1, p0:p1], mask2[q0:q1, p0:p1]
    M_tile = _translation(-p0, -q0) @ M_I @ _translation(a0, b0)
    e_tile = _translation(-a0, -b0) @ epipole1
    levels = pyramid_depth(crop1.shape, min_size)
    pyr1, pyr2 = build_pyramid(crop1, levels), build_pyramid(crop2, levels)
    masks1, masks2 = mask_pyramid(cmask1, levels), mask_pyramid(cmask2, levels)
    t0 = _coarse_prediction(seed_uv - [a0, b0], seed_t, pyr1[-1].shape, levels - 1)
    fields = match_fields(pyr1, masks1, pyr2, masks2, M_tile, e_tile, t0, matching, coarse_radius)
    refine = semi_global is not None and semi_global.refine_window
    zone = step_zone(fields.parallax, fields.reason == 0, semi_global.refine_window if refine else window)
    if refine:
        fields = _refined_near_steps(fields, zone, pyr1[0], masks1[0], pyr2[0], masks2[0], M_tile, matching,
                                     (a0, b0))
    uv1, uv2, across, score, reason, precision = fields_to_matches(fields, M_I, grid_step, origin=(a0, b0))
    rows, cols = grid_points(fields.parallax.shape, grid_step, (a0, b0))  # fields_to_matches' order
    near_step = zone[rows, cols]
    inside = (uv1[:, 0] >= c0) & (uv1[:, 0] < c1) & (uv1[:, 1] >= r0) & (uv1[:, 1] < r1)
    return DenseMatches(uv1[inside], uv2[inside], across[inside], score[inside], reason[inside], near_step[inside],
                        precision[inside])
