"""The sparse stage's third way in (issue 16, item 1): the epipolar lines of
the tie points alone, refined by rounds of epipolar matching.

Where the relief is large for the image scale, the other two ways can fail
together: correlation of interest points through the tie points' ``M_I``
searches a small 2-D area around a plane that the ground leaves by a large
part of the image, and SIFT's descriptors do not survive the different
foreshortening of steep slopes in two views. The tie points know more than
their ``M_I``, though: their residuals off their own affine fit are parallax,
which lies along the epipolar lines, and where the epipoles are far from the
images (satellite and high aerial views) the affine ``Q`` fitted to them
(:func:`~stereo.geometry.fundamental.fundamental_affine_from_matches`) gives
the lines to within a few pixels. Each round then

1. runs the dense stage's 1-D search along the lines
   (:func:`~stereo.match.dense.match_region`, with its left-right check) over
   the whole parallax range: the first round's coarsest search reaches the
   tie points' spread of parallax off their plane
   (:func:`tie_search_radius`), later rounds start from the last round's
   matches as seeds (:func:`~stereo.match.dense.coarse_search_radius`);
2. searches again across the lines, over :data:`ACROSS_RADIUS` px at each
   of a spread subsample of the accepted matches (:func:`across_search`): the
   1-D search along lines a few pixels wrong still finds most matches' place
   along them, and this measures how far off the lines they are. Its windows
   are slanted by the local gradient of the parallax
   (:func:`parallax_gradient`), since a steep slope stretches and shears
   the ground between the views by as much as the window itself;
3. fits ``Q`` to those robustly and ``M_I`` compatible with it, for the next.

The rounds stop when the matches no longer move off the last ``Q``'s lines
(:data:`SETTLED_PX`), at most :data:`MAX_ROUNDS`, on the finest pyramid
level of at most :data:`ROUNDS_MAX_PIXELS`. The sparse stage
(:mod:`stereo.match.sparse`) fits ``Q`` to the last round's matches and
checks it as it checks the other ways. Since lines fitted to the tie points
agree with them whatever the images show, the rounds are checked here too:
a last round whose matches still move off the lines (:data:`UNSETTLED_PX`)
is refused, and so is one that confirmed too little of the overlap
(:data:`MIN_CONFIRMED_SHARE`): the share matched along the lines, times the
share of those the search across them kept, times the share of those on
the lines of ``Q`` fitted to them. Where the epipoles are near the images
(strong perspective), the affine start is too far off for the rounds, which
may then settle on lines that are right only where they matched; a case for
the other two ways, which the sparse stage tries first. Figures of the
corpus scenes that decided this: ``scripts/bench_corpus.py``, BENCHMARKS.md.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from stereo.config import Config
from stereo.errors import NotEnoughMatchesError
from stereo.geometry.fundamental import epipoles, fundamental_affine_from_matches, fundamental_from_matches_robust
from stereo.geometry.homography import homography_from_matches_compatible
from stereo.geometry.projection import apply_homography
from stereo.geometry.residuals import epipolar_distance
from stereo.match.bootstrap import MIN_TEXTURE_STD
from stereo.match.correlate import parabola_offset, sample, window_offsets, windows_at, zero_mean_unit
from stereo.match.dense import coarse_search_radius, match_region, predicted_parallax
from stereo.match.epipolar import REJECT_OUTSIDE
from stereo.match.features import feature_level
from stereo.match.pyramid import pyramid_depth
from stereo.progress import current_listener, listening

# The rounds run on the finest pyramid level of at most this many pixels (as
# the tiled run's sparse stage does, stereo.match.tiled): on the corpus's
# steep scenes a coarser level gives lines several px wrong.
ROUNDS_MAX_PIXELS = 1_000_000

# Rounds of match-and-refit at most; fewer leave the steepest corpus scenes'
# lines a pixel or more wrong, more gain little. The rounds stop early when
# the median distance (px) of the refined matches from the last Q's lines is
# at most SETTLED_PX; a last round whose matches lie farther than
# UNSETTLED_PX did not converge on any geometry.
MAX_ROUNDS = 4
SETTLED_PX = 0.3
UNSETTLED_PX = 1.5

# A last round that confirmed less than this share of the grid points in the
# overlap (module docstring) found no lines. Each of the three shares alone
# overlaps between pairs of different scenes (or tie points all wrong) and
# the steepest real scenes; their product does not: with every scene of
# scripts/bench_corpus.py forced through this way, and pairs of different
# scenes made from them (the right image of another), the threshold sits
# about halfway (in ratio) between the two sets.
MIN_CONFIRMED_SHARE = 0.06

# The search across the lines (px of the level searched) reaches as far as
# the first, affine Q errs on the corpus's scenes whose rounds converge.
ACROSS_RADIUS = 4

# Matches of the 1-D search measured across the lines, at most (an even
# subsample of the grid's): plenty for Q, at a fraction of the cost.
MAX_REFINED = 4000

# The first round's coarsest search covers this many times the tie points'
# largest parallax off their median (they sample the range, they do not
# bound it), at most MAX_TIE_RADIUS px of that level: a search much wider
# finds false peaks for most points.
TIE_REACH = 2.0
MAX_TIE_RADIUS = 20

# The slant of the windows: the parallax gradient from this many neighbouring
# matches, each component clipped to MAX_SLANT px per px (beyond it a window
# is stretched to more than twice its length and correlates no better).
SLANT_NEIGHBOURS = 12
MAX_SLANT = 1.0


def tie_search_radius(seed_t: np.ndarray, level: int, search_radius: int) -> int:
    """The first round's search radius at pyramid level ``level`` (that
    level's px) from the tie points' parallaxes ``seed_t`` (T,) off their
    plane (see :data:`TIE_REACH`), at least ``search_radius``."""
    spread = float(np.max(np.abs(seed_t - np.median(seed_t))))
    reach = TIE_REACH * spread / 2.0**level
    return int(np.clip(np.ceil(reach) + 1, search_radius, MAX_TIE_RADIUS))


def parallax_gradient(uv: np.ndarray, t: np.ndarray, neighbours: int = SLANT_NEIGHBOURS) -> np.ndarray:
    """The gradient (N, 2) of the parallax ``t`` (N,) at the points ``uv``
    (N, 2): the plane fitted by least squares to each point's ``neighbours``
    nearest (itself included)."""
    k = min(neighbours, len(uv))
    if k < 3:
        return np.zeros((len(uv), 2))
    _, idx = cKDTree(uv).query(uv, k=k)
    du = uv[idx] - uv[:, None, :]  # (N, k, 2)
    A = np.concatenate([du, np.ones(du.shape[:2] + (1,))], axis=2)  # (N, k, 3)
    AtA = np.einsum("nki,nkj->nij", A, A) + 1e-9 * np.eye(3)  # a tiny ridge for neighbours in line
    Atb = np.einsum("nki,nk->ni", A, t[idx] - t[:, None])
    return np.linalg.solve(AtA, Atb[..., None])[:, :2, 0]


def across_search(image1: np.ndarray, image2: np.ndarray, mask2: np.ndarray, points: np.ndarray,
                  predicted: np.ndarray, M: np.ndarray, epipole1: np.ndarray, gradient: np.ndarray, half: int,
                  radius: int, min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """The matches in ``image2`` (N, 2) of ``points`` (N, 2) of ``image1``
    found by a 1-D search across their epipolar lines, and which are accepted.

    ``predicted`` (N, 2) are the matches found along the lines, in the frame
    of ``image1`` warped to ``image2`` by ``M`` (where the lines run towards
    ``epipole1``); the search visits ``predicted + p n`` for integer ``|p| <=
    radius``, ``n`` the lines' normal, with windows of side ``2 half + 1``
    slanted by the parallax ``gradient`` (N, 2): a window offset ``o`` is
    read at ``o + (gradient . o) d``, ``d`` along the line. The peak is
    refined by a parabola; accepted are interior peaks of textured, fully
    visible windows scoring at least ``min_score`` and landing on valid
    pixels of ``mask2``."""
    ex, ey, ew = epipole1
    d = np.column_stack([ex - ew * points[:, 0], ey - ew * points[:, 1]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = np.column_stack([-d[:, 1], d[:, 0]])
    shifts = np.arange(-radius, radius + 1, dtype=float)
    centres = predicted[:, None, :] + shifts[None, :, None] * n[:, None, :]  # (N, K, 2)
    ref, ref_inside = windows_at(image1, points, half)
    a, std = zero_mean_unit(ref)
    offsets = window_offsets(half)  # (P, 2)
    slant = gradient @ offsets.T  # (N, P): the parallax's change over the window
    at = centres[:, :, None, :] + offsets[None, None] + slant[:, None, :, None] * d[:, None, None, :]  # (N, K, P, 2)
    pu, pv = apply_homography(M, at[..., 0], at[..., 1])
    values = sample(image2, pu, pv)
    inside = ~np.isnan(values).any(axis=-1)
    b, _ = zero_mean_unit(np.nan_to_num(values))
    scores = np.where(inside, np.einsum("np,nkp->nk", a, b), -1.0)
    best = scores.argmax(axis=1)
    rows = np.arange(len(points))
    interior = (best > 0) & (best < len(shifts) - 1)
    c = np.clip(best, 1, len(shifts) - 2)
    offset = parabola_offset(scores[rows, c - 1], scores[rows, c], scores[rows, c + 1])
    shift = shifts[best] + np.where(interior, offset, 0.0)
    at_best = predicted + shift[:, None] * n
    matched = np.column_stack(apply_homography(M, at_best[:, 0], at_best[:, 1]))
    col = np.clip(np.rint(matched[:, 0]).astype(int), 0, mask2.shape[1] - 1)
    row = np.clip(np.rint(matched[:, 1]).astype(int), 0, mask2.shape[0] - 1)
    ok = interior & ref_inside & (std > MIN_TEXTURE_STD) & (scores[rows, best] >= min_score) & mask2[row, col]
    return matched, ok


def _spread_subsample(count: int, most: int) -> np.ndarray:
    """Indices of at most ``most`` of ``count`` items, evenly spaced."""
    if count <= most:
        return np.arange(count)
    return np.linspace(0, count - 1, most).round().astype(int)


def _in_round(rounds: int):
    """A progress listener that prefixes the round to what the dense stage's search tells."""
    outer = current_listener()

    def listener(message: str) -> None:
        if outer is not None:
            outer(f"sparse matching, round {rounds} of at most {MAX_ROUNDS}, {message}")

    return listener


def affine_bootstrap(pyr1: list[np.ndarray], masks1: list[np.ndarray], pyr2: list[np.ndarray],
                     masks2: list[np.ndarray], tie1: np.ndarray, tie2: np.ndarray, config: Config
                     ) -> tuple[np.ndarray, np.ndarray, int]:
    """The matches ``uv1``, ``uv2`` (N, 2, level-0 pixels) of the last round
    (module docstring) and the number of rounds run, from the tie points
    ``tie1``, ``tie2`` (T, 2, level-0 pixels) and the pyramids (level 0
    first, with their masks). Raises
    :class:`~stereo.errors.NotEnoughMatchesError` when a round finds too few
    matches or the rounds do not settle, and
    :class:`~stereo.errors.DegenerateError` when the tie points do not
    determine the lines."""
    m, g = config.matching, config.geometry
    # The retries of rejected pixels (matching.retries) and the fill points
    # (matching.fill_points_px) fill the DEM with less precise matches, and the
    # second pass (matching.second_pass_sigma) and the least-squares stage
    # (matching.lsq_sigma) sharpen them; the rounds need the first searches'
    # grid points only (on the tie-lines scenes of scripts/bench_corpus.py
    # either moved their Q away from the truth, and with it the worst scene).
    first_searches = replace(m, retries=0, fill_points_px=0, second_pass_sigma=0.0, lsq_sigma=0.0)
    level = feature_level(pyr1, ROUNDS_MAX_PIXELS)
    k = 2.0**-level
    img1, mask1, img2, mask2 = pyr1[level], masks1[level], pyr2[level], masks2[level]
    t1, t2 = tie1 * k, tie2 * k
    Q = fundamental_affine_from_matches(t1, t2)
    M = homography_from_matches_compatible(t1, t2, Q)
    e1, _ = epipoles(Q)
    seed_uv, seed_t = t1, predicted_parallax(t1, t2, M, e1)
    coarsest = pyramid_depth(img1.shape, m.pyramid_min_size) - 1
    radius = tie_search_radius(seed_t, coarsest, m.search_radius)
    for rounds in range(1, MAX_ROUNDS + 1):
        with listening(_in_round(rounds)):
            # Unblurred (stereo.match.bandwidth), and the second image's search on the first's grid only
            # (stereo.match.epipolar.backward_frame): these rounds find the geometry, and either way the first image
            # of a pair of different scenes matched the second well enough to pass MIN_CONFIRMED_SHARE.
            dense = match_region(img1, mask1, img2, mask2, M, e1, seed_uv, seed_t, first_searches, coarse_radius=radius,
                                 first_blur=np.zeros((2, 2)), backward_margin=0.0)
        ok = np.flatnonzero(dense.reason == 0)
        if len(ok) < 8:
            raise NotEnoughMatchesError(f"round {rounds}: {len(ok)} grid points matched along the tie points' "
                                        "epipolar lines, need 8")
        t = predicted_parallax(dense.uv1[ok], dense.uv2[ok], M, e1)
        pick = _spread_subsample(len(ok), MAX_REFINED)
        gradient = np.clip(parallax_gradient(dense.uv1[ok], t)[pick], -MAX_SLANT, MAX_SLANT)
        found1, found2 = dense.uv1[ok[pick]], dense.uv2[ok[pick]]
        along = np.column_stack(apply_homography(np.linalg.inv(M), found2[:, 0], found2[:, 1]))
        matched, kept = across_search(img1, img2, mask2, found1, along, M, e1, gradient, m.window // 2,
                                      ACROSS_RADIUS, m.min_score)
        if kept.sum() < 8:
            raise NotEnoughMatchesError(f"round {rounds}: {int(kept.sum())} matches measured across the tie "
                                        "points' epipolar lines, need 8")
        uv1, uv2 = found1[kept], matched[kept]
        moved = float(np.median(epipolar_distance(Q, uv1, uv2)))
        # Fitted in every round, the last too: its inliers are the confirmed share's third factor.
        fitted, inliers = fundamental_from_matches_robust(uv1, uv2, g.ransac_threshold_px, g.ransac_confidence,
                                                          g.ransac_max_iters, g.seed)
        if moved <= SETTLED_PX:
            break
        Q = fitted
        M = homography_from_matches_compatible(uv1[inliers], uv2[inliers], Q)
        e1, _ = epipoles(Q)
        seed_uv = uv1[inliers]
        seed_t = predicted_parallax(seed_uv, uv2[inliers], M, e1)
        radius = coarse_search_radius(seed_uv, seed_t, coarsest, m)
    if moved > UNSETTLED_PX:
        raise NotEnoughMatchesError(f"after {rounds} rounds the matches still lie {moved:.1f} px (median) off the "
                                    "last epipolar lines: the rounds did not settle")
    overlap = int(np.count_nonzero(dense.reason != REJECT_OUTSIDE))
    confirmed = len(ok) / max(overlap, 1) * kept.mean() * inliers.mean()
    if confirmed < MIN_CONFIRMED_SHARE:
        raise NotEnoughMatchesError(
            f"round {rounds}: only {confirmed:.1%} of the {overlap} grid points in the overlap matched along the "
            f"lines ({len(ok) / max(overlap, 1):.1%}), across them ({kept.mean():.0%} of those) and on the lines of Q "
            f"fitted to them ({inliers.mean():.0%} of those), need {MIN_CONFIRMED_SHARE:.0%}")
    return uv1 / k, uv2 / k, rounds
