"""A run's self-assessment: figures that need no truth, and a verdict.

Owns :func:`assess_run`, which compares what a run measured with what its
inputs allow and returns a :class:`Quality`: ``good``, ``suspect`` (the DEM
was made, but a figure says it may be wrong) or ``failed`` (a figure says it
is wrong), with the reasons in words. The tests, each against a threshold
below:

* the GCPs' RMS reprojection residual against the clicks' noise, estimated
  from the GCPs' own distances to the epipolar lines of the final ``Q``
  (:func:`~stereo.recon.gcp_refine.click_noise`), and that noise itself;
* the tie points' distances to the final epipolar lines;
* the share of the overlap matched, and of the candidate matches rejected by
  the left-right check (from :attr:`MatchResult.counts`);
* ``Q``'s stability: ``Q`` refitted on two random halves of the dense
  matches as measured (:attr:`MatchResult.across`), the two fits compared
  over the overlap (:func:`q_halves_distance`);
* the share of the triangulated points that survive the filters;
* the heights' scatter between neighbouring points, in parallax pixels
  (:func:`roughness_px`), the precision of the matches along the lines.

With three views every test runs on each pair of views, the worst pair
counting. The thresholds are the constants below; ``scripts/bench_corpus.py``
(the corpus of issue 16, scenes nobody tuned on, scored against their truth)
decides them: none of its scenes that the truth scores well may be called
``suspect``, and none it scores badly ``good``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from stereo.errors import DegenerateError
from stereo.geometry.fundamental import fundamental_from_matches
from stereo.geometry.residuals import epipolar_distance, onto_epipolar_lines
from stereo.match.epipolar import REJECT_LR, REJECT_OUTSIDE, REJECT_REASONS
from stereo.match.pipeline import MatchResult
from stereo.recon.gcp_refine import click_noise
from stereo.recon.orientation import GroundObservations, Orientation
from stereo.recon.points import WorldPoints
from stereo.robust import nmad

GOOD, SUSPECT, FAILED = "good", "suspect", "failed"
VERDICTS = (GOOD, SUSPECT, FAILED)

# GCP residuals. With cameras that fit, the RMS reprojection residual of a
# GCP observation (a 2-D distance) is at most about the clicks' noise times
# sqrt(2) (less by the share of the observations the fit spends, and where
# the clicks were moved onto the match field), so the ratio is at most about 1;
# a residual several times that is a model the clicks do not agree with (a
# wrong Q, GCP coordinates wrong, the camera model short of the scene). The
# projective absolute transform absorbs much of a few GCPs' error, so the
# factor is small: 2 is about four standard errors of the ratio with a dozen
# GCPs (each RMS, of the residuals and of the noise, known to about a fifth).
# Below the floor a residual is within what a projective camera model fits
# anyway, and the ratio to very accurate clicks says nothing.
GCP_RESIDUAL_FACTOR = 2.0
GCP_RESIDUAL_FLOOR_PX = 0.5
# The clicks' noise itself (px per coordinate): a person clicks to a pixel or
# better, a measured GCP to tenths; clicks that lie farther from the lines of
# the dense matches are either clicked far off or seen through a wrong Q.
CLICK_NOISE_SUSPECT_PX = 1.5
# The GCP residual that no click noise excuses: the cameras put the ground
# control this far from where it was clicked.
GCP_RESIDUAL_FAILED_PX = 10.0

# Tie points: clicked roughly, a few pixels from their true matches, so their
# median distance to the final epipolar lines is a few pixels under a right Q
# (one wrong tie point is the matcher's own warning). Tens of pixels means
# the tie points or Q are wrong; beyond the matcher's TIEPOINT_WARN_PX (a
# tie point "probably wrong") for most of them, the run fails.
TIEPOINT_SUSPECT_PX = 10.0
TIEPOINT_FAILED_PX = 20.0

# The share of the grid points in the overlap (not outside the second image)
# that matched. A textured overlap matches almost everywhere; much less means
# large areas the matcher could not follow (too large a parallax range for
# the search, a wrong Q, occlusions). The matcher itself refuses fewer than
# its MIN_MATCHED_FRACTION.
MATCHED_SHARE_SUSPECT = 0.4
# Of the grid points that found a match above the least score, the share the
# left-right check rejected: a right geometry and a reachable parallax make
# the two directions agree but at occlusions and in weak texture; a wrong Q
# or a search that misses the parallax makes them disagree widely.
LEFT_RIGHT_SUSPECT = 0.3

# Q's stability (px): the RMS distance between the epipolar lines of the two
# half-fits over the overlap. Thousands of matches pin Q down to hundredths
# of a pixel; a Q that the matches do not determine (few of them, in a
# corner, or on a plane) differs between halves by pixels.
Q_HALVES_SUSPECT_PX = 0.5
Q_HALVES_FAILED_PX = 5.0
# The half-fits use the matches within this distance (px) of Q's lines (an
# outlier swings a linear fit), at most Q_HALF_MATCHES each, and are
# compared at most at Q_COMPARE_POINTS points of the overlap.
Q_INLIER_PX = 2.0
Q_HALF_MATCHES = 20_000
Q_COMPARE_POINTS = 20_000
# Fewer dense matches than this leave no halves to fit.
Q_MIN_MATCHES = 32

# Triangulated points that survive the filters (rays that miss each other,
# points behind a camera, isolated points): a right geometry keeps most of
# them (all but occlusions and outliers); ground control that warps the
# model pushes many out of the height range, a wrong geometry makes the rays miss.
POINTS_KEPT_SUSPECT = 0.8


# The heights' scatter between neighbouring points, in parallax pixels
# (:func:`roughness_px`: a point's height minus the mean of its
# ROUGHNESS_NEIGHBOURS nearest neighbours', robustly, times the parallax that
# a metre of height makes in the first image, :func:`parallax_per_metre`).
# It is the matcher's precision along the epipolar lines as the heights see
# it, scaled so that scenes of any GSD and base compare: a correlation
# matcher on texture it follows is good to a small fraction of a pixel, and
# a smooth surface (relief, roofs) barely adds to it, since the neighbours
# are a few grid steps apart. The DEM's error is larger than this scatter
# (neighbours share their window's errors, and the slopes' foreshortening
# errors), so a scatter of a third of a pixel goes with a DEM whose NMAD
# nears a whole parallax pixel: matches that only roughly agree
# (foreshortened slopes, weak texture, a search at its limit).
# scripts/bench_corpus.py decides the threshold, as every one here.
ROUGHNESS_SUSPECT_PX = 0.35
# The neighbours of a point, and how many points are scored at most (evenly
# strided); the parallax per metre is the median over at most
# PARALLAX_SAMPLE points.
ROUGHNESS_NEIGHBOURS = 8
ROUGHNESS_MAX_POINTS = 50_000
PARALLAX_SAMPLE = 5000


@dataclass(frozen=True)
class Quality:
    """A run's verdict (one of :data:`VERDICTS`), the reasons for it in
    words (the failing ones first) and every figure computed (floats, None
    where a figure could not be computed)."""

    verdict: str
    reasons: list = field(default_factory=list)
    figures: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.verdict not in VERDICTS:
            raise ValueError(f"Quality: verdict {self.verdict!r}; expected one of {', '.join(VERDICTS)}")

    def as_dict(self) -> dict:
        """report.json's ``quality`` block."""
        return {"verdict": self.verdict, "reasons": list(self.reasons), "figures": dict(self.figures)}


def q_halves_distance(match: MatchResult, seed: int = 0) -> float | None:
    """RMS distance (px) between the epipolar lines of ``Q`` refitted on two
    random halves of ``match``'s dense matches as measured (those within
    :data:`Q_INLIER_PX` of ``Q``'s lines), at the grid points of the overlap:
    the accepted matches, and the rejected grid points inside the second
    image with ``M_I u`` (on ``Q``'s line, ``M_I`` being compatible with
    ``Q``). Each point is moved onto the first half-fit's line and measured
    from the second's. None for too few matches; infinite when a half does
    not determine ``Q`` at all. Fill points (``match.fill``) are left out:
    ``Q`` was not fitted to them."""
    if len(match.across) != len(match.uv1):
        return None
    measured = match.measured
    uv1, across, uv2 = match.uv1[measured], match.across[measured], match.uv2[measured]
    if len(uv1) < Q_MIN_MATCHES:
        return None
    rng = np.random.default_rng(seed)
    inliers = np.flatnonzero(epipolar_distance(match.Q, uv1, across) <= Q_INLIER_PX)
    if len(inliers) < Q_MIN_MATCHES:
        return None
    order = rng.permutation(inliers)
    half = min(len(order) // 2, Q_HALF_MATCHES)
    try:
        fits = [fundamental_from_matches(uv1[part], across[part]) for part in (order[:half], order[half:2 * half])]
    except DegenerateError:
        return math.inf
    inside = match.rejected_reason != REJECT_REASONS[REJECT_OUTSIDE]
    rejected = match.rejected_uv1[inside]
    on_line = np.column_stack([rejected, np.ones(len(rejected))]) @ match.M_I.T
    a = np.vstack([uv1, rejected])  # (P, 2)
    b = np.vstack([uv2, on_line[:, :2] / on_line[:, 2:]])
    pick = rng.choice(len(a), Q_COMPARE_POINTS, replace=False) if len(a) > Q_COMPARE_POINTS else slice(None)
    a, b = a[pick], b[pick]
    d = epipolar_distance(fits[1], a, onto_epipolar_lines(fits[0], a, b))
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d * d))) if len(d) else None


def matched_shares(counts: Mapping) -> tuple[float | None, float | None]:
    """From a matching's ``counts``: the share of the grid points in the
    overlap that were accepted, and of those that found a match above the
    least score the share the left-right check rejected (None without
    grid points)."""
    rejected = counts.get("rejected", {})
    overlap = counts.get("grid_points", 0) - rejected.get(REJECT_REASONS[REJECT_OUTSIDE], 0)
    accepted = counts.get("accepted", 0)
    lr = rejected.get(REJECT_REASONS[REJECT_LR], 0)
    return (accepted / overlap if overlap > 0 else None,
            lr / (accepted + lr) if accepted + lr > 0 else None)


def gcp_click_noise(gcps: GroundObservations, views: tuple[str, ...], pairs: Mapping[str, MatchResult]
                    ) -> float | None:
    """The clicks' noise (px per coordinate) of the GCPs clicked in both
    views of a pair, pooled over the pairs (RMS), from their distances to
    the pair's final epipolar lines; None when no GCP is clicked twice."""
    index = {name: i for i, name in enumerate(views)}
    squares, n = 0.0, 0
    for name, match in pairs.items():
        a, b = (index[v] for v in name.split("_"))
        both = np.intersect1d(gcps.ids[gcps.view == a], gcps.ids[gcps.view == b])
        if len(both) == 0:
            continue
        rows_a = [np.flatnonzero((gcps.view == a) & (gcps.ids == g))[0] for g in both]
        rows_b = [np.flatnonzero((gcps.view == b) & (gcps.ids == g))[0] for g in both]
        squares += click_noise(match.Q, gcps.uv[rows_a], gcps.uv[rows_b]) ** 2 * len(both)
        n += len(both)
    return math.sqrt(squares / n) if n else None


def parallax_per_metre(A_ray: np.ndarray, A_seen: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Pixels (N,) that the world points ``xyz`` (N, 3) move in the image of
    camera ``A_seen`` when they rise one metre along the rays of camera
    ``A_ray``: the parallax a metre of height makes, from the cameras alone
    (``A_ray`` the second view's camera and ``A_seen`` the first's gives it
    in the first image's pixels)."""
    centre = np.linalg.svd(A_ray)[2][-1]
    if abs(centre[3]) < 1e-12:  # a camera at infinity: its rays are parallel
        direction = np.broadcast_to(centre[:3], xyz.shape)
    else:
        direction = xyz - centre[:3] / centre[3]
    up = xyz + direction / direction[:, 2:3]  # one metre higher on the ray
    ends = [np.column_stack([X, np.ones(len(X))]) @ A_seen.T for X in (xyz, up)]
    return np.linalg.norm(ends[1][:, :2] / ends[1][:, 2:] - ends[0][:, :2] / ends[0][:, 2:], axis=1)


def roughness_px(xyz: np.ndarray, px_per_m: float) -> float | None:
    """The heights' scatter between neighbouring points in parallax pixels:
    the NMAD of each point's height minus the mean height of its
    :data:`ROUGHNESS_NEIGHBOURS` nearest neighbours in (x, y), over at most
    :data:`ROUGHNESS_MAX_POINTS` of the points ``xyz`` (N, 3), times
    ``px_per_m`` (:func:`parallax_per_metre`). None for too few points."""
    xyz = np.asarray(xyz, dtype=float)
    if len(xyz) <= ROUGHNESS_NEIGHBOURS:
        return None
    probe = xyz[:: max(1, len(xyz) // ROUGHNESS_MAX_POINTS)]
    _, idx = cKDTree(xyz[:, :2]).query(probe[:, :2], k=ROUGHNESS_NEIGHBOURS + 1)  # the nearest: the point itself
    return nmad(probe[:, 2] - xyz[idx[:, 1:], 2].mean(axis=1)) * px_per_m


def _label(name: str, many: bool) -> str:
    return f" ({name.replace('_', '-')})" if many else ""


def assess_run(pairs: Mapping[str, MatchResult], views: tuple[str, ...], gcps: GroundObservations,
               orientation: Orientation, points: WorldPoints, *, measured: np.ndarray | None = None,
               seed: int = 0) -> Quality:
    """The verdict of a run from what it has.

    Parameters
    ----------
    pairs : mapping of str to MatchResult
        The matchings by pair name (``left_right``, and with three views
        ``left_third``, ``right_third``), each with its final ``Q``, its
        dense matches (as measured too), counts and tie points.
    views : tuple of str
        The view names; a pair's name is its two views joined by ``_``.
    gcps : GroundObservations
        The GCP observations as clicked (``view`` indexes ``views``).
    orientation : Orientation
        The cameras, with the GCP residuals (px, m) per observation of
        ``gcps`` and the GCPs dropped.
    points : WorldPoints
        The triangulated points and which survive the filters.
    measured : (N,) bool array or None
        The points of grid matches (None: all): the heights' scatter and the
        share kept leave the fill points out
        (:attr:`~stereo.match.pipeline.MatchResult.fill`), which are less
        precise by design and enter only the DEM's empty cells.
    seed : int
        Picks the random halves of :func:`q_halves_distance`.
    """
    many = len(pairs) > 1
    found: list[tuple[str, str]] = []  # (verdict, sentence)

    def flag(level: str, sentence: str) -> None:
        found.append((level, sentence))

    figures: dict = {}

    used = ~np.isin(gcps.ids.astype(str), [str(i) for i in orientation.dropped_ids])
    gcp_px = float(np.sqrt(np.mean(orientation.gcp_residual_px[used] ** 2)))
    gcp_m = float(np.sqrt(np.mean(orientation.gcp_residual_m[used] ** 2)))
    noise = gcp_click_noise(gcps, views, pairs)
    allowed = None if noise is None else max(GCP_RESIDUAL_FACTOR * math.sqrt(2.0) * noise, GCP_RESIDUAL_FLOOR_PX)
    figures.update(gcp_rms_px=gcp_px, gcp_rms_m=gcp_m, click_noise_px=noise, gcp_residual_allowed_px=allowed)
    if gcp_px > GCP_RESIDUAL_FAILED_PX:
        flag(FAILED, f"the GCPs' RMS residual is {gcp_px:.1f} px ({gcp_m:.2f} m): the cameras do not "
                     "fit the ground control")
    elif allowed is not None and gcp_px > allowed:
        flag(SUSPECT, f"the GCPs' RMS residual is {gcp_px:.2f} px ({gcp_m:.2f} m), more than "
                      f"{GCP_RESIDUAL_FACTOR:g} times what clicks of {noise:.2f} px of noise allow: "
                      "some GCP coordinates or clicks are wrong, or the geometry is")
    if noise is not None and noise > CLICK_NOISE_SUSPECT_PX:
        flag(SUSPECT, f"the GCP clicks lie {noise * math.sqrt(2.0):.1f} px (RMS) from the epipolar lines "
                      "of the matches: they are clicked far off, or Q is wrong")

    tie_worst, q_worst, share_worst, lr_worst = None, None, None, None
    for name, match in pairs.items():
        label = _label(name, many)
        ties = epipolar_distance(match.Q, match.tie1, match.tie2) if len(match.tie1) else np.empty(0)
        if len(ties):
            median = float(np.median(ties))
            tie_worst = median if tie_worst is None else max(tie_worst, median)
            span = f"{np.min(ties):.0f}-{np.max(ties):.0f} px"
            if median > TIEPOINT_FAILED_PX:
                flag(FAILED, f"Q puts the tie points {span} from their epipolar lines{label}: Q or the "
                             "tie points are wrong")
            elif median > TIEPOINT_SUSPECT_PX:
                flag(SUSPECT, f"Q puts the tie points {span} from their epipolar lines{label} "
                              f"(median {median:.0f} px): Q may be wrong")
        share, lr = matched_shares(match.counts)
        if share is not None:
            share_worst = share if share_worst is None else min(share_worst, share)
            if share < MATCHED_SHARE_SUSPECT:
                flag(SUSPECT, f"only {100 * share:.0f} % of the overlap matched{label}")
        if lr is not None:
            lr_worst = lr if lr_worst is None else max(lr_worst, lr)
            if lr > LEFT_RIGHT_SUSPECT:
                flag(SUSPECT, f"the left-right check rejected {100 * lr:.0f} % of the matches{label}: "
                              "the two directions of matching disagree")
        q = q_halves_distance(match, seed)
        if q is not None:
            q_worst = q if q_worst is None else max(q_worst, q)
            if math.isinf(q):
                flag(SUSPECT, f"half of the matches does not determine Q{label}: the matches barely do")
            elif q > Q_HALVES_SUSPECT_PX:
                flag(FAILED if q > Q_HALVES_FAILED_PX else SUSPECT,
                     f"Q refitted on two halves of the matches moves the epipolar lines by {q:.2f} px "
                     f"(RMS){label}: the matches do not determine Q")
    figures.update(tiepoint_median_px=tie_worst, matched_share=share_worst, left_right_rejected_share=lr_worst,
                   q_halves_rms_px=q_worst)

    measured = np.ones(len(points.keep), bool) if measured is None else measured
    xyz = points.xyz[points.keep & measured]  # the parallax in the first image's pixels, as the heights' scatter
    sample = xyz[:: max(1, len(xyz) // PARALLAX_SAMPLE)]
    ppm = float(np.median(parallax_per_metre(orientation.A2, orientation.A1, sample))) if len(sample) else None
    figures["parallax_px_per_m"] = ppm
    figures["roughness_px"] = None if ppm is None else roughness_px(xyz, ppm)
    if figures["roughness_px"] is not None and figures["roughness_px"] > ROUGHNESS_SUSPECT_PX:
        flag(SUSPECT, f"neighbouring points' heights scatter by {figures['roughness_px']:.2f} parallax px (NMAD): "
                      "the matches agree only roughly, and the DEM's error is larger still")
    kept = float(np.mean(points.keep[measured])) if measured.any() else None
    figures["points_kept_share"] = kept
    if kept is not None and kept < POINTS_KEPT_SUSPECT:
        flag(SUSPECT, f"only {100 * kept:.0f} % of the triangulated points survive the filters "
                      "(outside the height range, rays that miss each other, isolated points)")

    found.sort(key=lambda f: VERDICTS.index(f[0]), reverse=True)
    verdict = found[0][0] if found else GOOD
    figures = {k: (None if v is None or not math.isfinite(v) else round(float(v), 4)) for k, v in figures.items()}
    return Quality(verdict, [sentence for _, sentence in found], figures)
