"""The invariant opinion on ground control points: six-point invariants of images against world (000 sections 4.4, 5).

Owns the comparison, for six-point subsets of the GCPs seen in both images,
of the six-point invariant of 000 section 5 computed from the images (the
points reconstructed up to a collineation from ``Q``, 000 Theorem 4.10 and
the four steps of section 4.4) with the one computed from the surveyed world
coordinates, by the distance of 000 eq. (34); and the per-GCP score that
localises a disagreement.

The invariant singles out two of the six points (the unit point and the
point whose coordinates it is), and its noise depends on which; each set is
therefore taken in its six cyclic orders, every point in every role once,
and judged by the median distance over the orders whose frame is not
degenerate.

Without a ``Q`` from elsewhere (a run's dense matches) ``Q`` comes from the
GCPs themselves, and a blundered GCP would bend it and with it the whole
reconstruction. So each GCP is judged with a ``Q`` fitted without it (leave
one out): a blunder is then triangulated with a ``Q`` it did not shape, and
the sets without it are clean. A GCP's score is the median distance of the
sets containing it over the median distance of the sets without it (both
with the ``Q`` that judges it): about 1 for a clean GCP (below 1 when another
GCP is a blunder, since most of the sets without the clean one contain the
blunder) and many times more for a GCP whose image position or world
coordinates are wrong, which makes every set containing it disagree. The
score is a ratio of medians, so it needs no noise model: the eq. (34)
distance of clean sets depends on the noise, the relief of the GCPs and the
parallax, by orders of magnitude between the precisely clicked Pleiades GCPs
and ``sample_pairs/quick`` (noisy clicks on a small parallax), and only sets
of the same GCPs under the same ``Q`` are compared. The distance saturates (unrelated invariants
are :data:`SATURATED_DISTANCE` apart), so where the clean sets already
disagree by much the score cannot rise far whatever the error: the
``ceiling`` of each GCP says how far it can.

:data:`INVARIANT_THRESHOLD` is chosen on the sample pairs and the Pleiades
pair with Gaussian noise added to the GCP images over many seeds: it sits
above the largest clean score in nearly every seed, and an error of ten
pixels along the epipolar line scores around it (far above it on the
precisely clicked Pleiades GCPs); ``tests/gcpcheck/test_check.py`` checks
both sides on the sample pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from stereo.errors import DegenerateError, NotEnoughMatchesError
from stereo.geometry.fundamental import fundamental_from_matches
from stereo.geometry.invariants import (
    NOISY_POINT_TOL,
    invariant_distance,
    points_from_two_views,
    six_point_invariants,
)

# A GCP is a blunder when its score (see the module docstring) exceeds this.
INVARIANT_THRESHOLD = 5.0

# The median eq. (34) distance of unrelated invariants (random directions of
# R^4: 0.77) bounds what a gross error makes of a set (sets with an error of
# hundreds of pixels come close to it on the sample pairs). A
# GCP whose sets without it already disagree by ``d`` cannot score much more
# than this over ``d``: see InvariantOpinion.ceiling.
SATURATED_DISTANCE = 0.77

# At least this many GCPs seen in both images: each must be left out of some
# six-point set (6 others) for its sets to be compared with sets without it.
MIN_GCPS = 7

# Q from the GCPs: fundamental_from_matches needs 8 points, and leaving one out 9.
MIN_FOR_Q = 8

# All C(n, 6) subsets up to this many (924 for 12 GCPs, 38760 for 20), else a
# seeded random sample of this many distinct ones (each GCP is then in about
# 6 / n of them, 1500 for 20 GCPs). A check of 20 or 30 GCPs then takes
# seconds (each GCP left out of Q in turn, six orders per set), twice that
# when a blunder is set aside and the others scored again.
MAX_SUBSETS = 5000
SUBSET_SEED = 0

# A GCP is scored only when at least this many non-degenerate subsets contain
# it and as many do not (degenerate ones, four points nearly coplanar in the
# frame of the five, give NaN invariants and are skipped).
MIN_SETS = 5


@dataclass(frozen=True, eq=False)
class InvariantOpinion:
    """Per-GCP figures of the invariant comparison, in the order of the points given.

    Attributes
    ----------
    score : (K,) array
        Median eq. (34) distance of the sets containing the GCP over that of
        the sets without it; NaN where too few non-degenerate sets exist.
    distance_with : (K,) array
        Median eq. (34) distance of the sets containing the GCP.
    distance_without : (K,) array
        Median eq. (34) distance of the sets without it.
    sets_with : (K,) int array
        Non-degenerate sets containing the GCP that entered its score.
    ceiling : (K,) array
        :data:`SATURATED_DISTANCE` over ``distance_without``: about the
        largest score any error of the GCP could give. Where image noise
        already makes the sets disagree (little relief for the parallax and
        the noise) it is small, and a threshold above it cannot be reached.
    left_out : (K,) bool array
        Whether the ``Q`` that judged the GCP was fitted without it.
    n_subsets : int
        Six-point subsets compared (before removing degenerate ones).
    n_degenerate : int
        Subsets degenerate in the world in all six orders (near-coplanar
        frames), skipped.
    notes : tuple of str
        Why some GCP was judged with a ``Q`` that includes it.
    """

    score: np.ndarray
    distance_with: np.ndarray
    distance_without: np.ndarray
    sets_with: np.ndarray
    ceiling: np.ndarray
    left_out: np.ndarray
    n_subsets: int
    n_degenerate: int
    notes: tuple[str, ...]


def six_point_subsets(n: int, max_subsets: int = MAX_SUBSETS, seed: int = SUBSET_SEED) -> np.ndarray:
    """All six-point subsets of ``n`` points, or a seeded random sample of ``max_subsets`` distinct ones.

    Returns
    -------
    subsets : (S, 6) int array
        Sorted rows, in lexicographic order.
    """
    if n < 6:
        return np.zeros((0, 6), dtype=int)
    if math.comb(n, 6) <= max_subsets:
        return np.array(list(combinations(range(n), 6)), dtype=int)
    rng = np.random.default_rng(seed)
    chosen = np.zeros((0, 6), dtype=int)
    while len(chosen) < max_subsets:
        draw = np.sort(np.argsort(rng.random((max_subsets, n)), axis=1)[:, :6], axis=1)
        chosen = np.unique(np.vstack([chosen, draw]), axis=0)
    keep = np.sort(rng.choice(len(chosen), max_subsets, replace=False))
    return chosen[keep]


def _judging_fundamentals(uv_left: np.ndarray, uv_right: np.ndarray, ids) -> tuple[list, tuple[str, ...]]:
    """For each GCP the ``Q`` to judge it with: fitted without it, else with all.

    Returns a list of ``(Q or None, left_out)`` and notes on the fallbacks.
    Raises when not even all the GCPs determine a ``Q``.
    """
    k = len(uv_left)
    notes: list[str] = []
    q_all, all_error = None, None
    try:
        q_all = fundamental_from_matches(uv_left, uv_right)
    except (DegenerateError, NotEnoughMatchesError) as exc:
        all_error = exc
    if k - 1 < MIN_FOR_Q:
        if q_all is None:
            raise all_error
        notes.append(
            f"with {k} GCPs in both images Q cannot be fitted without one of them ({MIN_FOR_Q} are needed), "
            "so each GCP is judged with a Q it helped fit; a blunder bends that Q and is harder to single out"
        )
        return [(q_all, False)] * k, tuple(notes)
    judged = []
    undetermined = []
    for g in range(k):
        keep = np.arange(k) != g
        try:
            judged.append((fundamental_from_matches(uv_left[keep], uv_right[keep]), True))
        except (DegenerateError, NotEnoughMatchesError):
            undetermined.append(str(ids[g]))
            judged.append((q_all, False))
    if undetermined:
        if q_all is None and len(undetermined) == k:
            raise all_error
        tail = "judged with the Q of all GCPs" if q_all is not None else "not judged (nor do all of them determine Q)"
        notes.append(
            f"without {', '.join(undetermined)} the other GCPs do not determine Q (nearly coplanar for their "
            f"noise), so {'it is' if len(undetermined) == 1 else 'they are'} {tail}"
        )
    return judged, tuple(notes)


def _medians(values: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row medians of ``values`` (K, S) over ``mask`` and finite entries, and their counts; NaN when empty."""
    use = mask & np.isfinite(values)
    counts = use.sum(axis=1)
    out = np.full(len(values), np.nan)
    rows = counts > 0
    out[rows] = np.nanmedian(np.where(use[rows], values[rows], np.nan), axis=1)
    return out, counts


def _rotated_invariants(X, subsets: np.ndarray) -> np.ndarray:
    """Invariants of each subset in its six cyclic orders, ``(6, S, 4)``, NaN where degenerate.

    The invariant of 000 section 5 singles out a sixth point and a unit point
    among the six; its noise depends on which, so every point takes every
    role once and the set is judged by all six.
    """
    order = (np.arange(6)[:, None] + np.arange(6)[None, :]) % 6  # (6 rotations, 6 positions)
    rotated = subsets[:, order].transpose(1, 0, 2).reshape(-1, 6)
    v = six_point_invariants(X, rotated, NOISY_POINT_TOL, on_degenerate="nan")
    return v.reshape(6, len(subsets), 4)


def _set_distances(v_image: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """Median over the non-degenerate orders of the eq. (34) distance, ``(S,)``; NaN when none is."""
    d = invariant_distance(v_image, v_world)  # (6, S), NaN where either is degenerate
    valid = np.isfinite(d)
    out = np.full(d.shape[1], np.nan)
    some = valid.any(axis=0)
    out[some] = np.nanmedian(np.where(valid[:, some], d[:, some], np.nan), axis=0)
    return out


def invariant_opinion(uv_left, uv_right, world_xyz, ids, Q=None, subsets=None) -> InvariantOpinion:
    """Score each GCP seen in both images by the six-point invariants of the sets containing it.

    For every subset of six GCPs (:func:`six_point_subsets`), the invariant of
    000 section 5 (:func:`~stereo.geometry.invariants.six_point_invariants`)
    of the points reconstructed from the two images by
    :func:`~stereo.geometry.invariants.points_from_two_views` (000 section
    4.4, steps 1-4) is compared with that of the world points by the distance
    of 000 eq. (34). World points enter as Euclidean ``(x, y, z)``, which
    ``six_point_invariants`` normalises by a similarity (a collineation, so the
    invariants are unchanged, and UTM values keep their digits). Each set is
    taken in its six cyclic orders; orders whose frame is degenerate (four of
    the first five points nearly coplanar, with
    :data:`~stereo.geometry.invariants.NOISY_POINT_TOL` in the isotropic
    position of all the GCPs) in the images or in the world are skipped, and
    the set's distance is the median over the others. See the module
    docstring for the score.

    Parameters
    ----------
    uv_left, uv_right : (K, 2) arrays
        The GCPs in the two images, ``K >= 7``.
    world_xyz : (K, 3) array
    ids : (K,) array of str
        For the notes.
    Q : (3, 3) array, optional
        A fundamental matrix from elsewhere (a run's matches), ``u_right^T Q
        u_left = 0``; it then judges every GCP. By default each GCP is judged
        with ``Q`` fitted to the other GCPs (``fundamental_from_matches``, 8 or more
        points), or to all of them where the others do not determine one.
    subsets : (S, 6) int array, optional
        By default :func:`six_point_subsets` of ``K``.

    Returns
    -------
    InvariantOpinion

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 7 GCPs, or fewer than 8 without ``Q``.
    DegenerateError
        The GCPs do not determine ``Q``, or all lie in one plane.
    """
    uv_left = np.asarray(uv_left, dtype=float)
    uv_right = np.asarray(uv_right, dtype=float)
    k = len(uv_left)
    if k < MIN_GCPS:
        raise NotEnoughMatchesError(
            f"invariant check: at least {MIN_GCPS} GCPs seen in both images are needed (each must be left out of "
            f"some set of six), got {k}"
        )
    if Q is None and k < MIN_FOR_Q:
        raise NotEnoughMatchesError(
            f"invariant check: Q from the ground control needs at least {MIN_FOR_Q} GCPs seen in both images, "
            f"got {k}; give the Q of a run (--out)"
        )
    S = six_point_subsets(k) if subsets is None else np.asarray(subsets)
    v_world = _rotated_invariants(world_xyz, S)
    if Q is not None:
        judged, notes = [(np.asarray(Q, dtype=float), False)] * k, ()
    else:
        judged, notes = _judging_fundamentals(uv_left, uv_right, ids)
    # One row of set distances per distinct Q object (one Q from a run, or one per
    # GCP left out, the GCPs that cannot be left out sharing the Q of all).
    rows: dict[int, np.ndarray] = {}
    D = np.full((k, len(S)), np.nan)
    for g, (q, _) in enumerate(judged):
        if q is None:
            continue
        key = id(q)
        if key not in rows:
            v_image = _rotated_invariants(points_from_two_views(q, uv_left, uv_right), S)
            rows[key] = _set_distances(v_image, v_world)
        D[g] = rows[key]
    member = np.zeros((len(S), k), dtype=bool)
    member[np.arange(len(S))[:, None], S] = True
    d_with, n_with = _medians(D, member.T)
    d_without, n_without = _medians(D, ~member.T)
    score = np.full(k, np.nan)
    ceiling = np.full(k, np.nan)
    enough = (n_with >= MIN_SETS) & (n_without >= MIN_SETS) & (d_without > 0)
    score[enough] = d_with[enough] / d_without[enough]
    ceiling[enough] = SATURATED_DISTANCE / d_without[enough]
    return InvariantOpinion(
        score=score,
        distance_with=d_with,
        distance_without=d_without,
        sets_with=n_with,
        ceiling=ceiling,
        left_out=np.array([left for _, left in judged], dtype=bool),
        n_subsets=len(S),
        n_degenerate=int(np.count_nonzero(np.all(np.isnan(v_world[..., 0]), axis=0))),
        notes=notes,
    )
