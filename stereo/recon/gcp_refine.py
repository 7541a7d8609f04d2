"""Ground control observations made consistent with the dense matches.

A GCP seen in both images is clicked twice, each time with a few tenths of a
pixel of error; their difference, the GCP's parallax, then carries the error
of both, and through ``H`` it becomes an error of the model's height. The
dense matches measure the parallax at every point of the surface far better
(a few hundredths of a pixel). So the pair of observations is replaced by the
pair ``(u, m(u))`` on the matched surface nearest to both clicks, ``m`` the
match field fitted locally by an affine map: the clicks' error then moves the
GCP along the surface, not off it. The position error is also halved, being
averaged over the two images.

How far a pair moves is weighted by how much each source is to be trusted:
the clicks' noise is estimated from their distances to each other's epipolar
lines (a click pair off by ``s`` px per coordinate lies ``s sqrt(2)`` px from
its line on average), the match field's from the residual of the local affine
fit, which also flags GCPs at a discontinuity (a building's edge) where the
field cannot be trusted. Accurate clicks (real data measured to a few
hundredths of a pixel) then barely move, and a GCP whose weight would be
small (:data:`MIN_FIELD_WEIGHT`) keeps its clicks.

A pair moved onto the field is then known far better on the matched surface
than along it, and says so: :func:`refine_observations` returns it as a
tie (:class:`~stereo.recon.orientation.SurfaceTies`), whose weight is the
ratio of the two errors, ``s_c / s_f`` (:func:`tie_weight`), for the
orientation's bundle adjustment.

With three images (002 section 4, :func:`refine_gcp_observations`) a GCP
may be clicked in any two or all three. Each GCP is refined once, by the
first pair of images (in the order given, left-right first) in which it is
clicked in both; a click in a further image ``k`` is then moved towards
where the dense matching of the pair's first image with ``k`` takes the
refined position, weighted the same way. With two images this is
:func:`refine_observations`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from stereo.geometry.residuals import epipolar_distance
from stereo.match.threeway import field_at
from stereo.recon.orientation import SurfaceTies

# The local affine match field is fitted to the matches within about this
# radius (px) of a GCP, however dense the grid: a fixed number of neighbours
# would shrink the fit with the grid step until it no longer spans a nearby
# building edge. At least MIN_NEIGHBOURS matches, none farther than
# MAX_RADIUS_PX, for the fit to count as local.
FIT_RADIUS_PX = 5.5
MIN_NEIGHBOURS = 12
MAX_NEIGHBOURS = 400
MAX_RADIUS_PX = 12.0

# A pair of clicks that would move farther than this many times the clicks'
# noise (per coordinate, times sqrt 2 for the pair) keeps its clicks: the
# matched surface there is not the one clicked (a wall's top against the
# street at its foot, an occlusion), and moving a sound GCP onto it costs the
# orientation metres of height at low base-to-height ratios (a corpus scene
# of scripts/bench_corpus.py, u305, tilted by one such GCP; the figures are
# in the commit that made this rule and in BENCHMARKS.md's corpus table).
MAX_MOVE_SIGMAS = 4.0

# The match field is never trusted to better than this (px).
FIELD_FLOOR_PX = 0.05

# A GCP whose weight would fall below this (its local fit's residual more
# than three times the clicks' noise) keeps its clicks: the affine field
# there spans a step, and its value at the GCP can be off by far more than
# the residual says. On urban three GCPs stand by buildings, with small
# weights: moving even that little onto the field costs them height, and the
# DEM's NMAD is lower when they keep their clicks. On hills the smallest
# weight is not far above this, and a higher threshold would cost it accuracy.
# Chosen on scripts/bench_run.py's pairs; its figures are in BENCHMARKS.md.
MIN_FIELD_WEIGHT = 0.1

# A tie's weight, s_c / s_f, is never more than this: the field's error at
# the GCP is more than its local fit's residual says once that residual is
# at its floor. Of 4, 10 and 30 on scripts/bench_corpus.py's scenes, 4 lost
# some of the gain and 30 gave the same DEMs as 10 (figures in BENCHMARKS.md).
MAX_TIE_WEIGHT = 10.0


def neighbour_count(tree: cKDTree, points: np.ndarray) -> int:
    """Number of matches within about ``FIT_RADIUS_PX`` of a point, from the
    matches' median spacing (the grid step where the field is dense)."""
    sample = points[:: max(1, len(points) // 2000)]
    spacing = float(np.median(tree.query(sample, k=2)[0][:, 1]))
    k = int(np.ceil(np.pi * FIT_RADIUS_PX**2 / max(spacing, 1e-6) ** 2))
    return int(np.clip(k, MIN_NEIGHBOURS, MAX_NEIGHBOURS))


def refine_pairs(uv_left: np.ndarray, uv_right: np.ndarray, match1: np.ndarray, match2: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observation pairs ``(G, 2)``, ``(G, 2)`` moved onto the match field,
    whether each could be, the RMS residual (px) of each local fit and its
    derivative ``J`` (G, 2, 2).

    For each GCP clicked at ``uv_left`` and ``uv_right``, fit ``m(x) = m0 +
    J (x - uv_left)`` to the dense matches ``match1 -> match2`` within about
    ``FIT_RADIUS_PX`` and
    take the ``x`` minimising ``|x - uv_left|^2 + |m(x) - uv_right|^2``, i.e.
    ``(I + J^T J) d = J^T (uv_right - m0)``, ``x = uv_left + d``. A GCP with
    too few matches close by keeps its clicks.
    """
    if len(uv_left) == 0 or len(match1) < MIN_NEIGHBOURS:
        return (uv_left.copy(), uv_right.copy(), np.zeros(len(uv_left), bool), np.full(len(uv_left), np.inf),
                np.zeros((len(uv_left), 2, 2)))
    tree = cKDTree(match1)
    k = min(neighbour_count(tree, match1), len(match1))
    dist, idx = tree.query(uv_left, k=k)
    ok = dist[:, -1] <= MAX_RADIUS_PX
    a = match1[idx] - uv_left[:, None, :]  # (G, k, 2)
    design = np.concatenate([np.ones(a.shape[:2] + (1,)), a], axis=2)  # (G, k, 3)
    target = match2[idx]  # (G, k, 2)
    normal = np.einsum("gki,gkj->gij", design, design) + 1e-9 * np.eye(3)
    coef = np.linalg.solve(normal, np.einsum("gki,gkj->gij", design, target))  # (G, 3, 2)
    fit_rms = np.sqrt(np.mean(np.sum((np.einsum("gki,gij->gkj", design, coef) - target) ** 2, axis=2), axis=1))
    m0 = coef[:, 0, :]
    J = np.transpose(coef[:, 1:, :], (0, 2, 1))  # (G, 2, 2): d m / d x
    lhs = np.eye(2) + np.einsum("gki,gkj->gij", J, J)
    rhs = np.einsum("gki,gk->gi", J, uv_right - m0)
    d = np.linalg.solve(lhs, rhs[..., None])[..., 0]
    left = uv_left + d
    right = m0 + np.einsum("gij,gj->gi", J, d)
    return np.where(ok[:, None], left, uv_left), np.where(ok[:, None], right, uv_right), ok, fit_rms, J


def click_noise(Q: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> float:
    """The clicks' noise (px per coordinate) of GCPs clicked at ``uv_a`` and
    ``uv_b`` (G, 2), from their distances to each other's epipolar lines
    under ``Q`` (``u_b^T Q u_a = 0``): a click pair off by ``s`` px per
    coordinate lies ``s sqrt(2)`` px from its line on average (RMS)."""
    return float(np.sqrt(np.mean(epipolar_distance(Q, uv_a, uv_b) ** 2) / 2.0))


def field_weight(click_sigma: float, fit_rms: np.ndarray, usable: np.ndarray, move_px: np.ndarray | None = None
                 ) -> np.ndarray:
    """How far (0 to 1) each pair of clicks moves onto the match field:
    ``s_c^2 / (s_c^2 + s_f^2)`` with ``s_c`` the clicks' noise and ``s_f`` the
    field's (``fit_rms``, at least :data:`FIELD_FLOOR_PX`); 0 where the field
    is not ``usable``, the weight is under :data:`MIN_FIELD_WEIGHT`, or the
    move onto the field (``move_px``, the larger of the two images') exceeds
    :data:`MAX_MOVE_SIGMAS` times what the clicks' noise explains."""
    field_sigma = np.maximum(fit_rms, FIELD_FLOOR_PX)
    w = click_sigma**2 / (click_sigma**2 + field_sigma**2)
    if move_px is not None:
        usable = usable & (move_px <= MAX_MOVE_SIGMAS * np.sqrt(2.0 * click_sigma**2 + field_sigma**2))
    return np.where(usable & (w >= MIN_FIELD_WEIGHT), w, 0.0)


def tie_weight(weight: np.ndarray) -> np.ndarray:
    """How many times better a pair moved onto the field by ``weight`` (of
    :func:`field_weight`, ``s_c^2 / (s_c^2 + s_f^2)``) is known on the
    matched surface than along it: ``s_c / s_f = sqrt(w / (1 - w))``, at most
    :data:`MAX_TIE_WEIGHT`."""
    w = np.asarray(weight, dtype=float)
    with np.errstate(divide="ignore"):
        ratio = np.sqrt(w / np.maximum(1.0 - w, 0.0))
    return np.minimum(ratio, MAX_TIE_WEIGHT)


def _move(a: np.ndarray, b: np.ndarray, new_a: np.ndarray, new_b: np.ndarray) -> np.ndarray:
    """The larger of the two moves (px) of each pair onto the field."""
    return np.maximum(np.linalg.norm(new_a - a, axis=1), np.linalg.norm(new_b - b, axis=1))


def refine_observations(ids: np.ndarray, view: np.ndarray, uv: np.ndarray, match1: np.ndarray,
                        match2: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, SurfaceTies]:
    """GCP observations (``view`` 0 = left, 1 = right) with the pairs of the
    GCPs seen in both images moved towards the match field by the weight
    of :func:`field_weight`, ``s_c`` the clicks' noise (from their
    epipolar distances under ``Q``) and ``s_f`` the field's (its local fit
    residual); returns the new ``uv``, the weight of each observation, and
    the pairs that moved far enough onto the field to be known better on it
    than along it (:func:`tie_weight` over 1) as ties, indices into ``uv``."""
    left = np.flatnonzero(view == 0)
    right = np.flatnonzero(view == 1)
    _, li, ri = np.intersect1d(ids[left], ids[right], assume_unique=True, return_indices=True)
    li, ri = left[li], right[ri]
    weight = np.zeros(len(uv))
    if len(li) == 0:
        return uv.copy(), weight, SurfaceTies.none()
    new_l, new_r, ok, fit_rms, J = refine_pairs(uv[li], uv[ri], match1, match2)
    click_sigma = click_noise(Q, uv[li], uv[ri])
    w = field_weight(click_sigma, fit_rms, ok, _move(uv[li], uv[ri], new_l, new_r))
    out = uv.copy()
    out[li] = uv[li] + w[:, None] * (new_l - uv[li])
    out[ri] = uv[ri] + w[:, None] * (new_r - uv[ri])
    weight[li] = weight[ri] = w
    tie = tie_weight(w)
    tied = tie > 1.0
    return out, weight, SurfaceTies(li[tied], ri[tied], J[tied], tie[tied])


def refine_gcp_observations(ids: np.ndarray, view: np.ndarray, uv: np.ndarray, fields, step: int
                            ) -> tuple[np.ndarray, SurfaceTies]:
    """GCP observations ``uv`` (M, 2) moved towards the match fields, and the
    pairs of them tied to the fields (:func:`refine_observations`; the
    refining pairs', not the further views').

    Parameters
    ----------
    ids : (M,) array
        GCP id of each observation.
    view : (M,) int array
        Index of the image each observation is in.
    uv : (M, 2) array
    fields : sequence of ``((a, b), uv_a, uv_b, Q)``
        The dense matches ``uv_a <-> uv_b`` ((N, 2) each, ``uv_a`` on the
        matching grid of image ``a``) of views ``a`` and ``b`` with their
        ``Q`` (``u_b^T Q u_a = 0``), in order of preference.
    step : int
        The matching grid's step (px).

    Returns
    -------
    (M, 2) array, SurfaceTies
    """
    out = np.array(uv, dtype=float, copy=True)
    refined: dict = {}  # GCP id -> the pair of views (a, b) that refined it
    ties = []
    for (a, b), uv_a, uv_b, Q in fields:
        both = [g for g in np.intersect1d(ids[view == a], ids[view == b]).tolist() if g not in refined]
        sel = np.isin(view, (a, b)) & np.isin(ids, both)
        if not sel.any():
            continue
        moved, _, tied = refine_observations(ids[sel], np.where(view[sel] == a, 0, 1), uv[sel], uv_a, uv_b, Q)
        out[sel] = moved
        index = np.flatnonzero(sel)
        ties.append(SurfaceTies(index[tied.first], index[tied.second], tied.jacobian, tied.weight))
        refined.update(dict.fromkeys(both, (a, b)))
    by_pair = {pair: (uv_a, uv_b, Q) for pair, uv_a, uv_b, Q in fields}
    # Clicks in a further view k, grouped by (a, k): a the first view of the refining pair.
    further: dict = {}
    for i, (gid, k) in enumerate(zip(ids.tolist(), view.tolist())):
        if gid in refined and k not in refined[gid] and (refined[gid][0], k) in by_pair:
            further.setdefault((refined[gid][0], k), []).append(i)
    for (a, k), rows in further.items():
        rows_k = np.array(rows)
        rows_a = np.array([np.flatnonzero((view == a) & (ids == ids[i]))[0] for i in rows])
        uv_a, uv_k, Q = by_pair[(a, k)]
        target = field_at(uv_a, uv_k, step, out[rows_a])
        _, _, ok, fit_rms, _ = refine_pairs(out[rows_a], uv[rows_k], uv_a, uv_k)
        click = click_noise(Q, uv[rows_a], uv[rows_k])
        finite = np.all(np.isfinite(target), axis=1)
        move = np.where(finite, np.linalg.norm(np.nan_to_num(target) - uv[rows_k], axis=1), np.inf)
        w = field_weight(click, fit_rms, ok & finite, move)
        out[rows_k] = uv[rows_k] + w[:, None] * (np.nan_to_num(target) - uv[rows_k])
    return out, SurfaceTies.joined(ties)
