"""The ground-control check of ``stereo check-gcps``: the three opinions on every GCP, and the verdicts.

Owns :func:`check_gcps`, which needs only the GCP observations (and
optionally the ``Q`` of a run, :func:`read_run_fundamental`), the
:class:`GcpCheck` it returns, and the rule that turns scores into verdicts:
a GCP is a ``"blunder"`` when its invariant score
(:mod:`stereo.gcpcheck.invariant_opinion`) exceeds the threshold or the
resection opinion (:mod:`stereo.gcpcheck.resection_opinion`: cameras
resected from the other GCPs) flags it; ``"ok"`` when neither does but one
of them could have judged it (the invariants: its score ceiling is above
the threshold; the resection: an image or the height judged it); and
``"unchecked"`` otherwise (image noise swamps the invariants, and too few
GCPs are seen in its images for the resection). The residual opinion
(:mod:`stereo.gcpcheck.residual_opinion`) is reported beside the verdict and
does not change it; when ``H`` cannot be fitted to all the GCPs and the
resection opinion names blunders, it is fitted without them. When the
residuals cannot be given either and no GCP has a verdict, nothing was
checked and :func:`check_gcps` raises.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from stereo.errors import (
    DegenerateError,
    InputError,
    NotEnoughMatchesError,
)
from stereo.gcpcheck.invariant_opinion import (
    INVARIANT_THRESHOLD,
    MIN_FOR_Q,
    MIN_GCPS,
    SATURATED_DISTANCE,
    invariant_opinion,
)
from stereo.gcpcheck.resection_opinion import (
    HEIGHT_THRESHOLD,
    RESECTION_THRESHOLD,
    ResectionOpinion,
    resection_opinion,
)
from stereo.gcpcheck.residual_opinion import (
    RESIDUAL_THRESHOLD,
    ResidualOpinion,
    residual_opinion,
)
from stereo.geometry.checks import as_matrix
from stereo.geometry.fundamental import fundamental_from_matches, fundamental_from_matches_robust
from stereo.io.pairfolder import GroundControl, Pair

VIEWS = ("left", "right")

# When all the GCPs do not determine Q by the linear fit (a blunder can make
# the 8-point system ambiguous), the residual opinion takes the robust fit with
# this inlier threshold on the symmetric epipolar distance: a few times the
# GCP noise, well below the blunders that bend Q.
ROBUST_Q_THRESHOLD_PX = 2.0


@dataclass(frozen=True, eq=False)
class GcpCheck:
    """Both opinions on each GCP, in order of first appearance in ``gcps.csv``.

    Attributes
    ----------
    ids : (K,) str array
    in_left, in_right : (K,) bool arrays
        Where the GCP is observed.
    invariant_score : (K,) array
        Median eq. (34) distance of the six-point sets containing the GCP
        over that of the sets without it (about 1 when it agrees with the
        others); NaN when unchecked.
    distance_with, distance_without : (K,) arrays
        The two medians of the score.
    score_ceiling : (K,) array
        About the largest score any error of the GCP could give (see
        :attr:`~stereo.gcpcheck.invariant_opinion.InvariantOpinion.ceiling`);
        at or below the threshold the GCP is ``"unchecked"``.
    sets_with : (K,) int array
        Non-degenerate six-point sets that contain the GCP.
    verdict : (K,) str array
        ``"ok"``, ``"blunder"`` or ``"unchecked"``.
    resection_px : (K, 2) array
        Left and right leave-one-out residuals of the resection opinion,
        pixels; NaN where not judged.
    resection_score : (K, 2) array
        Their image scores.
    height_error_m : (K,) array
        Surveyed ``z`` minus the height the two images give the GCP with the
        leave-one-out cameras; NaN unless judged in both images.
    height_score : (K,) array
        ``|height_error_m|`` over its spread.
    resection_flag : (K,) bool array
        The resection opinion calls the GCP a blunder.
    resection_reason : (K,) str array
        What it sees in a flagged GCP ("" elsewhere).
    residual_px : (K,) array
        Largest reprojection residual of the GCP under ``H`` fitted to all
        observations; NaN when the residual check could not run.
    residual_score : (K,) array
        ``residual_px`` over the median of all GCPs.
    residual_flag : (K,) bool array
        The residual opinion calls the GCP a blunder.
    threshold, residual_threshold, resection_threshold, height_threshold : float
        The rules of the opinions.
    q_source : str
        ``"run"`` (a given ``Q``) or ``"gcps"`` (fitted to the GCPs).
    n_subsets, n_degenerate : int
        Six-point sets compared and those skipped as degenerate.
    invariant_note, residual_note, resection_note : str or None
        Why an opinion could not be given at all.
    notes : tuple of str
        Caveats (fallbacks in fitting ``Q``).
    """

    ids: np.ndarray
    in_left: np.ndarray
    in_right: np.ndarray
    invariant_score: np.ndarray
    distance_with: np.ndarray
    distance_without: np.ndarray
    score_ceiling: np.ndarray
    sets_with: np.ndarray
    verdict: np.ndarray
    resection_px: np.ndarray
    resection_score: np.ndarray
    height_error_m: np.ndarray
    height_score: np.ndarray
    resection_flag: np.ndarray
    resection_reason: np.ndarray
    residual_px: np.ndarray
    residual_score: np.ndarray
    residual_flag: np.ndarray
    threshold: float
    residual_threshold: float
    resection_threshold: float
    height_threshold: float
    q_source: str
    n_subsets: int
    n_degenerate: int
    invariant_note: str | None
    residual_note: str | None
    resection_note: str | None
    notes: tuple[str, ...]

    @property
    def blunders(self) -> tuple[str, ...]:
        """Ids of the GCPs with verdict ``"blunder"``."""
        return tuple(str(i) for i in self.ids[self.verdict == "blunder"])

    @property
    def resection_flags(self) -> tuple[str, ...]:
        """Ids the resection opinion flags."""
        return tuple(str(i) for i in self.ids[self.resection_flag])

    def reasons(self) -> tuple[tuple[str, str], ...]:
        """``(id, why)`` of each blunder: what each opinion that flags it sees."""
        out = []
        for k in np.flatnonzero(self.verdict == "blunder"):
            why = []
            if self.invariant_score[k] > self.threshold:
                why.append(f"its six-point sets disagree with the world (invariant score "
                           f"{self.invariant_score[k]:.1f} > {self.threshold:g})")
            if self.resection_flag[k]:
                why.append(str(self.resection_reason[k]))
            out.append((str(self.ids[k]), "; ".join(why)))
        return tuple(out)

    @property
    def residual_flags(self) -> tuple[str, ...]:
        """Ids the residual opinion flags."""
        return tuple(str(i) for i in self.ids[self.residual_flag])

    def to_dict(self) -> dict:
        """The figures as plain JSON values (NaN as None)."""

        def plain(x):
            x = float(x)
            return x if math.isfinite(x) else None

        gcps = [
            {
                "id": str(self.ids[k]),
                "in_left": bool(self.in_left[k]),
                "in_right": bool(self.in_right[k]),
                "invariant_score": plain(self.invariant_score[k]),
                "distance_with": plain(self.distance_with[k]),
                "distance_without": plain(self.distance_without[k]),
                "score_ceiling": plain(self.score_ceiling[k]),
                "sets_with": int(self.sets_with[k]),
                "verdict": str(self.verdict[k]),
                "resection_px_left": plain(self.resection_px[k, 0]),
                "resection_px_right": plain(self.resection_px[k, 1]),
                "resection_score_left": plain(self.resection_score[k, 0]),
                "resection_score_right": plain(self.resection_score[k, 1]),
                "height_error_m": plain(self.height_error_m[k]),
                "height_score": plain(self.height_score[k]),
                "resection_flag": bool(self.resection_flag[k]),
                "resection_reason": str(self.resection_reason[k]) or None,
                "residual_px": plain(self.residual_px[k]),
                "residual_score": plain(self.residual_score[k]),
                "residual_flag": bool(self.residual_flag[k]),
            }
            for k in range(len(self.ids))
        ]
        return {
            "gcps": gcps,
            "blunders": list(self.blunders),
            "reasons": dict(self.reasons()),
            "resection_flags": list(self.resection_flags),
            "residual_flags": list(self.residual_flags),
            "threshold": self.threshold,
            "residual_threshold": self.residual_threshold,
            "resection_threshold": self.resection_threshold,
            "height_threshold": self.height_threshold,
            "q_source": self.q_source,
            "n_subsets": self.n_subsets,
            "n_degenerate": self.n_degenerate,
            "invariant_note": self.invariant_note,
            "residual_note": self.residual_note,
            "resection_note": self.resection_note,
            "notes": list(self.notes),
        }


def _check_threshold(value: float, name: str) -> float:
    if not (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value) and value > 1):
        raise InputError(f"{name}: expected a number above 1 (a ratio to the typical GCP), got {value!r}")
    return float(value)


def _residual_q(uv_left: np.ndarray, uv_right: np.ndarray) -> tuple[np.ndarray, str | None]:
    """``Q`` of all GCPs seen in both images; the robust fit when the linear one is ambiguous."""
    try:
        return fundamental_from_matches(uv_left, uv_right), None
    except DegenerateError as linear_error:
        try:
            Q, inliers = fundamental_from_matches_robust(uv_left, uv_right, threshold_px=ROBUST_Q_THRESHOLD_PX)
        except (DegenerateError, NotEnoughMatchesError) as exc:
            raise DegenerateError(f"{linear_error}; robust fit: {exc}") from None
        return Q, (
            f"the residuals use Q of the {int(np.count_nonzero(inliers))} of {len(inliers)} GCPs within "
            f"{ROBUST_Q_THRESHOLD_PX:g} px of their epipolar lines (the linear fit of all is ambiguous)"
        )


def _blind_note(ids, distance_without, threshold: float) -> str:
    """Why GCPs whose score ceiling is below the threshold are unchecked."""
    return (
        f"{', '.join(str(i) for i in ids)}: unchecked by the invariants: the six-point sets without "
        f"{'it' if len(ids) == 1 else 'each'} already disagree with the world by a median eq. (34) distance of "
        f"{float(np.median(distance_without)):.2g} (image noise against the relief and parallax of the GCPs), "
        f"so no error could raise a score above {threshold:g} (unrelated invariants are {SATURATED_DISTANCE:g} "
        "apart); see the residuals"
    )


def _invariant_check(uv_left, uv_right, world, ids, Q, threshold: float):
    """Invariant scores with the worst GCP set aside while it exceeds ``threshold``.

    A blunder raises the scores of the GCPs it shares sets with (and, left in
    the fit of ``Q``, bends the ``Q`` that judges them), so after the worst
    GCP is found above the threshold it is set aside and the others are
    scored again without it, until none exceeds it or too few GCPs would
    remain to leave one out. Each GCP set aside is finally scored against
    the remaining ones alone. Returns ``(columns, n_subsets, n_degenerate,
    notes)``, ``columns`` a dict of arrays over the points given, named as the
    fields of :class:`~stereo.gcpcheck.invariant_opinion.InvariantOpinion`.
    """
    k = len(uv_left)
    min_keep = MIN_GCPS if Q is not None else MIN_FOR_Q + 1

    def opinion(rows):
        return invariant_opinion(uv_left[rows], uv_right[rows], world[rows], ids[rows], Q=Q)

    accepted = np.arange(k)
    first = current = opinion(accepted)
    notes = list(first.notes)
    set_aside: list[int] = []
    while np.any(np.isfinite(current.score)) and len(accepted) - 1 >= min_keep:
        worst = int(np.nanargmax(current.score))
        if not current.score[worst] > threshold:
            break
        set_aside.append(int(accepted[worst]))
        accepted = np.delete(accepted, worst)
        current = opinion(accepted)
        notes.extend(n for n in current.notes if n not in notes)
    fields = ("score", "distance_with", "distance_without", "ceiling", "sets_with")
    columns = {name: np.full(k, np.nan) for name in fields}
    for name in fields:
        columns[name][accepted] = getattr(current, name)
    for g in set_aside:
        # Only g's score is wanted, and the Q fitted without g is that of the accepted GCPs.
        rows = np.append(accepted, g)
        try:
            q_g = Q if Q is not None else fundamental_from_matches(uv_left[accepted], uv_right[accepted])
        except DegenerateError:
            alone = opinion(rows)
        else:
            alone = invariant_opinion(uv_left[rows], uv_right[rows], world[rows], ids[rows], Q=q_g)
        for name in fields:
            columns[name][g] = getattr(alone, name)[-1]
    columns["sets_with"] = columns["sets_with"].astype(int)
    return columns, first.n_subsets, first.n_degenerate, tuple(notes)


def _residual_check(gcps: GroundControl, ids: np.ndarray, uv: np.ndarray, both: np.ndarray, Q,
                    excluded: np.ndarray, threshold: float) -> tuple[ResidualOpinion, str | None]:
    """The residual opinion with ``H`` (and ``Q``, when fitted to the GCPs)
    fitted without the GCPs ``excluded`` (a (K,) bool array over ``ids``;
    ``uv`` (K, 2, 2) as ``GroundControl.by_point`` gives it)."""
    note = None
    if Q is None:
        keep = both[~excluded[both]]
        Q, note = _residual_q(uv[keep, 0], uv[keep, 1])
    # by_point orders ids by first appearance; map each observation to that order.
    sorter = np.argsort(ids)
    point_index = sorter[np.searchsorted(ids, gcps.ids, sorter=sorter)]
    res = residual_opinion(
        Q, gcps.world_xyz, (gcps.image == "right").astype(int), gcps.uv, point_index, len(ids),
        threshold=threshold, fit=~excluded[point_index],
    )
    return res, note


def check_gcps(pair, Q=None, threshold: float = INVARIANT_THRESHOLD,
               residual_threshold: float = RESIDUAL_THRESHOLD,
               resection_threshold: float = RESECTION_THRESHOLD,
               height_threshold: float = HEIGHT_THRESHOLD) -> GcpCheck:
    """Check ground control from its observations alone (no matching): invariants, resection and residuals.

    Invariant opinion (000 sections 4.4, 5, eq. (34)): every six GCPs seen in
    both images give a six-point invariant from the images and one from the
    surveyed coordinates; a GCP whose image position or coordinates are
    wrong makes every set containing it disagree
    (:func:`~stereo.gcpcheck.invariant_opinion.invariant_opinion`).
    Resection opinion (the camera counterpart of 002 eq. (8)): each image's
    camera resected from the other GCPs predicts the GCP's image position,
    and the two such cameras its height
    (:func:`~stereo.gcpcheck.resection_opinion.resection_opinion`). Residual
    opinion (002 section 2.5): each GCP's reprojection residual under ``H``
    fitted to all observations, or, when they do not determine ``H`` and the
    resection opinion names blunders, to the others
    (:func:`~stereo.gcpcheck.residual_opinion.residual_opinion`).

    Parameters
    ----------
    pair : Pair or GroundControl
        A pair folder read by :func:`~stereo.io.pairfolder.read_pair`, or its
        ground control; observations in a third image are ignored.
    Q : (3, 3) array, optional
        ``Q`` of a run (:func:`read_run_fundamental`); by default ``Q`` is
        fitted to the GCPs, leaving out the GCP under test.
    threshold : float
        Invariant score above which a GCP is a blunder (> 1).
    residual_threshold : float
        Residual, as a multiple of the median residual, above which the
        residual opinion flags a GCP (> 1).
    resection_threshold, height_threshold : float
        Image score and height score above which the resection opinion
        flags a GCP (> 1).

    Returns
    -------
    GcpCheck

    Raises
    ------
    InputError
        A threshold not above 1, or ``pair`` of another type.
    NotEnoughMatchesError, DegenerateError
        No GCP can be checked: the invariants and the resection judge none
        (too few GCPs in both images and in each, GCPs that do not determine
        ``Q`` or a camera, or image noise that swamps the invariants) and the
        residuals cannot be computed (``Q`` or ``H`` undetermined); the
        message gives the reasons.
    """
    threshold = _check_threshold(threshold, "threshold")
    residual_threshold = _check_threshold(residual_threshold, "residual_threshold")
    resection_threshold = _check_threshold(resection_threshold, "resection_threshold")
    height_threshold = _check_threshold(height_threshold, "height_threshold")
    if isinstance(pair, Pair):
        gcps = pair.gcps
    elif isinstance(pair, GroundControl):
        gcps = pair
    else:
        raise InputError(f"pair: expected a Pair or GroundControl, got {type(pair).__name__}")
    if Q is not None:
        Q = as_matrix(Q, (3, 3), "Q")
    keep = np.isin(gcps.image, VIEWS)
    gcps = GroundControl(gcps.ids[keep], gcps.world_xyz[keep], gcps.image[keep], gcps.uv[keep])
    ids, world, uv = gcps.by_point(VIEWS)  # uv (K, 2, 2), NaN where unseen
    k = len(ids)
    seen = np.all(np.isfinite(uv), axis=2)  # (K, 2)
    both = np.flatnonzero(seen.all(axis=1))
    uv_left, uv_right = uv[both, 0], uv[both, 1]

    verdict = np.full(k, "unchecked", dtype=object)
    figures = {name: np.full(k, np.nan) for name in ("score", "distance_with", "distance_without", "ceiling")}
    sets_with = np.zeros(k, dtype=int)
    n_subsets = n_degenerate = 0
    notes: list[str] = []
    invariant_note = None
    try:
        columns, n_subsets, n_degenerate, inv_notes = _invariant_check(
            uv_left, uv_right, world[both], ids[both], Q, threshold
        )
    except (NotEnoughMatchesError, DegenerateError) as exc:
        invariant_note = str(exc)
    else:
        for name, column in figures.items():
            column[both] = columns[name]
        sets_with[both] = columns["sets_with"]
        notes.extend(inv_notes)
        score, ceiling = figures["score"], figures["ceiling"]
        blunder = both[score[both] > threshold]
        ok = both[(score[both] <= threshold) & (ceiling[both] > threshold)]
        verdict[blunder] = "blunder"
        verdict[ok] = "ok"
        blind = both[(score[both] <= threshold) & (ceiling[both] <= threshold)]
        if len(blind):
            notes.append(_blind_note(ids[blind], figures["distance_without"][blind], threshold))

    resection_note = None
    try:
        resection: ResectionOpinion | None = resection_opinion(
            uv, world, ids, threshold=resection_threshold, height_threshold=height_threshold, views=VIEWS
        )
    except (NotEnoughMatchesError, DegenerateError) as exc:
        resection, resection_note = None, str(exc)
    if resection is not None:
        notes.extend(resection.notes)
        verdict[(verdict == "unchecked") & resection.judged] = "ok"
        verdict[resection.flagged] = "blunder"
        resection_flag = resection.flagged
        columns_r = (resection.residual_px, resection.score, resection.height_error_m, resection.height_score,
                     resection.reason)
    else:
        resection_flag = np.zeros(k, dtype=bool)
        columns_r = (np.full((k, 2), np.nan), np.full((k, 2), np.nan), np.full(k, np.nan), np.full(k, np.nan),
                     np.full(k, "", dtype=str))

    residual_px = np.full(k, np.nan)
    residual_score = np.full(k, np.nan)
    residual_flag = np.zeros(k, dtype=bool)
    residual_note = None
    try:
        try:
            res, note = _residual_check(gcps, ids, uv, both, Q, np.zeros(k, dtype=bool), residual_threshold)
        except (NotEnoughMatchesError, DegenerateError):
            if not resection_flag.any():
                raise
            named = ", ".join(str(i) for i in ids[resection_flag])
            try:
                res, note = _residual_check(gcps, ids, uv, both, Q, resection_flag, residual_threshold)
            except (NotEnoughMatchesError, DegenerateError) as exc:
                raise type(exc)(f"{exc} (also with {named}, the resection opinion's blunders, left out)") from None
            notes.append(
                f"the GCPs do not determine H with {named} (a blunder by the resection opinion, not a lack of "
                f"relief), so the residuals are of H{'' if Q is not None else ' and Q'} fitted without "
                f"{'it' if resection_flag.sum() == 1 else 'them'}"
            )
        if note:
            notes.append(note)
    except (NotEnoughMatchesError, DegenerateError) as exc:
        residual_note = str(exc)
    else:
        residual_px, residual_score, residual_flag = res.residual_px, res.score, res.flagged

    if residual_note is not None and not np.any(verdict != "unchecked"):
        why = invariant_note or "no GCP can be judged (see the scores' ceiling: image noise swamps the invariants)"
        raise DegenerateError(
            f"ground control check: no GCP can be checked: invariants: {why}; resection: "
            f"{resection_note or 'no GCP judged'}; residuals: {residual_note}"
        )
    return GcpCheck(
        ids=ids,
        in_left=seen[:, 0],
        in_right=seen[:, 1],
        invariant_score=figures["score"],
        distance_with=figures["distance_with"],
        distance_without=figures["distance_without"],
        score_ceiling=figures["ceiling"],
        sets_with=sets_with,
        verdict=verdict.astype(str),
        resection_px=columns_r[0],
        resection_score=columns_r[1],
        height_error_m=columns_r[2],
        height_score=columns_r[3],
        resection_flag=resection_flag,
        resection_reason=np.asarray(columns_r[4]).astype(str),
        residual_px=residual_px,
        residual_score=residual_score,
        residual_flag=residual_flag,
        threshold=threshold,
        residual_threshold=residual_threshold,
        resection_threshold=resection_threshold,
        height_threshold=height_threshold,
        q_source="gcps" if Q is None else "run",
        n_subsets=n_subsets,
        n_degenerate=n_degenerate,
        invariant_note=invariant_note,
        residual_note=residual_note,
        resection_note=resection_note,
        notes=tuple(notes),
    )
