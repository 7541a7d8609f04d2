"""M_I bootstrapped from tie points, and unconstrained hierarchical matching
(002 sections 2.1 and 3).

A rough ``M_I`` from four or more user tie points (002 eq. (8)) predicts where
each interest point of the first image lies in the second; matching proceeds
from the coarsest pyramid level to the finest by a small 2-D search of windows
warped through ``M_I``, each level starting from the parallax found at the one
below, and ``M_I`` is re-estimated robustly from the matches as they
accumulate (002 section 2.1: "M_I can be refined at any intermediate point").
One wrong tie point among five or more is found by trying ``M_I`` without
each one in turn and keeping the hypothesis the images support best.
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.checks import in_line
from stereo.geometry.homography import homography_from_matches
from stereo.geometry.projection import apply_homography
from stereo.match.correlate import ncc_over_shifts, parabola_offset, windows_at
from stereo.match.pyramid import level_scale
from stereo.robust import robust_sigma

# Windows whose grey-value standard deviation (in the normalised [0, 1] range)
# is below this carry no texture to correlate.
MIN_TEXTURE_STD = 0.01

# Search radius (px) at the coarsest level, which starts from the tie points
# alone (a few px of error each, amplified by a 4-point fit), and at the
# levels below, which start from a coarser level's matches. Not the dense
# stage's matching.search_radius: a 2-D search area grows as its square, and
# one as wide as the dense stage's at the coarsest level finds false peaks
# for most points (sample_pairs/urban then fails to get Q).
COARSE_RADIUS = 8
FINE_RADIUS = 2

# Rounds of match-and-refit for each M_I hypothesis at the coarsest level.
BOOTSTRAP_ROUNDS = 3

# M_I from all tie points is kept without trying the others when it matches
# this share of the coarsest level's interest points.
GOOD_BOOTSTRAP_SHARE = 0.6


class TiePointWarning(UserWarning):
    """A tie point disagrees with the images and was left out of M_I."""


@dataclass(frozen=True)
class SparseMatches:
    """Matches of interest points: ``uv1``, ``uv2`` (N, 2) at level 0, ``score`` (N,)."""

    uv1: np.ndarray
    uv2: np.ndarray
    score: np.ndarray


def at_level(M: np.ndarray, level: int) -> np.ndarray:
    """``M`` (level-0 pixels, image 1 to image 2) in level-``level`` pixels."""
    S = level_scale(level)
    return S @ M @ np.linalg.inv(S)


def check_tiepoints(uv1: np.ndarray, uv2: np.ndarray, shape1, shape2) -> None:
    """At least 4 tie points, each inside its image, not all on one line."""
    if len(uv1) < 4:
        raise NotEnoughMatchesError(f"tie points: at least 4 are needed to bootstrap M_I, got {len(uv1)}")
    for uv, shape, name in ((uv1, shape1, "first"), (uv2, shape2, "second")):
        outside = (uv[:, 0] < -0.5) | (uv[:, 1] < -0.5) | (uv[:, 0] > shape[1] - 0.5) | (uv[:, 1] > shape[0] - 0.5)
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise InputError(
                f"tie point {i + 1}: ({uv[i, 0]:.1f}, {uv[i, 1]:.1f}) is outside the {name} image "
                f"({shape[1]}x{shape[0]} pixels)"
            )
        if in_line(uv):
            raise DegenerateError(f"tie points: they lie on one line in the {name} image (collinear); at least "
                                  "4 spread over the overlap, three of them not in line, are needed")


def match_level(
    image1: np.ndarray,
    image2: np.ndarray,
    mask2: np.ndarray,
    points: np.ndarray,
    predicted: np.ndarray,
    M: np.ndarray,
    half: int,
    radius: int,
    min_score: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2-D correlation search at one level.

    ``points`` (N, 2) of ``image1``; ``predicted`` (N, 2) their expected
    positions in the frame of ``image1`` warped to ``image2`` by ``M``.
    Returns the matched positions in ``image2`` (N, 2), scores (N,) and an
    acceptance mask (N,): score >= ``min_score``, a peak inside the search
    area, textured and fully visible windows.
    """
    r = np.arange(-radius, radius + 1, dtype=float)
    du, dv = np.meshgrid(r, r)
    shifts = np.column_stack([du.ravel(), dv.ravel()])  # (K, 2)
    ref, ref_inside = windows_at(image1, points, half)
    ref_std = ref.std(axis=1)
    scores = ncc_over_shifts(ref, image2, predicted, half, radius, M)
    side = 2 * radius + 1
    best = scores.argmax(axis=1)
    by, bx = np.divmod(best, side)
    grid = scores.reshape(len(points), side, side)
    n = np.arange(len(points))
    interior = (bx > 0) & (bx < side - 1) & (by > 0) & (by < side - 1)
    bxc, byc = np.clip(bx, 1, side - 2), np.clip(by, 1, side - 2)
    peak = grid[n, byc, bxc]
    ox = parabola_offset(grid[n, byc, bxc - 1], peak, grid[n, byc, bxc + 1])
    oy = parabola_offset(grid[n, byc - 1, bxc], peak, grid[n, byc + 1, bxc])
    best_pos = predicted + shifts[best] + np.where(interior[:, None], np.column_stack([ox, oy]), 0.0)
    u2, v2 = apply_homography(M, best_pos[:, 0], best_pos[:, 1])
    matched = np.column_stack([u2, v2])
    score = scores[n, best]
    inside2 = _mask_at(mask2, matched)
    ok = interior & ref_inside & (score >= min_score) & (ref_std > MIN_TEXTURE_STD) & inside2
    return matched, score, ok


def _mask_at(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    col = np.clip(np.rint(uv[:, 0]).astype(int), 0, mask.shape[1] - 1)
    row = np.clip(np.rint(uv[:, 1]).astype(int), 0, mask.shape[0] - 1)
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= mask.shape[1] - 1) & (uv[:, 1] <= mask.shape[0] - 1)
    return inside & mask[row, col]


def level_half(half: int, level: int) -> int:
    """Half-window at a pyramid level: smaller at coarse levels, whose pixels
    each cover much more ground and relief."""
    return max(2, half - level)


def robust_homography(uv1: np.ndarray, uv2: np.ndarray, scale_px: float) -> tuple[np.ndarray, np.ndarray]:
    """``M_I`` from matches that include blunders: a least-median-of-squares
    fit (no threshold to guess), then 002 eq. (8) on the points within
    2.5 robust sigmas (at least ``scale_px``) of it.

    Residual parallax of points off the best plane is not an error, so the
    inlier band adapts to the spread of the residuals rather than a fixed
    pixel threshold.
    """
    if len(uv1) < 8:
        raise NotEnoughMatchesError(f"matching: too few matches to re-estimate M_I ({len(uv1)}, need 8)")
    H, _ = cv2.findHomography(uv1, uv2, cv2.LMEDS)
    if H is None:
        raise DegenerateError("matching: the matches do not determine M_I (collinear or coincident points)")
    res = np.linalg.norm(np.column_stack(apply_homography(H, uv1[:, 0], uv1[:, 1])) - uv2, axis=1)
    sigma = robust_sigma(res)
    inliers = res <= max(2.5 * sigma, scale_px)
    return homography_from_matches(uv1[inliers], uv2[inliers]), inliers


def affine_fit(uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
    """Least-squares affine transformation ``uv1 -> uv2`` as a 3x3 matrix."""
    A = np.column_stack([uv1, np.ones(len(uv1))])
    X, *_ = np.linalg.lstsq(A, uv2, rcond=None)
    return np.vstack([X.T, [0.0, 0.0, 1.0]])


def _interpolate_parallax(tree: cKDTree | None, parallax: np.ndarray, points: np.ndarray, k: int = 6) -> np.ndarray:
    """Median parallax of the ``k`` nearest earlier matches at each point."""
    if tree is None or len(parallax) == 0:
        return np.zeros_like(points)
    k = min(k, len(parallax))
    _, idx = tree.query(points, k=k)
    idx = idx.reshape(len(points), k)
    return np.median(parallax[idx], axis=1)


def hierarchical_match(
    pyr1: list[np.ndarray],
    pyr2: list[np.ndarray],
    masks2: list[np.ndarray],
    points: list[np.ndarray],
    M_I: np.ndarray,
    half: int,
    min_score: float,
) -> tuple[SparseMatches, np.ndarray]:
    """Unconstrained matching of ``points[l]`` (interest points of level ``l``)
    from the coarsest level down to level 0, re-estimating ``M_I`` after
    each level. Returns the matches of the last level (in level-0
    pixels) and the refined ``M_I``."""
    tree, parallax = None, np.empty((0, 2))
    result = SparseMatches(np.empty((0, 2)), np.empty((0, 2)), np.empty(0))
    for level in range(len(pyr1) - 1, -1, -1):
        S = level_scale(level)
        pts0 = points[level] / S[0, 0]
        guess = pts0 + _interpolate_parallax(tree, parallax, pts0)
        M = at_level(M_I, level)
        r = COARSE_RADIUS if tree is None else FINE_RADIUS
        uv2, score, ok = match_level(
            pyr1[level], pyr2[level], masks2[level], points[level], guess * S[0, 0], M, level_half(half, level), r,
            min_score,
        )
        if ok.sum() < 8:
            if level == len(pyr1) - 1:
                raise NotEnoughMatchesError(
                    f"matching: only {int(ok.sum())} interest points matched at the coarsest level; the images "
                    "may not overlap under the tie points' M_I, or be too weakly textured"
                )
            continue
        uv1 = pts0[ok]
        uv2 = uv2[ok] / S[0, 0]
        M_I, _ = robust_homography(uv1, uv2, scale_px=2.0 * 2**level)
        # Keep the points off M_I's plane too: their parallax is what
        # determines Q (a plane's points alone leave Q undetermined).
        result = SparseMatches(uv1, uv2, score[ok])
        back = np.column_stack(apply_homography(np.linalg.inv(M_I), result.uv2[:, 0], result.uv2[:, 1]))
        parallax = back - result.uv1
        tree = cKDTree(result.uv1)
    return result, M_I


def bootstrap_homography(
    tie1: np.ndarray,
    tie2: np.ndarray,
    pyr1: list[np.ndarray],
    pyr2: list[np.ndarray],
    masks2: list[np.ndarray],
    coarse_points: np.ndarray,
    half: int,
    min_score: float,
) -> tuple[np.ndarray, np.ndarray]:
    """``M_I`` from the tie points (002 eq. (8)), robust to one wrong tie point.

    With five or more tie points, ``M_I`` from all of them and from all but
    each one are tried on the coarsest level; the hypothesis under which most
    interest points match consistently wins. Returns ``M_I`` and the mask of
    tie points used (a rejected one is reported by a :class:`TiePointWarning`).
    """
    n = len(tie1)
    subsets = [np.ones(n, bool)]
    if n >= 5:
        subsets += [np.arange(n) != i for i in range(n)]
    level = len(pyr1) - 1
    scale = 2.0**level
    best, best_count, best_M = None, -1, None
    hypotheses = []
    for keep in subsets:
        # Four rough tie points with three nearly in line fix a homography
        # badly; the affine fit of the same points is the safer start.
        hypotheses.append((keep, affine_fit(tie1[keep], tie2[keep])))
        with contextlib.suppress(DegenerateError):  # the affine hypothesis of the subset stands alone
            hypotheses.append((keep, homography_from_matches(tie1[keep], tie2[keep])))
    for keep, M0 in hypotheses:
        # A fit to four or five rough tie points can be several pixels off;
        # a few rounds of matching and re-fitting at the coarsest level pull
        # a sound hypothesis in, while a wrong one stays poor.
        for _ in range(BOOTSTRAP_ROUNDS):
            uv2, _, ok = match_level(
                pyr1[level], pyr2[level], masks2[level], coarse_points, coarse_points, at_level(M0, level), half,
                COARSE_RADIUS, min_score,
            )
            count = int(ok.sum())
            if count < 8:
                break
            M0, _ = robust_homography(coarse_points[ok] * scale, uv2[ok] * scale, scale_px=2.0 * scale)
        if count > best_count + max(2, 0.05 * best_count):
            best, best_count, best_M = keep, count, M0
        if keep.all() and best_count >= GOOD_BOOTSTRAP_SHARE * len(coarse_points):
            break  # every tie point agrees with the images: no need to leave any out
    if best is None:
        raise NotEnoughMatchesError(
            f"tie points: no fit of M_I to them finds matches at the coarsest pyramid level (of "
            f"{len(coarse_points)} interest points); the tie points may be wrong, or the images may not show "
            "the same ground"
        )
    M_I = best_M
    if not best.all():
        i = int(np.flatnonzero(~best)[0])
        warnings.warn(
            f"tie point {i + 1} ({tie1[i, 0]:.1f}, {tie1[i, 1]:.1f}) -> ({tie2[i, 0]:.1f}, {tie2[i, 1]:.1f}) "
            "disagrees with the images and was left out of M_I",
            TiePointWarning,
            stacklevel=2,
        )
    return M_I, best
