"""``Q`` polished by measuring the dense matches across its own lines (002 section 3).

Owns :func:`robust_q` (``Q`` fitted robustly to many dense matches),
:func:`match_affines` (the shapes of the windows that measure them),
:func:`offsets_across_at` (the sub-pixel offset of matches across their
epipolar lines, measured at the matches themselves),
:func:`significant_change` (whether a new ``Q`` moves the lines by more than
its noise) and :func:`polish_geometry` (``Q`` and a compatible ``M_I``
fitted again to matches so measured, a few rounds).

Why. The dense stage searches along the lines of the sparse stage's ``Q``
and measures each match's offset across them once
(:func:`stereo.match.epipolar.offset_across`); ``Q`` is then fitted again to
those offsets (:func:`stereo.match.pipeline.refit_geometry`). Where the
sparse ``Q`` was a pixel or more off (steep mountains at a wide base, the
worst scenes of ``scripts/bench_corpus.py``), one such fit corrects part of
the error only: the scores across lines that far off are flat or peak at
the reach's end. Measured again across the refitted lines, at the final
parallaxes, the matches show what is left, and ``Q`` converges in two or
three rounds; where ``Q`` was right the offsets scatter about zero, the
new ``Q`` moves the lines by no more than its noise, and the refit's stays.

The choices, each decided against the true lines of the corpus's scenes
(their RMS distance to ``Q``'s over the ground both cameras see) and then
by the corpus's heights:

* The windows are shaped by the match field along the lines
  (:func:`match_affines`): square windows, one way, measured the steep,
  wide-base scenes' offsets with a bias that each round fed back into
  ``Q`` (a scene's lines drifted farther off round after round, another's
  GCPs no longer fitted its ``Q``).
* Across the lines the windows keep ``M_I``'s shape, and the shapes are
  fitted once, before the rounds: a shape taken from the matches across
  the lines, or refitted to each round's ``Q``, carried the lines' error
  into their measurement.
* Both ways, averaged: a window a little off its match's shape leans one
  way seen from one image and the other way from the other.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from stereo.config import Config
from stereo.errors import NotEnoughMatchesError
from stereo.geometry.fundamental import (
    fundamental_from_matches,
    fundamental_from_matches_near,
    fundamental_from_matches_robust,
)
from stereo.geometry.homography import homography_from_matches_compatible
from stereo.geometry.projection import apply_homography
from stereo.match.bandwidth import local_jacobian
from stereo.geometry.residuals import epipolar_distance, onto_epipolar_lines
from stereo.match.correlate import parabola_offset, sample, window_offsets, zero_mean_unit

# Dense matches used for the robust re-estimation of Q: a deterministic
# subsample keeps RANSAC fast; the final linear fit uses every inlier away
# from parallax steps, where there are at least MIN_SMOOTH_MATCHES of them.
# Near steps the offsets across the lines lean one way (on urban, against
# the true epipolar lines, several times more than where the parallax varies
# little), so Q fitted to the matches away from steps has a smaller RMS error
# (stereo eval) on urban and hills and a slightly lower height NMAD
# (scripts/bench_run.py; figures in BENCHMARKS.md).
MAX_RANSAC_MATCHES = 5000
MIN_SMOOTH_MATCHES = 500


def robust_q(uv1: np.ndarray, uv2: np.ndarray, near_step: np.ndarray, config: Config) -> tuple[np.ndarray, np.ndarray]:
    """Robust ``Q`` from many matches: RANSAC on a deterministic subsample of
    those not ``near_step`` (of all when fewer than :data:`MIN_SMOOTH_MATCHES`),
    then the linear fit (002 eq. (9)) on every match within the threshold,
    leaving out those ``near_step`` (N,) when enough remain
    (:data:`MIN_SMOOTH_MATCHES`). Returns ``Q`` and the inliers (N,)."""
    g = config.geometry
    rng = np.random.default_rng(g.seed)
    # RANSAC samples the matches the fit may use, so that those near steps
    # (and the retries' added matches) leave Q alone, as they leave its fit.
    smooth = np.flatnonzero(~near_step)
    pool = smooth if len(smooth) >= MIN_SMOOTH_MATCHES else np.arange(len(uv1))
    sub = rng.choice(pool, MAX_RANSAC_MATCHES, replace=False) if len(pool) > MAX_RANSAC_MATCHES else pool
    Q, _ = fundamental_from_matches_robust(uv1[sub], uv2[sub], g.ransac_threshold_px, g.ransac_confidence,
                                           g.ransac_max_iters, g.seed)
    inliers = epipolar_distance(Q, uv1, uv2) <= g.ransac_threshold_px
    if inliers.sum() < 8:
        raise NotEnoughMatchesError(f"matching: only {int(inliers.sum())} matches agree on Q, need 8")
    fit = inliers & ~near_step
    if fit.sum() < MIN_SMOOTH_MATCHES:
        fit = inliers
    return fundamental_from_matches(uv1[fit], uv2[fit]), inliers


# How far (px) each way the measurement across the lines reaches: the dense
# stage's (stereo.match.epipolar.offset_across) reaches one pixel, and where
# the sparse Q put the lines farther off it measured nothing there.
ACROSS_REACH_PX = 2

# Matches measured per round (a deterministic subsample): Q has eight degrees
# of freedom, and the robust fit samples a few thousand of them anyway.
POLISH_MATCHES = 20000

# Rounds of measuring and fitting. On the corpus's scenes whose Q was off the
# first round took most of the error away, the second and third a little
# more, a fourth nothing (the figures in the commit that made this stage).
POLISH_ROUNDS = 3

# Each round's Q is pulled towards the last one by this many times the
# matches' algebraic noise (fundamental_from_matches_near): where the scene
# leaves Q free (a flat pair, pure shift) the plain fit took its epipole
# from the noise, and so did a pull 10 times weaker (test_matcher's edge
# pair); 10 times stronger held back the correction of the corpus's scenes
# whose lines were off.
PRIOR_WEIGHT = 100.0

# The polished Q replaces the refit's only where it moves the lines by more
# than this many times its own noise (significant_change). A floor on the
# shift besides (a fiftieth of a pixel) only flipped pairs that sat on it
# from one run to the next, and the corpus's figures were the same without.
SIGNIFICANCE = 3.0

# The windows' shape along the lines is fitted over this many nearest
# matches (about 6 px around a match on the default 2-px grid), its
# gradient clipped to MAX_GRADIENT px per px and dropped where it would
# shrink the window along the line below MIN_STRETCH (a wall, not a slope).
AFFINE_NEIGHBOURS = 16
MAX_GRADIENT = 0.6
MIN_STRETCH = 0.25


def _line_normals(Q: np.ndarray, uv1: np.ndarray) -> np.ndarray:
    """(N, 2) unit normals of the second image's epipolar lines ``Q u`` of ``uv1``."""
    lines = np.column_stack([uv1, np.ones(len(uv1))]) @ Q.T
    return lines[:, :2] / np.hypot(lines[:, 0], lines[:, 1])[:, None]


def match_affines(uv1: np.ndarray, uv2: np.ndarray, at: np.ndarray, Q: np.ndarray, M_I: np.ndarray,
                  tree: cKDTree) -> np.ndarray:
    """(P, 2, 2) local maps of the match field at the matches ``at`` (indices
    into ``uv1``, ``uv2``, (N, 2), whose first points ``tree`` holds), along
    ``Q``'s lines only: ``A = J + l g^T``, ``J`` the derivative of ``M_I``,
    ``l`` the unit direction of the match's line in the second image and
    ``g`` the gradient of the matches' offsets from ``M_I`` along their
    lines, fitted over the :data:`AFFINE_NEIGHBOURS` nearest matches. Across
    the lines the window keeps ``M_I``'s shape: a shape taken from the
    matches there would carry the lines they were found on into the
    measurement of how far off those lines are."""
    normal = _line_normals(Q, uv1)
    along = np.column_stack([normal[:, 1], -normal[:, 0]])
    predicted = np.column_stack(apply_homography(M_I, uv1[:, 0], uv1[:, 1]))
    offset = np.sum((uv2 - predicted) * along, axis=1)
    _, near = tree.query(uv1[at], k=min(AFFINE_NEIGHBOURS, len(uv1)))
    rel = uv1[near] - uv1[at, None, :]
    design = np.concatenate([np.ones(rel.shape[:2] + (1,)), rel], axis=2)
    normal = np.einsum("pki,pkj->pij", design, design) + 1e-9 * np.eye(3)
    coef = np.linalg.solve(normal, np.einsum("pki,pk->pi", design, offset[near])[..., None])[..., 0]
    gradient = np.clip(coef[:, 1:], -MAX_GRADIENT, MAX_GRADIENT)
    J = local_jacobian(M_I, uv1[at, 0], uv1[at, 1])
    # The stretch along the line, 1 + g . J^-1 l: near 0 or below, the window
    # would fold (a wall seen edge-on, not a slope) and keeps M_I's shape.
    stretch = 1.0 + np.einsum("pi,pi->p", gradient, np.linalg.solve(J, along[at, :, None])[..., 0])
    gradient[stretch < MIN_STRETCH] = 0.0
    return J + along[at, :, None] * gradient[:, None, :]


def offsets_across_at(image1: np.ndarray, mask1: np.ndarray, image2: np.ndarray, mask2: np.ndarray,
                      uv1: np.ndarray, uv2: np.ndarray, affine: np.ndarray, Q: np.ndarray, window: int,
                      min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """The matches ``uv1`` -> ``uv2`` (N, 2) moved onto the lines of ``Q``
    and then by their offsets across them, and which were measured.

    Both ways, in the second image's pixels: the ``window``-px window of the
    first image at ``uv1`` against the second image's windows at ``c + k n
    + A o`` (``c`` the match on its line, ``n`` the line's normal, ``A`` the
    match's local map ``affine`` (N, 2, 2), ``o`` the window's offsets,
    ``k`` the integers up to ``ACROSS_REACH_PX`` each way), then the second
    image's window at ``c`` against the first's at ``uv1 + k A^-1 n``; the
    parabola's vertex about each best, the two averaged (a window that is
    not quite the shape of its match leans one way, and the other way seen
    from the other image). A match is measured where both bests are inside
    the range and score at least ``min_score``, and every window lies in
    both images' masks. Returns the moved matches (N, 2) and that bool (N,).
    """
    half = window // 2
    on = onto_epipolar_lines(Q, uv1, uv2)
    n = _line_normals(Q, uv1)
    back = np.linalg.solve(affine, n[..., None])[..., 0]  # the first image's step that A takes to n
    ks = np.arange(-ACROSS_REACH_PX, ACROSS_REACH_PX + 1, dtype=float)
    off = window_offsets(half)
    square = np.broadcast_to(np.eye(2), affine.shape)
    seen1, seen2 = mask1.astype(np.float32), mask2.astype(np.float32)
    forward, ok_f = _offsets(image1, seen1, uv1, square, image2, seen2, on, n, affine, off, ks, min_score)
    backward, ok_b = _offsets(image2, seen2, on, affine, image1, seen1, uv1, back, square, off, ks, min_score)
    moved = on + 0.5 * (forward - backward)[:, None] * n
    return moved, ok_f & ok_b


def _windows(image: np.ndarray, mask: np.ndarray, centres: np.ndarray, shape: np.ndarray, off: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Windows (N, [K,] P) of ``image`` at ``centres`` (N, [K,] 2) with the
    offsets ``off`` (P, 2) mapped by ``shape`` (N, 2, 2), 0 outside it, and
    whether each lies wholly inside it and inside ``mask``."""
    S = (shape if centres.ndim == 2 else shape[:, None]).astype(np.float32)
    c = centres.astype(np.float32)
    ou, ov = off[:, 0].astype(np.float32), off[:, 1].astype(np.float32)
    pu = c[..., 0, None] + S[..., 0, 0, None] * ou + S[..., 0, 1, None] * ov
    pv = c[..., 1, None] + S[..., 1, 0, None] * ou + S[..., 1, 1, None] * ov
    values = sample(image, pu, pv)
    seen = sample(mask, pu, pv)
    inside = ~np.isnan(values).any(axis=-1) & (np.nan_to_num(seen).min(axis=-1) > 0.5)
    return np.nan_to_num(values, copy=False), inside


def _offsets(image_a: np.ndarray, mask_a: np.ndarray, at_a: np.ndarray, shape_a: np.ndarray, image_b: np.ndarray,
             mask_b: np.ndarray, at_b: np.ndarray, step_b: np.ndarray, shape_b: np.ndarray, off: np.ndarray,
             ks: np.ndarray, min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the sub-pixel ``k`` (in units of ``step_b``, (N, 2)) of the
    best of ``image_b``'s windows at ``at_b + k step_b`` (shaped by
    ``shape_b``) against ``image_a``'s at ``at_a`` (shaped by ``shape_a``),
    and whether it was measured (:func:`offsets_across_at`)."""
    centres = at_b[:, None, :] + ks[None, :, None] * step_b[:, None, :]
    first, inside_a = _windows(image_a, mask_a, at_a, shape_a, off)
    second, inside_b = _windows(image_b, mask_b, centres, shape_b, off)
    a, _ = zero_mean_unit(first)
    b, _ = zero_mean_unit(second)
    scores = np.einsum("np,nkp->kn", a, b)  # (K, N)
    best = np.argmax(scores, axis=0)
    cols = np.arange(len(at_a))
    k = np.clip(best, 1, len(ks) - 2)
    p = ks[k] + parabola_offset(scores[k - 1, cols], scores[k, cols], scores[k + 1, cols])
    measured = (best > 0) & (best < len(ks) - 1) & (scores[best, cols] >= min_score) & inside_a & inside_b.all(axis=1)
    return p, measured


def line_shift(Q_a: np.ndarray, Q_b: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> float:
    """RMS distance (px) from ``Q_b``'s lines of the matches ``uv1`` ->
    ``uv2`` (N, 2) put on ``Q_a``'s: how far one moves the lines from the
    other where the matches are."""
    d = epipolar_distance(Q_b, uv1, onto_epipolar_lines(Q_a, uv1, uv2))
    return float(np.sqrt(np.mean(d * d)))


def significant_change(before: np.ndarray, after: np.ndarray, uv1: np.ndarray, uv2: np.ndarray,
                       rng: np.random.Generator) -> bool:
    """Whether ``after``, fitted to the matches ``uv1`` -> ``uv2``
    (:func:`~stereo.geometry.fundamental.fundamental_from_matches_near`
    towards itself), moves the lines from ``before`` by more than
    :data:`SIGNIFICANCE` times its own noise: the shift between the fits to
    two random halves of the matches, halved (each half has twice the full
    fit's variance, their difference four times)."""
    order = rng.permutation(len(uv1))
    halves = [fundamental_from_matches_near(uv1[h], uv2[h], after, PRIOR_WEIGHT)
              for h in (order[: len(order) // 2], order[len(order) // 2:])]
    noise = 0.5 * line_shift(halves[0], halves[1], uv1, uv2)
    return line_shift(before, after, uv1, uv2) > SIGNIFICANCE * noise


def polish_geometry(image1: np.ndarray, mask1: np.ndarray, image2: np.ndarray, mask2: np.ndarray,
                    uv1: np.ndarray, uv2: np.ndarray, usable: np.ndarray, Q: np.ndarray, M_I: np.ndarray,
                    config: Config) -> tuple[np.ndarray, np.ndarray]:
    """``Q`` after :data:`POLISH_ROUNDS` rounds of measuring a subsample of
    the ``usable`` (N,) matches ``uv1`` -> ``uv2`` across its lines
    (:func:`offsets_across_at`, on ``image1`` and ``image2`` each brought to
    the coarser one's resolution, with the dense stage's window and least
    score, each window shaped by :func:`match_affines` once, from ``M_I`` and
    the matches on the lines the polish starts from) and fitting it to them
    (the inliers of :func:`robust_q`, then
    :func:`~stereo.geometry.fundamental.fundamental_from_matches_near`
    towards the round's ``Q``), and ``M_I`` compatible with it (002 eq.
    (11)) fitted to all the ``usable`` matches on its lines. All the matches are usable when
    fewer than :data:`MIN_SMOOTH_MATCHES` are; a round that measures fewer
    than that many ends the polish with the ``Q`` it had. The polished ``Q``
    is kept only where it moved the lines significantly
    (:func:`significant_change`), else ``Q`` comes back as given: where
    ``Q`` was right, a fit to the subsample would only trade the refit's
    noise for its own."""
    m = config.matching
    if usable.sum() < MIN_SMOOTH_MATCHES:
        usable = np.ones(len(uv1), bool)
    pool = np.flatnonzero(usable)
    rng = np.random.default_rng(config.geometry.seed)
    pick = rng.choice(pool, POLISH_MATCHES, replace=False) if len(pool) > POLISH_MATCHES else pool
    u1, u2 = uv1[pool], uv2[pool]
    affine = match_affines(u1, onto_epipolar_lines(Q, u1, u2), np.searchsorted(pool, pick), Q, M_I, cKDTree(u1))
    a, b = uv1[pick], uv2[pick]
    start, fitted = Q, None
    for _ in range(POLISH_ROUNDS):
        across, measured = offsets_across_at(image1, mask1, image2, mask2, a, b, affine, Q, m.window, m.min_score)
        if measured.sum() < MIN_SMOOTH_MATCHES:
            break
        try:
            _, inliers = robust_q(a[measured], across[measured], np.zeros(int(measured.sum()), bool), config)
        except NotEnoughMatchesError:
            break
        fitted = (a[measured][inliers], across[measured][inliers])
        Q = fundamental_from_matches_near(*fitted, Q, PRIOR_WEIGHT)
    if fitted is not None and not significant_change(start, Q, *fitted, rng):
        Q = start
    return Q, homography_from_matches_compatible(u1, onto_epipolar_lines(Q, u1, u2), Q)
