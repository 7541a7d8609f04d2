"""The sparse stage: matches spread over the overlap that fix the first ``Q``
and ``M_I`` (002 sections 2.1 and 2.2), and the checks that it did.

Owns the choice between the three ways in. The first is 002's: ``M_I`` from
the user's tie points, then unconstrained hierarchical correlation of
interest points through it (:mod:`stereo.match.bootstrap`). Unless that gives
:data:`STRONG_SPARSE_INLIERS` matches agreeing on ``Q``, the second, SIFT
features (:mod:`stereo.match.features`), is matched too: a few hundred
correlation matches can agree on a ``Q`` that is right where they are and
pixels wrong elsewhere (large parallax ranges, rotations and scales, which a
small 2-D search around the tie points' ``M_I`` reaches only in part), and
the tie points alone do not show it. When each way's ``Q`` explains the
other's matches, ``Q`` is fitted to both sets; otherwise the way whose ``Q``
explains more of the other's matches is kept. The tie points are the check
of either way: a ``Q`` that puts them far from their lines is not used.
Where neither gives a ``Q`` they agree with (relief large for the image
scale, whose steep slopes neither correlate through one plane nor keep their
SIFT descriptors between the views), the third way starts from the epipolar
lines of the tie points alone and refines them by rounds of epipolar
matching (:mod:`stereo.match.affine_bootstrap`); it is the last, since its
start assumes epipoles far from the images and it costs several dense
passes. When no way gives a ``Q``, the error names the figures of each, since
a wrong first ``Q`` makes every later stage wrong. Figures of the corpus
scenes that decided this: ``scripts/bench_corpus.py``, BENCHMARKS.md.

Where a pair comes without tie points, :func:`automatic_tiepoints` finds
them: SIFT matches that agree on a robust ``Q``, one per cell of a coarse
grid over their spread, so that 002's bootstrap from tie points runs as it
does from clicked ones.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from stereo.config import Config
from stereo.errors import DegenerateError, NotEnoughMatchesError, StereoError, first_line
from stereo.geometry.checks import in_line
from stereo.geometry.fundamental import fundamental_from_matches_robust
from stereo.geometry.homography import homography_from_matches_compatible
from stereo.geometry.residuals import epipolar_distance
from stereo.match.affine_bootstrap import affine_bootstrap
from stereo.match.bootstrap import TiePointWarning, bootstrap_homography, hierarchical_match, level_half
from stereo.match.features import FeatureMatches, feature_matches

# Fewer matches than this agreeing on the correlation's Q: the bootstrap
# failed (on the corpus of scripts/bench_corpus.py the failed ones have a few
# dozen at most, the sound ones more), and SIFT alone is used where it agrees
# with the tie points.
MIN_SPARSE_INLIERS = 50

# A correlation bootstrap with this many matches agreeing on Q is trusted
# without SIFT's opinion: smooth, well-textured pairs (sample_pairs/hills)
# reach it and skip SIFT's cost, while the corpus scenes whose correlation Q
# was pixels wrong away from its matches stay well below it
# (scripts/bench_corpus.py).
STRONG_SPARSE_INLIERS = 1000

# Each way's Q explains the other's matches when this share of them lies
# within the RANSAC threshold of its lines; then the two sets are one.
EXPLAINED_SHARE = 0.95

# Tie points are rough (a few px, the contract says); under a sound Q their
# median distance to their epipolar lines stays within a few px and none is
# far. Beyond either bound the other way in is tried, and a Q that still
# puts them there is refused.
TIE_MEDIAN_PX = 6.0
TIE_MAX_PX = 15.0

# Automatic tie points: one per cell of this many cells a side over the
# spread of the SIFT matches that agree on Q (the surest in each), so that
# they span the overlap as a person's clicks would.
AUTO_TIE_CELLS = 3

# Fewer SIFT matches than this agreeing on Q is no evidence that the images
# show the same ground: a dozen chance matches between different scenes can
# agree on some Q, while even the 256 px sample pair has hundreds.
MIN_AUTO_MATCHES = 30


@dataclass(frozen=True)
class SparseStage:
    """The sparse stage's answer: matches ``uv1``, ``uv2`` (N, 2) with
    ``inliers`` (N,) of ``Q``; ``M_I`` compatible with ``Q``; the tie
    points used for ``M_I`` (``tiepoints_used``) and their distances to
    their lines under ``Q`` (``tie_px``); ``source`` ``"correlation"``,
    ``"sift"``, ``"correlation+sift"`` (``Q`` fitted to both sets) or
    ``"tie-lines"`` (the third way); ``notes`` for the report."""

    uv1: np.ndarray
    uv2: np.ndarray
    inliers: np.ndarray
    Q: np.ndarray
    M_I: np.ndarray
    tiepoints_used: np.ndarray
    tie_px: np.ndarray
    source: str
    notes: list = field(default_factory=list)


def _tie_figure(tie_px: np.ndarray, used: np.ndarray) -> tuple[float, float]:
    """Median and largest distance (px) of the used tie points to their lines."""
    d = tie_px[used] if used.any() else tie_px
    return float(np.median(d)), float(np.max(d))


def _agrees(tie_px: np.ndarray, used: np.ndarray) -> bool:
    median, largest = _tie_figure(tie_px, used)
    return median <= TIE_MEDIAN_PX and largest <= TIE_MAX_PX


def _fit(uv1: np.ndarray, uv2: np.ndarray, tie1: np.ndarray, tie2: np.ndarray, used: np.ndarray, config: Config,
         source: str, notes: list) -> SparseStage:
    """``Q`` by robust estimation from ``uv1``, ``uv2``, ``M_I`` compatible with it (002 eq. (11))."""
    g = config.geometry
    Q, inliers = fundamental_from_matches_robust(uv1, uv2, g.ransac_threshold_px, g.ransac_confidence,
                                                 g.ransac_max_iters, g.seed)
    M_I = homography_from_matches_compatible(uv1[inliers], uv2[inliers], Q)
    return SparseStage(uv1, uv2, inliers, Q, M_I, used, epipolar_distance(Q, tie1, tie2), source, notes)


def _by_correlation(pyr1, pyr2, masks2, points, tie1, tie2, config: Config) -> SparseStage:
    m = config.matching
    half = m.window // 2
    levels = len(pyr1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TiePointWarning)
        M_I, used = bootstrap_homography(tie1, tie2, pyr1, pyr2, masks2, points[-1], level_half(half, levels - 1),
                                         m.min_score)
    notes = [str(w.message) for w in caught]
    sparse, _ = hierarchical_match(pyr1, pyr2, masks2, points, M_I, half, m.min_score)
    return _fit(sparse.uv1, sparse.uv2, tie1, tie2, used, config, "correlation", notes)


def _by_features(pyr1, masks1, pyr2, masks2, tie1, tie2, config: Config,
                 found: FeatureMatches | None = None) -> SparseStage:
    found = found if found is not None else feature_matches(pyr1, masks1, pyr2, masks2)
    if len(found.uv1) < 8:
        raise NotEnoughMatchesError(f"{len(found.uv1)} SIFT matches pass the ratio test, need 8")
    return _fit(found.uv1, found.uv2, tie1, tie2, np.ones(len(tie1), bool), config, "sift", [])


def _by_tie_lines(pyr1, masks1, pyr2, masks2, tie1, tie2, config: Config) -> tuple[SparseStage, int]:
    """The third way's answer and its number of rounds."""
    uv1, uv2, rounds = affine_bootstrap(pyr1, masks1, pyr2, masks2, tie1, tie2, config)
    return _fit(uv1, uv2, tie1, tie2, np.ones(len(tie1), bool), config, "tie-lines", []), rounds


def _summary(stage: SparseStage) -> str:
    median, largest = _tie_figure(stage.tie_px, stage.tiepoints_used)
    return (f"{len(stage.uv1)} matches, {int(stage.inliers.sum())} agree on Q, which puts the tie points "
            f"{median:.1f} px (median) to {largest:.1f} px from their lines")


def sparse_stage(pyr1: list[np.ndarray], masks1: list[np.ndarray], pyr2: list[np.ndarray], masks2: list[np.ndarray],
                 points: list[np.ndarray], tie1: np.ndarray, tie2: np.ndarray, config: Config,
                 features: FeatureMatches | None = None) -> SparseStage:
    """The first ``Q`` and ``M_I`` of a pair (module docstring): by
    correlation from the tie points, else by SIFT features (``features``
    when they were found already), else from the tie points' epipolar
    lines; ``points[l]`` the interest points of pyramid level ``l``. Raises
    :class:`~stereo.errors.NotEnoughMatchesError` naming each way's figures
    when none gives a ``Q`` that the tie points agree with."""
    figures = []
    first = second = None
    try:
        first = _by_correlation(pyr1, pyr2, masks2, points, tie1, tie2, config)
    except (NotEnoughMatchesError, DegenerateError) as exc:
        figures.append(f"correlation through the tie points' M_I: {first_line(exc)}")
    else:
        figures.append(f"correlation through the tie points' M_I: {_summary(first)}")
        if first.inliers.sum() >= STRONG_SPARSE_INLIERS and _agrees(first.tie_px, first.tiepoints_used):
            return _noted(first, None)
    try:
        second = _by_features(pyr1, masks1, pyr2, masks2, tie1, tie2, config, features)
    except StereoError as exc:
        figures.append(f"SIFT features: {first_line(exc)}")
    else:
        figures.append(f"SIFT features: {_summary(second)}")
    sound = [c for c in (first, second) if c is not None and _agrees(c.tie_px, c.tiepoints_used)]
    if not sound:
        tried = "; ".join(figures)
        try:
            third, rounds = _by_tie_lines(pyr1, masks1, pyr2, masks2, tie1, tie2, config)
        except (NotEnoughMatchesError, DegenerateError) as exc:
            figures.append(f"the tie points' epipolar lines: {first_line(exc)}")
        else:
            figures.append(f"the tie points' epipolar lines: {_summary(third)}")
            if third.inliers.sum() >= MIN_SPARSE_INLIERS and _agrees(third.tie_px, third.tiepoints_used):
                return _noted(third, f"sparse matching: {tried}; used the tie points' epipolar lines, refined in "
                                     f"{rounds} rounds ({_summary(third)})")
        raise NotEnoughMatchesError("sparse matching: " + "; ".join(figures) + "; the tie points may be wrong, or "
                                    "the images may not overlap or show the same ground")
    if len(sound) == 1:
        best = sound[0]
    else:
        best = _joined(first, second, tie1, tie2, config)
    bootstrapped = any(c is first for c in sound) and first.inliers.sum() >= MIN_SPARSE_INLIERS
    if bootstrapped and best.source != "sift":
        return _noted(best, None)
    return _noted(best, f"sparse matching: {figures[0]}; used {best.source} ({_summary(best)})")


def _explained(Q: np.ndarray, stage: SparseStage, threshold: float) -> float:
    """Share of ``stage``'s inlier matches within ``threshold`` px of ``Q``'s lines."""
    return float(np.mean(epipolar_distance(Q, stage.uv1[stage.inliers], stage.uv2[stage.inliers]) <= threshold))


def _joined(first: SparseStage, second: SparseStage, tie1: np.ndarray, tie2: np.ndarray, config: Config
            ) -> SparseStage:
    """Of two sound answers (correlation ``first``, SIFT ``second``): ``Q``
    fitted to both sets of matches where each way's ``Q`` explains the
    other's, else the one that explains more of the other's."""
    t = config.geometry.ransac_threshold_px
    by_first, by_second = _explained(first.Q, second, t), _explained(second.Q, first, t)
    if min(by_first, by_second) >= EXPLAINED_SHARE:
        both = _fit(np.vstack([first.uv1[first.inliers], second.uv1[second.inliers]]),
                    np.vstack([first.uv2[first.inliers], second.uv2[second.inliers]]), tie1, tie2,
                    first.tiepoints_used, config, "correlation+sift", first.notes)
        if _agrees(both.tie_px, both.tiepoints_used):
            return both
    return second if by_second >= by_first else first


def _noted(stage: SparseStage, note: str | None) -> SparseStage:
    """``stage`` with ``note`` added to its notes."""
    return replace(stage, notes=list(stage.notes) + ([note] if note else []))


def automatic_tiepoints(pyr1: list[np.ndarray], masks1: list[np.ndarray], pyr2: list[np.ndarray],
                        masks2: list[np.ndarray], config: Config
                        ) -> tuple[np.ndarray, np.ndarray, FeatureMatches, str]:
    """Tie points for a pair that has none (module docstring): ``tie1``,
    ``tie2`` (T, 2), the SIFT matches they came from and a note for the
    report. Raises :class:`~stereo.errors.NotEnoughMatchesError` when SIFT
    cannot find four spread matches that agree on ``Q``."""
    found = feature_matches(pyr1, masks1, pyr2, masks2)
    advice = "; click 4 or more tie points into tiepoints.csv"
    try:
        stage = _by_features(pyr1, masks1, pyr2, masks2, np.zeros((1, 2)), np.zeros((1, 2)), config, found)
    except StereoError as exc:
        raise NotEnoughMatchesError(f"tie points: none given, and SIFT found none: {first_line(exc)}{advice}") from None
    uv1, uv2 = stage.uv1[stage.inliers], stage.uv2[stage.inliers]
    if len(uv1) < MIN_AUTO_MATCHES:
        raise NotEnoughMatchesError(f"tie points: none given, and only {len(uv1)} of {len(found.uv1)} SIFT matches "
                                    f"agree on Q, need {MIN_AUTO_MATCHES}: the images may not show the same "
                                    f"ground{advice}")
    ratio = found.ratio[stage.inliers]
    lo, hi = uv1.min(axis=0), uv1.max(axis=0)
    cell = np.minimum((AUTO_TIE_CELLS * (uv1 - lo) / np.maximum(hi - lo, 1e-9)).astype(int), AUTO_TIE_CELLS - 1)
    key = cell[:, 1] * AUTO_TIE_CELLS + cell[:, 0]
    order = np.lexsort((ratio, key))
    first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    if len(first) < 4 or in_line(uv1[first]) or in_line(uv2[first]):
        raise NotEnoughMatchesError(f"tie points: none given, and the {len(uv1)} SIFT matches that agree on Q do not "
                                    f"spread over the overlap{advice}")
    note = (f"tie points: none given; {len(first)} found among {len(uv1)} SIFT matches that agree on Q "
            f"(of {len(found.uv1)})")
    return uv1[first], uv2[first], found, note
