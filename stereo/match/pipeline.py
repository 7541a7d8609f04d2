"""The matcher's stages in order (002 sections 2 to 2.3 and 3).

Pyramids and interest points, ``M_I`` bootstrapped from tie points and refined
by unconstrained hierarchical matching, ``Q`` by robust estimation, ``M_I``
recomputed so that ``M_I^T Q`` is skew-symmetric (002 eq. (11)), epipolar
matching of the interest points and of a dense grid with the left-right check,
and ``Q`` and ``M_I`` re-estimated from the dense matches (measured across the
epipolar lines as well as along them) and polished (:mod:`stereo.match.across`),
the matches then moved onto the new lines.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from stereo.config import Config, MatchingConfig
from stereo.errors import InputError, NotEnoughMatchesError
from stereo.geometry.fundamental import epipoles
from stereo.geometry.homography import homography_from_matches_compatible
from stereo.geometry.residuals import epipolar_distance, onto_epipolar_lines
from stereo.match.across import polish_geometry, robust_q
from stereo.match.bandwidth import blurred, gaussian_kernel, pair_blur
from stereo.match.bootstrap import check_tiepoints
from stereo.match.dense import DenseMatches, coarse_search_radius, match_region, predicted_parallax
from stereo.match.epipolar import REJECT_OUTSIDE, REJECT_REASONS
from stereo.match.interest import interest_points
from stereo.match.pyramid import (
    build_pyramid,
    level_scale,
    mask_pyramid,
    normalize_radiometry,
    pyramid_depth,
    valid_mask,
)
from stereo.match.sparse import automatic_tiepoints, sparse_stage
from stereo.progress import current_listener, listening
from stereo.timing import Clock

# Fewer accepted grid points than this share of those in the overlap means
# the images were not matched at all (different scenes, no overlap).
MIN_MATCHED_FRACTION = 0.05

# A tie point farther than this (px) from its epipolar line under the final Q
# is reported as wrong.
TIEPOINT_WARN_PX = 20.0


@dataclass(frozen=True)
class MatchResult:
    """Everything the matcher found.

    ``M_I`` (compatible with ``Q``) and ``Q`` (``u2^T Q u1 = 0``); accepted
    dense matches ``uv1``, ``uv2``, ``score``; rejected grid points
    ``rejected_uv1`` with ``rejected_reason`` (names from
    :data:`stereo.match.epipolar.REJECT_REASONS`); ``interest`` the level-0
    interest points and ``interest_accepted`` whether each matched;
    ``counts`` and ``timings`` (s) per stage; ``warnings`` as text;
    ``across`` (N, 2) the accepted matches as measured, across the epipolar
    lines too (what ``Q`` was fitted to; ``uv2`` lies on ``Q``'s lines);
    ``tie1``, ``tie2`` (T, 2) the tie points given (or found, when none were);
    ``precision`` (N,) the 1-sigma precision of each ``uv2`` along its
    epipolar line, in pixels of the second image
    (:func:`~stereo.match.epipolar.precision_along`); ``retried`` (N,)
    whether each match was found by a retry (which the GCPs are not moved
    onto, :class:`~stereo.match.dense.DenseMatches`); ``fill`` (N,) whether
    each is a fill point off the grid (:func:`~stereo.match.dense.fill_points`):
    they enter only the DEM cells no other match falls in
    (:func:`~stereo.dem.layers.in_empty_cells`), and ``Q``, the orientation,
    the GCPs and the run's self-check leave them out.
    """

    M_I: np.ndarray
    Q: np.ndarray
    uv1: np.ndarray
    uv2: np.ndarray
    score: np.ndarray
    rejected_uv1: np.ndarray
    rejected_reason: np.ndarray
    interest: np.ndarray
    interest_accepted: np.ndarray
    tiepoints_used: np.ndarray
    counts: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    across: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    tie1: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    tie2: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    precision: np.ndarray = field(default_factory=lambda: np.empty(0))
    retried: np.ndarray = field(default_factory=lambda: np.empty(0, bool))
    fill: np.ndarray = field(default_factory=lambda: np.empty(0, bool))

    @property
    def measured(self) -> np.ndarray:
        """(N,) bool: the matches on the grid, not fill points."""
        return ~self.fill if len(self.fill) == len(self.uv1) else np.ones(len(self.uv1), bool)


def prepare(image: np.ndarray, name: str, matching: MatchingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Radiometrically normalised image and its valid mask; an image smaller
    than the coarsest pyramid level, or blank, is an error naming ``name``."""
    height, width = np.shape(image)
    if min(height, width) < matching.pyramid_min_size:
        raise InputError(f"{name}: {width} x {height} pixels; the matcher needs at least matching.pyramid_min_size "
                         f"({matching.pyramid_min_size} px) on the short side")
    mask = valid_mask(image)
    if mask.sum() < 64 or float(np.ptp(np.asarray(image)[mask])) == 0.0:
        raise InputError(f"{name}: the image is blank (no texture to match)")
    return normalize_radiometry(image, mask), mask


@dataclass(frozen=True)
class PairGeometry:
    """The sparse stage's geometry (002 sections 2.1 to 2.3), which the dense
    stage starts from: ``M_I`` and ``Q``, the first image's epipole
    ``epipole1`` (3,), the seeds ``seed_uv`` (S, 2) (the interest-point
    matches that ``Q`` kept) with their parallaxes ``seed_t`` (S,)
    (:func:`~stereo.match.dense.predicted_parallax`), the tie points given or
    found ``tie1``, ``tie2`` (T, 2) and which were used, ``counts`` for the
    report and ``notes`` (warnings)."""

    M_I: np.ndarray
    Q: np.ndarray
    epipole1: np.ndarray
    seed_uv: np.ndarray
    seed_t: np.ndarray
    tie1: np.ndarray
    tie2: np.ndarray
    tiepoints_used: np.ndarray
    counts: dict
    notes: list

    def at_level_zero(self, level: int) -> PairGeometry:
        """The geometry found on pyramid level ``level`` of both images, in
        level-0 pixels: a level's pixel ``u`` is level 0's ``2**level u``
        (:mod:`stereo.match.pyramid`), so with ``S = level_scale(level)``
        ``M_I`` becomes ``S^-1 M_I S``, ``Q`` becomes ``S Q S`` and the
        points and parallaxes grow by ``2**level``."""
        S = level_scale(level)
        Sinv = np.linalg.inv(S)
        k = 2.0**level
        M_I = Sinv @ self.M_I @ S
        M_I /= M_I[2, 2]
        Q = S @ self.Q @ S
        return replace(self, M_I=M_I, Q=Q / np.linalg.norm(Q), epipole1=Sinv @ self.epipole1,
                       seed_uv=self.seed_uv * k, seed_t=self.seed_t * k, tie1=self.tie1 * k, tie2=self.tie2 * k)


def sparse_geometry(pyr1: list[np.ndarray], masks1: list[np.ndarray], pyr2: list[np.ndarray],
                    masks2: list[np.ndarray], points: list[np.ndarray], tie1: np.ndarray | None,
                    tie2: np.ndarray | None, config: Config) -> PairGeometry:
    """The sparse stage on the pyramids ``pyr1``, ``pyr2`` (level 0 first,
    with their masks) and the interest points ``points`` of each level of the
    first: tie points found by SIFT when ``tie1`` is None
    (:func:`~stereo.match.sparse.automatic_tiepoints`), then
    :func:`~stereo.match.sparse.sparse_stage`."""
    notes = []
    features = None
    if tie1 is None:
        tie1, tie2, features, note = automatic_tiepoints(pyr1, masks1, pyr2, masks2, config)
        notes.append(note)
    sparse = sparse_stage(pyr1, masks1, pyr2, masks2, points, tie1, tie2, config, features)
    e1, _ = epipoles(sparse.Q)
    inliers = sparse.inliers
    seed_uv = sparse.uv1[inliers]
    seed_t = predicted_parallax(seed_uv, sparse.uv2[inliers], sparse.M_I, e1)
    counts = {"unconstrained_matches": int(len(sparse.uv1)), "q_inliers_sparse": int(inliers.sum()),
              "sparse_source": sparse.source}
    return PairGeometry(sparse.M_I, sparse.Q, e1, seed_uv, seed_t, np.asarray(tie1, float), np.asarray(tie2, float),
                        sparse.tiepoints_used, counts, notes + list(sparse.notes))


def check_matched_share(accepted: int, overlap: int) -> None:
    """Refuse a dense stage that matched almost nothing of the overlap
    (:data:`MIN_MATCHED_FRACTION`): the images were not matched at all."""
    if accepted < max(8, MIN_MATCHED_FRACTION * overlap):
        raise NotEnoughMatchesError(
            f"matching: only {accepted} of the {overlap} grid points in the overlap matched; the images "
            "may not overlap under the tie points' M_I, show different scenes, or be too weakly textured"
        )


def refit_geometry(uv1: np.ndarray, uv2: np.ndarray, across: np.ndarray, near_step: np.ndarray, config: Config
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Q`` and ``M_I`` again from accepted dense matches (002 eq. (9) and
    (11)): ``Q`` from the matches ``uv1`` measured across the lines as well as
    along them (``across``), then ``M_I`` compatible with it from the matches
    ``uv2`` moved onto its lines, a smooth correction without the noise of the
    single offsets (which would cost accuracy where ``Q`` was already right).
    Returns ``Q``, ``M_I`` and ``uv2`` on ``Q``'s lines."""
    Q, q_inliers = robust_q(uv1, across, near_step, config)
    on_lines = onto_epipolar_lines(Q, uv1, uv2)
    M_I = homography_from_matches_compatible(uv1[q_inliers], on_lines[q_inliers], Q)
    return Q, M_I, on_lines


def tiepoint_warnings(Q: np.ndarray, tie1: np.ndarray, tie2: np.ndarray, used: np.ndarray) -> list[str]:
    """A warning for each tie point used that lies over :data:`TIEPOINT_WARN_PX` from its line under ``Q``."""
    tie_err = epipolar_distance(Q, tie1, tie2)
    return [f"tie point {i + 1} is {tie_err[i]:.0f} px from its epipolar line: it is probably wrong"
            for i in np.flatnonzero((tie_err > TIEPOINT_WARN_PX) & used)]


def match_pair(
    image1: np.ndarray,
    image2: np.ndarray,
    tie1: np.ndarray | None,
    tie2: np.ndarray | None,
    config: Config | None = None,
    tile: int | None = None,
    names: tuple[str, str] = ("first image", "second image"),
) -> MatchResult:
    """Match two images from four or more rough tie points.

    ``image1``, ``image2``: 2-D grey arrays (any depth; 0 = no data);
    ``tie1``, ``tie2``: (N, 2) tie points, or None for tie points found by
    SIFT (:func:`~stereo.match.sparse.automatic_tiepoints`). ``tile`` (px)
    runs the dense stage on square tiles of the first image of that side
    instead of all at once.
    ``names`` name the images in errors (their files, in a run).
    """
    config = config or Config()
    m = config.matching
    clock = Clock()
    notes: list[str] = []
    if tie1 is not None:
        tie1 = np.asarray(tie1, float)
        tie2 = np.asarray(tie2, float)
        check_tiepoints(tie1, tie2, image1.shape, image2.shape)
    img1, mask1 = prepare(image1, names[0], m)
    img2, mask2 = prepare(image2, names[1], m)
    levels = pyramid_depth(img1.shape, m.pyramid_min_size)
    pyr1, pyr2 = build_pyramid(img1, levels), build_pyramid(img2, levels)
    masks1, masks2 = mask_pyramid(mask1, levels), mask_pyramid(mask2, levels)
    clock.lap("pyramids")

    half = m.window // 2
    points = [
        interest_points(pyr1[lv], max(8, m.interest_cell >> lv), m.interest_per_cell, masks1[lv], border=half + 1)
        for lv in range(levels)
    ]
    clock.lap("interest_points")

    geometry = sparse_geometry(pyr1, masks1, pyr2, masks2, points, tie1, tie2, config)
    notes += geometry.notes
    tie1, tie2 = geometry.tie1, geometry.tie2
    clock.lap("sparse_matching")

    regions = _tiles(img1.shape, tile)
    coarse = coarse_search_radius(geometry.seed_uv, geometry.seed_t, levels - 1, m)
    first_blur = pair_blur(img1, mask1, img2, mask2, geometry.M_I)
    parts = []
    for i, region in enumerate(regions):
        with listening(_within_tile(i, len(regions))):
            parts.append(match_region(img1, mask1, img2, mask2, geometry.M_I, geometry.epipole1, geometry.seed_uv,
                                      geometry.seed_t, m, region=region, coarse_radius=coarse, first_blur=first_blur))
    dense = DenseMatches.concatenate(parts)
    clock.lap("dense_matching")

    ok = dense.reason == 0
    grid = ~dense.fill
    measured = ok & grid
    check_matched_share(int(measured.sum()), int(np.count_nonzero(grid & (dense.reason != REJECT_OUTSIDE))))
    uncertain = (dense.near_step | dense.retried)[measured]
    Q, M_I, _ = refit_geometry(dense.uv1[measured], dense.uv2[measured], dense.across[measured], uncertain, config)
    # The polish samples the second image on the first's grid too: where the
    # second is the finer, it is brought down as the dense stage brings the first.
    second_blur = pair_blur(img2, mask2, img1, mask1, np.linalg.inv(geometry.M_I))
    Q, M_I = polish_geometry(blurred(img1, mask1, gaussian_kernel(first_blur)), mask1,
                             blurred(img2, mask2, gaussian_kernel(second_blur)), mask2,
                             dense.uv1[measured], dense.uv2[measured], ~uncertain, Q, M_I, config)
    uv2 = onto_epipolar_lines(Q, dense.uv1[ok], dense.uv2[ok])
    clock.lap("refit")

    # Interest points of level 0 share the dense stage's fields: an interest
    # point is accepted when the grid point nearest it is.
    interest = points[0]
    step = m.grid_step
    accepted_grid = np.zeros((img1.shape[0] // step + 1, img1.shape[1] // step + 1), bool)
    cells = np.floor(dense.uv1[measured] / step).astype(int)
    accepted_grid[cells[:, 1], cells[:, 0]] = True
    near = np.floor(interest / step).astype(int)
    interest_ok = accepted_grid[near[:, 1], near[:, 0]]

    notes += tiepoint_warnings(Q, tie1, tie2, geometry.tiepoints_used)

    rejected = ~ok  # fill points are accepted matches
    reasons = np.array([REJECT_REASONS[int(r)] for r in dense.reason[rejected]], dtype=object)
    counts = {
        "pyramid_levels": levels,
        "interest_points": int(sum(len(p) for p in points)),
        "interest_points_level0": int(len(interest)),
        **geometry.counts,
        "dense_coarse_radius_px": int(coarse * 2 ** (levels - 1)),
        "grid_points": int(grid.sum()),
        "accepted": int(measured.sum()),
        "rejected": {name: int(np.count_nonzero(reasons == name)) for name in REJECT_REASONS.values()},
        "fill_points": int(dense.fill.sum()),
        "tiles": len(regions),
    }
    return MatchResult(
        M_I=M_I, Q=Q, uv1=dense.uv1[ok], uv2=uv2, score=dense.score[ok],
        rejected_uv1=dense.uv1[rejected], rejected_reason=reasons,
        interest=interest, interest_accepted=interest_ok, tiepoints_used=geometry.tiepoints_used,
        counts=counts, timings=clock.timings, warnings=notes, across=dense.across[ok], tie1=tie1, tie2=tie2,
        precision=dense.precision[ok], retried=dense.retried[ok], fill=dense.fill[ok],
    )


def _within_tile(index: int, count: int):
    """A progress listener that prefixes the running tile to what the dense stage tells."""
    outer = current_listener()

    def listener(message: str) -> None:
        if outer is not None:
            outer(message if count == 1 else f"tile {index + 1} of {count}, {message}")

    return listener


def _tiles(shape: tuple[int, int], tile: int | None) -> list[tuple[int, int, int, int]]:
    h, w = shape
    if tile is None or tile >= max(h, w):
        return [(0, 0, w, h)]
    return [(c, r, min(w, c + tile), min(h, r + tile)) for r in range(0, h, tile) for c in range(0, w, tile)]
