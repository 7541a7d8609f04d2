"""Dense matching on a regular grid over the overlap (002 section 3: "exhaustive
searching is done to compute match points on a closely spaced grid").

Owns running the coarse-to-fine epipolar search of :mod:`stereo.match.epipolar`
on one window (tile) of the first image at a time, with the matching window of
the second image, so that large images can be tiled and the tiles spread over
processes; the whole image is one tile by default.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from dataclasses import fields as dataclass_fields

import cv2
import numpy as np
from scipy.spatial import cKDTree

from stereo.config import MatchingConfig
from stereo.geometry.projection import apply_homography, translation
from stereo.match.bandwidth import blurred, gaussian_kernel
from stereo.match.epipolar import (
    CONCURRENT_MAX_PIXELS,
    MAX_BACKWARD_MARGIN,
    REJECT_OUTSIDE,
    SEARCH_CORE,
    ParallaxFields,
    both_ways,
    fields_to_matches,
    grid_points,
    match_fields,
    round_trip,
    search_level,
    warp_to_first,
)
from stereo.match.lsq import refine_along_lines
from stereo.match.pyramid import build_pyramid, mask_pyramid, pyramid_depth
from stereo.match.sgm import semi_global_settings
from stereo.match.slanted import (
    bending,
    plane_departure,
    shaped_measure,
    slanted_measure,
    smoothed_field,
    step_zone,
    with_backward,
)


@dataclass(frozen=True)
class DenseMatches:
    """Grid points of the first image ``uv1`` with matches ``uv2`` (N, 2) on
    the searched epipolar lines, the matches ``across`` (N, 2) moved by their
    measured offsets across the lines, scores (N,), reject codes (N,)
    (0 = accepted) and whether each lies near a parallax step (N,),
    :func:`~stereo.match.slanted.step_zone`, the 1-sigma precision (N,)
    of ``uv2`` along its epipolar line, in pixels of the second image
    (:func:`~stereo.match.epipolar.precision_along`), and whether each was
    found by a retry (N,), :func:`~stereo.match.epipolar.retry_rejected`,
    and whether each is a fill point off the grid (N,), :func:`fill_points`.
    Neither the matches near steps nor those of retries, the less precise,
    move the geometry: ``Q``'s refit leaves both out, and the GCPs are moved
    onto the first searches' matches only. The fill points move nothing but
    the DEM's empty cells (:class:`~stereo.match.pipeline.MatchResult`)."""

    uv1: np.ndarray
    uv2: np.ndarray
    across: np.ndarray
    score: np.ndarray
    reason: np.ndarray
    near_step: np.ndarray
    precision: np.ndarray
    retried: np.ndarray
    fill: np.ndarray

    @classmethod
    def concatenate(cls, parts: list[DenseMatches]) -> DenseMatches:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclass_fields(cls)))

    @classmethod
    def empty(cls) -> DenseMatches:
        """No grid points (a tile whose second window misses the second image)."""
        return cls(np.empty((0, 2)), np.empty((0, 2)), np.empty((0, 2)), np.empty(0), np.empty(0, np.uint8),
                   np.empty(0, bool), np.empty(0), np.empty(0, bool), np.empty(0, bool))


# The coarsest level's search covers the seeds' parallax as their neighbours
# predict it (leave-one-out) to this percentile of its error, in that level's
# pixels plus one, at least matching.search_radius and at most
# MAX_COARSE_RADIUS: over mountains the seeds' parallax varies by hundreds of
# pixels and a fixed radius misses the steep parts, while a much wider 1-D
# search at the coarsest level finds false peaks.
COARSE_PERCENTILE = 99.0
MAX_COARSE_RADIUS = 12
SEED_NEIGHBOURS = 7  # seeds that predict a parallax (_coarse_prediction), and each other (leave-one-out)
# With matching.window_shape_sigma, the grid points whose smoothed field departs
# from a plane over a window by more than this (RMS, px) are measured again with
# shaped windows. On the smooth sample pair hills the field's own noise bends it
# by less at most points, and shaped windows measure it worse; the corpus's
# mountains bend by several times more. At this threshold scripts/error_budget.py
# finds hills' matches as they were and the mountains' better. The second pass
# (_second_pass) takes its matches where the field bends by as much.
BEND_PX = 0.05
# The second pass (_second_pass) searches this far around its prediction: a
# smoothed field is off by a fraction of a pixel where it is off at all.
SECOND_PASS_RADIUS = 1
# The smoothing of the field before its bending chooses where the
# least-squares stage refines it (the second pass's default sigma).
LSQ_BEND_SIGMA = 1.5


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


def tile_margin(shape: tuple[int, int], matching: MatchingConfig) -> int:
    """Pixels around a tile of ``shape`` (rows, cols) that its matching reads
    as well: the window and the reach of the coarsest level's kernels, so
    that a tile's grid points see the context they see in the whole image."""
    return matching.window + 2 * 2 ** pyramid_depth(shape, matching.pyramid_min_size)


def tile_window(region: tuple[int, int, int, int], shape: tuple[int, int], matching: MatchingConfig
                ) -> tuple[int, int, int, int]:
    """The window (col0, row0, col1, row1) of an image of ``shape`` that the
    tile ``region`` is matched in: the region and its :func:`tile_margin`,
    clipped to the image, its first column and row moved back to a multiple
    of the coarsest level's pixel, so that the tile's grid points and the
    pixels of every level of its pyramid are those of the whole image's."""
    c0, r0, c1, r1 = region
    h, w = shape
    margin = tile_margin((r1 - r0, c1 - c0), matching)
    align = 2 ** (pyramid_depth((r1 - r0, c1 - c0), matching.pyramid_min_size) - 1)
    align = align * matching.grid_step // math.gcd(align, matching.grid_step)
    a0, b0 = max(0, c0 - margin) // align * align, max(0, r0 - margin) // align * align
    return a0, b0, min(w, c1 + margin), min(h, r1 + margin)


def second_window(window1: tuple[int, int, int, int], M_I: np.ndarray, widen: float, shape2: tuple[int, int]
                  ) -> tuple[int, int, int, int]:
    """The second image's window (col0, row0, col1, row1), clipped to it, that
    ``M_I`` takes ``window1`` to, widened by ``widen`` px of the first image
    (times ``M_I``'s scale)."""
    a0, b0, a1, b1 = window1
    corners = np.array([[a0, b0], [a1, b0], [a0, b1], [a1, b1]], float)
    cu, cv = apply_homography(M_I, corners[:, 0], corners[:, 1])
    h2, w2 = shape2
    scale = max(1.0, np.sqrt(abs(np.linalg.det(M_I[:2, :2] / M_I[2, 2]))))
    m2 = int(np.ceil(widen * scale))
    return (int(np.clip(np.floor(cu.min()) - m2, 0, w2)), int(np.clip(np.floor(cv.min()) - m2, 0, h2)),
            int(np.clip(np.ceil(cu.max()) + m2, 0, w2)), int(np.clip(np.ceil(cv.max()) + m2, 0, h2)))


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


def fill_points(reason: np.ndarray, rows: np.ndarray, cols: np.ndarray, radius: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (F,) of the fill points of fields whose reject codes
    (per pixel) are ``reason``, on a grid ``rows``, ``cols`` (N,): the
    pixels off the grid whose own match is accepted within ``radius`` px (a
    square) of a grid point rejected on its score, texture or round trip
    (not one outside the second image); none for ``radius`` 0.

    Where grid points fail together (steep slopes foreshortened in the first
    image, walls, roof edges) the pixels between them that match narrow the
    DEM's holes until ``dem.fill_max_px`` bridges them: on the corpus of
    ``scripts/bench_corpus.py`` they add as much completeness as a match at
    every pixel (``configs/fine_grid.yaml``), with fewer points. Those beside
    the accepted grid points count: leaving them out (only pixels with no
    accepted grid point around them) loses most of it, and a least score
    above ``matching.min_score`` for them (0.7, 0.8) trades it for little
    accuracy. They are the less precise matches of hard ground, so they
    enter only the DEM's empty cells and move no geometry."""
    if radius == 0:
        return np.empty(0, rows.dtype), np.empty(0, cols.dtype)
    code = reason[rows, cols]
    failed = (code != 0) & (code != REJECT_OUTSIDE)
    seeds = np.zeros(reason.shape, np.uint8)
    seeds[rows[failed], cols[failed]] = 1
    near = cv2.dilate(seeds, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)).astype(bool)
    near[rows, cols] = False
    return np.nonzero(near & (reason == 0))


def _refined_near_steps(fields: ParallaxFields, zone: np.ndarray, image1: np.ndarray, mask1: np.ndarray,
                        image2: np.ndarray, mask2: np.ndarray, H: np.ndarray, warped2: tuple[np.ndarray, np.ndarray],
                        matching: MatchingConfig, points: tuple[np.ndarray, np.ndarray]
                        ) -> tuple[ParallaxFields, np.ndarray]:
    """``fields`` with the parallax of the ``points`` (rows, cols) in the step ``zone``
    measured again by :func:`stereo.match.slanted.slanted_measure` in the
    first image, and with two planes, in the second image too
    (:func:`stereo.match.slanted.with_backward`; ``warped2``: the second
    image and its mask on the first's grid, :func:`warp_to_first`), in
    windows of ``matching.discontinuity_refine_window`` px; and the pixels
    (bool (h, w)) whose measurement came from two planes."""
    valid = fields.reason == 0
    rows, cols = points
    keep = zone[rows, cols]
    rows, cols = rows[keep], cols[keep]
    window = matching.discontinuity_refine_window
    forward = slanted_measure(image1, valid, image2, mask2.astype(np.float32), H, fields.direction, fields.parallax,
                              rows, cols, window)
    warped, warped_mask = warped2
    parallax = fields.parallax.copy()
    parallax[rows, cols] = with_backward(forward, rows, cols, fields.direction, warped, warped_mask, image1, mask1,
                                         fields.second_parallax, window)
    two_planes = np.zeros(parallax.shape, bool)
    two_planes[rows[forward.two_planes], cols[forward.two_planes]] = True
    return replace(fields, parallax=parallax), two_planes


def _shaped_where_bending(fields: ParallaxFields, zone: np.ndarray, image1: np.ndarray, mask1: np.ndarray,
                          image2: np.ndarray, mask2: np.ndarray, H: np.ndarray, warped2: tuple[np.ndarray, np.ndarray],
                          matching: MatchingConfig, points: tuple[np.ndarray, np.ndarray]) -> ParallaxFields:
    """``fields`` with the parallax of the accepted ``points`` (rows, cols) outside the step
    ``zone`` where the field bends (:func:`stereo.match.slanted.bending`
    above :data:`BEND_PX` over a ``matching.window``) measured again both
    ways by :func:`stereo.match.slanted.shaped_measure` with windows along
    the field smoothed by ``matching.window_shape_sigma``: the first image's
    windows along its field, the second image's (``warped2``, warped
    through ``H`` onto the first's grid) along its own, and where the round trip closes within
    ``matching.lr_tolerance``, the mean of the two (as
    :func:`stereo.match.epipolar.both_ways` takes them for the rest of the
    field), else the first's alone; each where its shaped window correlates
    better than the square one.

    Both ways because one way only, a shaped measurement replaces the
    square windows' mean of both ways by a single measurement, which on
    ``hills`` errs more (``scripts/error_budget.py``)."""
    sigma, window, d = matching.window_shape_sigma, matching.window, fields.direction
    valid = fields.reason == 0
    rows, cols = points
    keep = (valid & ~zone & (bending(fields.parallax, valid, sigma, window) > BEND_PX))[rows, cols]
    rows, cols = rows[keep], cols[keep]
    if rows.size == 0:
        return fields
    forward, taken = shaped_measure(image1, valid, image2, mask2.astype(np.float32), H, d, fields.parallax, rows,
                                    cols, window, sigma, matching.min_score)
    rows, cols, forward = rows[taken], cols[taken], forward[taken]
    warped, warped_mask = warped2
    s = fields.second_parallax
    valid_b = np.isfinite(s) & (warped_mask > 0)
    s = np.where(valid_b, s, 0.0).astype(np.float32)
    back_rows, back_cols = np.nonzero(valid_b & (bending(s, valid_b, sigma, window) > BEND_PX))
    s[back_rows, back_cols] = shaped_measure(warped, valid_b, image1, mask1.astype(np.float32), None, d, s,
                                             back_rows, back_cols, window, sigma, matching.min_score)[0]
    t = fields.parallax.copy()
    t[rows, cols] = forward
    lr, s_back = round_trip(t, np.where(valid_b, s, np.nan).astype(np.float32), d)
    closes = lr[rows, cols] <= matching.lr_tolerance
    t[rows, cols] = both_ways(forward, s_back[rows, cols], closes)
    return replace(fields, parallax=t)


def _second_pass(fields: ParallaxFields, zone: np.ndarray, image1: np.ndarray, mask1: np.ndarray,
                 image2: np.ndarray, mask2: np.ndarray, H: np.ndarray, warped2: tuple[np.ndarray, np.ndarray],
                 matching: MatchingConfig) -> ParallaxFields:
    """``fields`` with the finest level searched again, both ways, over
    +-:data:`SECOND_PASS_RADIUS` px, with windows along its own fields
    smoothed by ``matching.second_pass_sigma``
    (:func:`stereo.match.slanted.smoothed_field`):
    the second image's (``warped2``, warped through ``H`` onto the first's
    grid) along its own; taken at the accepted pixels outside the step
    ``zone`` where the field bends (:func:`stereo.match.slanted.bending`
    above :data:`BEND_PX`, measured on that smoothed field) whose new round trip closes within
    ``matching.lr_tolerance``, as the mean of both ways
    (:func:`~stereo.match.epipolar.both_ways`).

    The search reports the prediction at a window's centre plus the shift
    that aligns the window as a whole, so the part of the prediction's error
    that varies within a window comes back into the match. The finest
    level's prediction is the level above's field, which misses the relief
    between its pixels; its own field has that relief, and the smoothing
    keeps its noise out (windows along the true field would measure as
    ``scripts/error_budget.py``'s ceiling does). Across steps the smoothed
    field is no surface, and those pixels keep their match (the slanted
    stage measures them). Where the field hardly bends the level above's
    field already has its shape, and the second pass only adds the finest
    level's noise (taken there too, the smooth ``hills`` and the real
    Pleiades triplet measured worse, ``scripts/bench_run.py``). Searched
    once: repeated without the smoothing, each pass fed its own noise back
    and the error grew. ``scripts/bench_corpus.py`` decides it."""
    sigma, window, d = matching.second_pass_sigma, matching.window, fields.direction
    good = fields.reason == 0
    warped, warped_mask = warped2
    s = fields.second_parallax
    valid_b = np.isfinite(s) & (warped_mask > 0)
    # Both searches in two threads, as match_fields runs its own.
    smoothed = smoothed_field(fields.parallax, good, sigma)
    with ThreadPoolExecutor(max_workers=2 if image1.size <= CONCURRENT_MAX_PIXELS else 1) as pool:
        t_new = pool.submit(search_level, image1, image2, mask2.astype(np.float32), H, d, smoothed,
                            SECOND_PASS_RADIUS, window, matching.min_texture, None, SEARCH_CORE)
        s_new = pool.submit(search_level, warped, image1, mask1.astype(np.float32), None, d,
                            smoothed_field(np.where(valid_b, s, 0.0), valid_b, sigma), SECOND_PASS_RADIUS, window,
                            matching.min_texture, None, SEARCH_CORE)
        forward, _, interior, inside, _, _ = t_new.result()
        backward, _, interior_b, inside_b, _, _ = s_new.result()
    s = np.where(valid_b & interior_b & inside_b, backward, s).astype(np.float32)
    lr, s_back = round_trip(forward, np.where(valid_b, s, np.nan).astype(np.float32), d)
    bends = plane_departure(smoothed, window) > BEND_PX  # the bending of the field the windows followed
    take = good & ~zone & bends & interior & inside & (lr <= matching.lr_tolerance)
    t = np.where(take, both_ways(forward, s_back, take), fields.parallax).astype(np.float32)
    return replace(fields, parallax=t, second_parallax=s)


def _least_squares_where_bending(fields: ParallaxFields, image1: np.ndarray, mask1: np.ndarray, image2: np.ndarray,
                                 mask2: np.ndarray, H: np.ndarray, two_planes: np.ndarray, matching: MatchingConfig
                                 ) -> ParallaxFields:
    """``fields`` with the accepted pixels where the field bends
    (:func:`stereo.match.slanted.bending` of the field smoothed by
    :data:`LSQ_BEND_SIGMA`, above :data:`BEND_PX` over a
    ``matching.window``) refined by least squares along the lines
    (:func:`stereo.match.lsq.refine_along_lines`, over a Gaussian of
    ``matching.lsq_sigma`` px), but for the matches the slanted stage
    measured on ``two_planes``.

    Where the field hardly bends, correlation's windows, both ways, measure
    better than the refinement's single way (the flat corpus scenes lost).
    Beside a parallax step the slanted stage's two planes measure better
    than sums that straddle the step (the towns of the corpus lost with
    them refined); on a steep slope its second plane is a slope split in two
    and the refinement measures it better, but those matches are not told
    apart and keep the slanted measurement. ``scripts/bench_corpus.py``
    decides both."""
    good = fields.reason == 0
    bends = bending(fields.parallax, good, LSQ_BEND_SIGMA, matching.window) > BEND_PX
    parallax = refine_along_lines(image1, mask1, image2, mask2, H, fields.direction, fields.parallax,
                                  good & bends & ~two_planes, matching.lsq_sigma)
    return replace(fields, parallax=parallax)


Frame = tuple[tuple[int, int, int, int], tuple[int, int]]  # a window (col0, row0, col1, row1) of an image of a shape


def seal_cuts(mask: np.ndarray, window: tuple[int, int, int, int], shape: tuple[int, int], band: int) -> np.ndarray:
    """``mask`` of the ``window`` (col0, row0, col1, row1) of an image of
    ``shape`` (rows, cols), with the ``band`` px along each side of the
    window that cuts through the image set to 0 (sides on the image's own
    edges are left as they are). The finest level's windows may reach past
    the target's edge, where they see it mirrored
    (:data:`~stereo.match.epipolar.SEARCH_CORE`): past a cut the image goes
    on, and a tile must match there as the whole image does, with whole
    windows inside what it read."""
    c0, r0, c1, r1 = window
    h, w = shape
    sealed = mask.copy()
    if c0 > 0:
        sealed[:, :band] = False
    if r0 > 0:
        sealed[:band, :] = False
    if c1 < w:
        sealed[:, max(0, sealed.shape[1] - band):] = False
    if r1 < h:
        sealed[max(0, sealed.shape[0] - band):, :] = False
    return sealed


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
    parallax_reach: float = 0.0,
    frames: tuple[Frame, Frame] | None = None,
    first_blur: np.ndarray,
    backward_margin: float = MAX_BACKWARD_MARGIN,
) -> DenseMatches:
    """Dense epipolar matches of the grid points of ``region`` = (col0, row0,
    col1, row1) of the first image (default: all of it), on the grid, with
    the windows and the second choice at discontinuities of ``matching``.

    ``seed_uv`` (S, 2) with parallaxes ``seed_t`` (S,) (from the interest-point
    matches, :func:`predicted_parallax`) predict the parallax at the coarsest
    level, searched over ``+-coarse_radius`` px of that level (default
    ``matching.search_radius``; :func:`coarse_search_radius`). The tile is
    matched with a margin around it so that windows and coarse levels see the
    same context as for the whole image; the second image's window is where
    ``M_I`` takes the tile and its margin, widened by ``parallax_reach`` px
    (how far the parallax goes off ``M_I`` there: the search reads that far).
    ``frames``: where ``image1`` and ``image2`` lie in their whole images
    when they are windows of them (a tile read by window), for the cut edges
    (:func:`seal_cuts`); default: they are the whole images. ``first_blur``:
    the covariance (2, 2) of the blur that brings the first image's finest
    level to the second's resolution (:func:`stereo.match.bandwidth.pair_blur`,
    one for all the tiles of a pair); a tile matched on one level (smaller
    than twice ``matching.pyramid_min_size``) is not blurred.
    ``backward_margin``: how far the second image's search may reach past
    the first image's edges (:func:`~stereo.match.epipolar.match_fields`).
    """
    window, min_size, grid_step = matching.window, matching.pyramid_min_size, matching.grid_step
    semi_global = semi_global_settings(matching)
    h1, w1 = image1.shape
    c0, r0, c1, r1 = region if region is not None else (0, 0, w1, h1)
    margin = tile_margin((r1 - r0, c1 - c0), matching)
    a0, b0, a1, b1 = tile_window((c0, r0, c1, r1), (h1, w1), matching)
    crop1, cmask1 = image1[b0:b1, a0:a1], mask1[b0:b1, a0:a1]
    p0, q0, p1, q1 = second_window((a0, b0, a1, b1), M_I, margin + parallax_reach, image2.shape)
    if p1 - p0 < window or q1 - q0 < window:
        return DenseMatches.empty()
    crop2, cmask2 = image2[q0:q1, p0:p1], mask2[q0:q1, p0:p1]
    M_tile = translation(-p0, -q0) @ M_I @ translation(a0, b0)
    e_tile = translation(-a0, -b0) @ epipole1
    levels = pyramid_depth(crop1.shape, min_size)
    pyr1, pyr2 = build_pyramid(crop1, levels), build_pyramid(crop2, levels)
    masks1, masks2 = mask_pyramid(cmask1, levels), mask_pyramid(cmask2, levels)
    (f1, shape1), (f2, shape2) = frames or (((0, 0, w1, h1), (h1, w1)), ((0, 0, *image2.shape[::-1]), image2.shape))
    if levels > 1:  # a level 0 that is the coarsest searches widely, and needs all its detail
        pyr1[0] = blurred(pyr1[0], masks1[0], gaussian_kernel(first_blur))
    masks1[0] = seal_cuts(masks1[0], (f1[0] + a0, f1[1] + b0, f1[0] + a1, f1[1] + b1), shape1, window // 2)
    masks2[0] = seal_cuts(masks2[0], (f2[0] + p0, f2[1] + q0, f2[0] + p1, f2[1] + q1), shape2, window // 2)
    t0 = _coarse_prediction(seed_uv - [a0, b0], seed_t, pyr1[-1].shape, levels - 1)
    fields = match_fields(pyr1, masks1, pyr2, masks2, M_tile, e_tile, t0, matching, coarse_radius, backward_margin)
    grid_rows, grid_cols = grid_points(fields.parallax.shape, grid_step, (a0, b0))
    fill_rows, fill_cols = fill_points(fields.reason, grid_rows, grid_cols, matching.fill_points_px)
    rows, cols = np.concatenate([grid_rows, fill_rows]), np.concatenate([grid_cols, fill_cols])
    refine = semi_global is not None and semi_global.refine_window
    zone = step_zone(fields.parallax, fields.reason == 0, semi_global.refine_window if refine else window)
    if refine or matching.window_shape_sigma > 0 or matching.second_pass_sigma > 0:
        warped2 = warp_to_first(pyr2[0], masks2[0], M_tile, pyr1[0].shape)  # the second image on the first's grid
    if matching.second_pass_sigma > 0:
        fields = _second_pass(fields, zone, pyr1[0], masks1[0], pyr2[0], masks2[0], M_tile, warped2, matching)
    two_planes = np.zeros(fields.parallax.shape, bool)
    if refine:
        fields, two_planes = _refined_near_steps(fields, zone, pyr1[0], masks1[0], pyr2[0], masks2[0], M_tile,
                                                 warped2, matching, (rows, cols))
    if matching.window_shape_sigma > 0:
        fields = _shaped_where_bending(fields, zone, pyr1[0], masks1[0], pyr2[0], masks2[0], M_tile, warped2,
                                       matching, (rows, cols))
    if matching.lsq_sigma > 0:
        fields = _least_squares_where_bending(fields, pyr1[0], masks1[0], pyr2[0], masks2[0], M_tile, two_planes,
                                              matching)
    uv1, uv2, across, score, reason, precision = fields_to_matches(fields, M_I, rows, cols, origin=(a0, b0))
    near_step, retried = zone[rows, cols], fields.retried[rows, cols]
    fill = np.arange(len(rows)) >= len(grid_rows)
    inside = (uv1[:, 0] >= c0) & (uv1[:, 0] < c1) & (uv1[:, 1] >= r0) & (uv1[:, 1] < r1)
    return DenseMatches(uv1[inside], uv2[inside], across[inside], score[inside], reason[inside], near_step[inside],
                        precision[inside], retried[inside], fill[inside])
