"""``Q`` polished by measuring the dense matches across its own lines (002 section 3).

Owns :func:`robust_q` (``Q`` fitted robustly to many dense matches),
:func:`match_affines` (the shapes of the windows that measure them),
:func:`remeasured_at` (the sub-pixel offsets of matches along and across
their epipolar lines, measured at the matches themselves, on whole images or
on the :class:`Chip` windows of a pair matched by tiles:
:func:`remeasured_in_chips`), :func:`significant_change` (whether a new
``Q`` moves the lines by more than its noise), :func:`polish_q` (``Q``
fitted again to matches so measured, a few rounds) and
:func:`polish_geometry` (that on whole images, and a compatible ``M_I``).

Why. The dense stage searches along the lines of the sparse stage's ``Q``
and measures each match's offset across them once
(:func:`stereo.match.epipolar.offset_across`); ``Q`` is then fitted again to
those offsets (:func:`stereo.match.pipeline.refit_geometry`). Where the
sparse ``Q`` was a pixel or more off (steep mountains at a wide base, the
worst scenes of ``scripts/bench_corpus.py``), one such fit corrects part of
the error only: the scores across lines that far off are flat or peak at
the reach's end. Measured again on the refitted lines, at the final
parallaxes, across them and along, the matches show what is left, and
``Q`` converges in two or three rounds; where ``Q`` was right the offsets
scatter about zero, the new ``Q`` moves the lines by no more than its
noise, and the refit's stays.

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
* Along the lines as well as across, each round from where the last one
  moved the matches (:func:`remeasured_at`): measured across only, the
  matches' places along the lines they were found on held ``Q`` back.
"""

from __future__ import annotations

from dataclasses import dataclass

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
from stereo.geometry.projection import apply_homography, translation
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
    pool = np.flatnonzero(usable_matches(~near_step))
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
# the sparse Q put the lines farther off it measured nothing there. Along
# the lines a match is off by less (its search found it there); one farther
# off than half a pixel is not measured.
ACROSS_REACH_PX = 2
ALONG_REACH_PX = 1

# Matches measured per round (a deterministic subsample): Q has eight degrees
# of freedom, and the robust fit samples a few thousand of them anyway. Of
# 20000 and 7000 (each measured at three times the candidates since the
# measurement runs along the lines too), the corpus of
# scripts/bench_corpus.py had the same summary.
POLISH_MATCHES = 7000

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


def remeasured_at(image1: np.ndarray, mask1: np.ndarray, image2: np.ndarray, mask2: np.ndarray,
                  uv1: np.ndarray, uv2: np.ndarray, affine: np.ndarray, Q: np.ndarray, window: int,
                  min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """The matches ``uv1`` -> ``uv2`` (N, 2) moved onto the lines of ``Q``
    and then by their offsets along and across them, and which were measured.

    Both ways, in the second image's pixels: the ``window``-px window of the
    first image at ``uv1`` against the second image's windows at ``c + j d +
    k n + A o`` (``c`` the match on its line, ``d`` and ``n`` the line's
    direction and normal, ``A`` the match's local map ``affine`` (N, 2, 2),
    ``o`` the window's offsets, ``j`` and ``k`` the integers up to
    :data:`ALONG_REACH_PX` and :data:`ACROSS_REACH_PX` each way), then the
    second image's window at ``c`` against the first's at ``uv1 + A^-1 (j d
    + k n)``; about each best, the parabolas' vertices along either axis,
    the two ways averaged (a window that is not quite the shape of its match
    leans one way, and the other way seen from the other image). A match is
    measured where both bests are inside the ranges and score at least
    ``min_score``, and every window lies in both images' masks. Returns the
    moved matches (N, 2) and that bool (N,).

    Along as well as across: a match found on lines a pixel off sits off its
    true place along them too where the texture's grain is oblique to the
    lines, and measured across only, at that place, its offset leans with
    it: the polish's rounds then stalled short of the true lines (a steep
    scene of ``scripts/bench_corpus.py`` rendered larger and matched whole;
    the figures are in the commit that made this measurement).
    """
    on = onto_epipolar_lines(Q, uv1, uv2)
    n = _line_normals(Q, uv1)
    d = np.column_stack([n[:, 1], -n[:, 0]])
    # The first image's steps that A takes to d and n.
    back_d, back_n = (np.linalg.solve(affine, x[..., None])[..., 0] for x in (d, n))
    off = window_offsets(window // 2)
    square = np.broadcast_to(np.eye(2), affine.shape)
    seen1, seen2 = mask1.astype(np.float32), mask2.astype(np.float32)
    fj, fk, ok_f = _offsets(image1, seen1, uv1, square, image2, seen2, on, d, n, affine, off, min_score)
    bj, bk, ok_b = _offsets(image2, seen2, on, affine, image1, seen1, uv1, back_d, back_n, square, off, min_score)
    moved = on + 0.5 * (fj - bj)[:, None] * d + 0.5 * (fk - bk)[:, None] * n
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
             mask_b: np.ndarray, at_b: np.ndarray, step_j: np.ndarray, step_k: np.ndarray, shape_b: np.ndarray,
             off: np.ndarray, min_score: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point, the sub-pixel ``j`` and ``k`` (in units of ``step_j`` and
    ``step_k``, (N, 2)) of the best of ``image_b``'s windows at ``at_b + j
    step_j + k step_k`` (shaped by ``shape_b``) against ``image_a``'s at
    ``at_a`` (shaped by ``shape_a``), and whether it was measured
    (:func:`remeasured_at`)."""
    js = np.arange(-ALONG_REACH_PX, ALONG_REACH_PX + 1, dtype=float)
    ks = np.arange(-ACROSS_REACH_PX, ACROSS_REACH_PX + 1, dtype=float)
    gj, gk = (g.ravel() for g in np.meshgrid(js, ks, indexing="ij"))
    centres = at_b[:, None, :] + gj[None, :, None] * step_j[:, None, :] + gk[None, :, None] * step_k[:, None, :]
    first, inside_a = _windows(image_a, mask_a, at_a, shape_a, off)
    second, inside_b = _windows(image_b, mask_b, centres, shape_b, off)
    a, _ = zero_mean_unit(first)
    b, _ = zero_mean_unit(second)
    n = len(at_a)
    scores = np.einsum("np,nkp->nk", a, b).reshape(n, len(js), len(ks))
    bj, bk = np.unravel_index(scores.reshape(n, -1).argmax(axis=1), scores.shape[1:])
    rows = np.arange(n)
    cj, ck = np.clip(bj, 1, len(js) - 2), np.clip(bk, 1, len(ks) - 2)
    j = js[cj] + parabola_offset(scores[rows, cj - 1, bk], scores[rows, cj, bk], scores[rows, cj + 1, bk])
    k = ks[ck] + parabola_offset(scores[rows, bj, ck - 1], scores[rows, bj, ck], scores[rows, bj, ck + 1])
    interior = (bj > 0) & (bj < len(js) - 1) & (bk > 0) & (bk < len(ks) - 1)
    measured = interior & (scores[rows, bj, bk] >= min_score) & inside_a & inside_b.all(axis=1)
    return j, k, measured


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


@dataclass(frozen=True)
class Chip:
    """Windows of both images that some matches lie in, read for the polish
    of a pair matched by tiles (:func:`stereo.match.tiled.polish_chips`):
    ``image1``, ``mask1`` and ``image2``, ``mask2`` as
    :func:`remeasured_at` takes them, their pixel (0, 0) at ``origin1``
    and ``origin2`` (column, row) of the whole images, and ``region``
    (``c0, r0, c1, r1``, first-image pixels) the part of the first window
    whose matches it measures."""

    image1: np.ndarray
    mask1: np.ndarray
    origin1: tuple[int, int]
    image2: np.ndarray
    mask2: np.ndarray
    origin2: tuple[int, int]
    region: tuple[int, int, int, int]


def remeasured_in_chips(chips: list[Chip], uv1: np.ndarray, uv2: np.ndarray, affine: np.ndarray, Q: np.ndarray,
                        window: int, min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`remeasured_at` on image windows: each match ``uv1`` ->
    ``uv2`` (N, 2, whole-image pixels) is measured in the first chip whose
    ``region`` holds ``uv1``, with ``Q`` brought to the chip's pixels; a
    match in no chip is not measured. Returns the moved matches (N, 2) and
    which were measured (N,)."""
    moved, measured = np.array(uv2, float), np.zeros(len(uv1), bool)
    todo = np.ones(len(uv1), bool)
    for chip in chips:
        c0, r0, c1, r1 = chip.region
        mine = todo & (uv1[:, 0] >= c0) & (uv1[:, 0] < c1) & (uv1[:, 1] >= r0) & (uv1[:, 1] < r1)
        todo &= ~mine
        if not mine.any():
            continue
        o1, o2 = np.asarray(chip.origin1, float), np.asarray(chip.origin2, float)
        Q_chip = translation(*o2).T @ Q @ translation(*o1)
        at, ok = remeasured_at(chip.image1, chip.mask1, chip.image2, chip.mask2, uv1[mine] - o1, uv2[mine] - o2,
                               affine[mine], Q_chip, window, min_score)
        moved[mine], measured[mine] = at + o2, ok
    return moved, measured


def usable_matches(usable: np.ndarray) -> np.ndarray:
    """(N,) bool: the matches the polish measures and fits ``M_I`` to, those
    ``usable`` (not near steps, nor added by retries), or all of them when
    fewer than :data:`MIN_SMOOTH_MATCHES` are (as :func:`robust_q` does)."""
    usable = np.asarray(usable, bool)
    return usable if usable.sum() >= MIN_SMOOTH_MATCHES else np.ones(len(usable), bool)


def polish_q(measure, uv1: np.ndarray, uv2: np.ndarray, Q: np.ndarray, M_I: np.ndarray, config: Config
             ) -> np.ndarray:
    """``Q`` after :data:`POLISH_ROUNDS` rounds of measuring a subsample of
    the matches ``uv1`` -> ``uv2`` (N, 2) on its lines and fitting it to
    them (the inliers of :func:`robust_q`, then
    :func:`~stereo.geometry.fundamental.fundamental_from_matches_near`
    towards the round's ``Q``); each round measures from where the last one
    moved the matches. ``measure(uv1, uv2, affine, Q)`` returns the matches
    moved by their offsets along and across ``Q``'s lines and which were
    measured (:func:`remeasured_at` on whole images or
    :func:`remeasured_in_chips`); each window is shaped by
    :func:`match_affines` once, from ``M_I`` and the matches on the lines
    the polish starts from. A round that measures fewer than
    :data:`MIN_SMOOTH_MATCHES` matches ends the polish with the ``Q`` it
    had. The polished ``Q`` is kept only where it moved the lines
    significantly (:func:`significant_change`), else ``Q`` comes back as
    given: where ``Q`` was right, a fit to the subsample would only trade
    the refit's noise for its own."""
    rng = np.random.default_rng(config.geometry.seed)
    pick = rng.choice(len(uv1), POLISH_MATCHES, replace=False) if len(uv1) > POLISH_MATCHES else np.arange(len(uv1))
    affine = match_affines(uv1, onto_epipolar_lines(Q, uv1, uv2), pick, Q, M_I, cKDTree(uv1))
    a, b = uv1[pick], uv2[pick]
    start, fitted = Q, None
    for _ in range(POLISH_ROUNDS):
        moved, measured = measure(a, b, affine, Q)
        if measured.sum() < MIN_SMOOTH_MATCHES:
            break
        try:
            _, inliers = robust_q(a[measured], moved[measured], np.zeros(int(measured.sum()), bool), config)
        except NotEnoughMatchesError:
            break
        fitted = (a[measured][inliers], moved[measured][inliers])
        Q = fundamental_from_matches_near(*fitted, Q, PRIOR_WEIGHT)
        b = np.where(measured[:, None], moved, b)
    if fitted is not None and not significant_change(start, Q, *fitted, rng):
        Q = start
    return Q


def compatible_m_i(uv1: np.ndarray, uv2: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``M_I`` compatible with ``Q`` (002 eq. (11)) fitted to the matches
    ``uv1`` -> ``uv2`` (N, 2) moved onto ``Q``'s lines."""
    return homography_from_matches_compatible(uv1, onto_epipolar_lines(Q, uv1, uv2), Q)


def polish_geometry(image1: np.ndarray, mask1: np.ndarray, image2: np.ndarray, mask2: np.ndarray,
                    uv1: np.ndarray, uv2: np.ndarray, usable: np.ndarray, Q: np.ndarray, M_I: np.ndarray,
                    config: Config) -> tuple[np.ndarray, np.ndarray]:
    """:func:`polish_q` of the :func:`usable_matches` of ``uv1`` -> ``uv2``
    (N, 2; ``usable`` (N,) those not near steps nor added by retries),
    measured on the whole images (:func:`remeasured_at` on ``image1``
    and ``image2``, each brought to the coarser one's resolution, with the
    dense stage's window and least score), and ``M_I`` compatible with it
    fitted to the usable matches (:func:`compatible_m_i`)."""
    m = config.matching
    usable = usable_matches(usable)
    u1, u2 = uv1[usable], uv2[usable]

    def measure(a, b, affine, Q):
        return remeasured_at(image1, mask1, image2, mask2, a, b, affine, Q, m.window, m.min_score)

    Q = polish_q(measure, u1, u2, Q, M_I, config)
    return Q, compatible_m_i(u1, u2, Q)
