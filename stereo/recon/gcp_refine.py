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
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from stereo.geometry.residuals import epipolar_distance

# The local affine match field is fitted to the matches within about this
# radius (px) of a GCP, however dense the grid: a fixed number of neighbours
# would shrink the fit with the grid step until it no longer spans a nearby
# building edge. At least MIN_NEIGHBOURS matches, none farther than
# MAX_RADIUS_PX, for the fit to count as local.
FIT_RADIUS_PX = 5.5
MIN_NEIGHBOURS = 12
MAX_NEIGHBOURS = 400
MAX_RADIUS_PX = 12.0

# The match field is never trusted to better than this (px).
FIELD_FLOOR_PX = 0.05

# A GCP whose weight would fall below this (its local fit's residual more
# than three times the clicks' noise) keeps its clicks: the affine field
# there spans a step, and its value at the GCP can be off by far more than
# the residual says. On urban, where three GCPs stand by buildings (weights
# 0.04-0.09), moving even that little onto the field cost them 0.1-0.5 m of
# height (G05: 0.06 m from its clicks, 0.54 m refined, 11.7 m on the field);
# the height NMAD is 0.465 m with the small weights, 0.449 m without them
# (seed 1: 0.501 and 0.478 m). On hills the smallest weight is 0.28, and a
# threshold of 0.3 would cost it 0.158 -> 0.173 m.
MIN_FIELD_WEIGHT = 0.1


def neighbour_count(tree: cKDTree, points: np.ndarray) -> int:
    """Number of matches within about ``FIT_RADIUS_PX`` of a point, from the
    matches' median spacing (the grid step where the field is dense)."""
    sample = points[:: max(1, len(points) // 2000)]
    spacing = float(np.median(tree.query(sample, k=2)[0][:, 1]))
    k = int(np.ceil(np.pi * FIT_RADIUS_PX**2 / max(spacing, 1e-6) ** 2))
    return int(np.clip(k, MIN_NEIGHBOURS, MAX_NEIGHBOURS))


def refine_pairs(uv_left: np.ndarray, uv_right: np.ndarray, match1: np.ndarray, match2: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Observation pairs ``(G, 2)``, ``(G, 2)`` moved onto the match field,
    whether each could be, and the RMS residual (px) of each local fit.

    For each GCP clicked at ``uv_left`` and ``uv_right``, fit ``m(x) = m0 +
    J (x - uv_left)`` to the dense matches ``match1 -> match2`` within about
    ``FIT_RADIUS_PX`` and
    take the ``x`` minimising ``|x - uv_left|^2 + |m(x) - uv_right|^2``, i.e.
    ``(I + J^T J) d = J^T (uv_right - m0)``, ``x = uv_left + d``. A GCP with
    too few matches close by keeps its clicks.
    """
    if len(uv_left) == 0 or len(match1) < MIN_NEIGHBOURS:
        return uv_left.copy(), uv_right.copy(), np.zeros(len(uv_left), bool), np.full(len(uv_left), np.inf)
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
    return np.where(ok[:, None], left, uv_left), np.where(ok[:, None], right, uv_right), ok, fit_rms


def field_weight(click_sigma: float, fit_rms: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """How far (0 to 1) each pair of clicks moves onto the match field:
    ``s_c^2 / (s_c^2 + s_f^2)`` with ``s_c`` the clicks' noise and ``s_f`` the
    field's (``fit_rms``, at least :data:`FIELD_FLOOR_PX`); 0 where the field
    is not ``usable`` or the weight is under :data:`MIN_FIELD_WEIGHT`."""
    field_sigma = np.maximum(fit_rms, FIELD_FLOOR_PX)
    w = click_sigma**2 / (click_sigma**2 + field_sigma**2)
    return np.where(usable & (w >= MIN_FIELD_WEIGHT), w, 0.0)


def refine_observations(ids: np.ndarray, view: np.ndarray, uv: np.ndarray, match1: np.ndarray,
                        match2: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """GCP observations (``view`` 0 = left, 1 = right) with the pairs of the
    GCPs seen in both images moved towards the match field by the weight
    of :func:`field_weight`, ``s_c`` the clicks' noise (from their
    epipolar distances under ``Q``) and ``s_f`` the field's (its local fit
    residual); returns the new ``uv`` and the weight of each observation."""
    left = np.flatnonzero(view == 0)
    right = np.flatnonzero(view == 1)
    _, li, ri = np.intersect1d(ids[left], ids[right], assume_unique=True, return_indices=True)
    li, ri = left[li], right[ri]
    weight = np.zeros(len(uv))
    if len(li) == 0:
        return uv.copy(), weight
    new_l, new_r, ok, fit_rms = refine_pairs(uv[li], uv[ri], match1, match2)
    click_sigma = float(np.sqrt(np.mean(epipolar_distance(Q, uv[li], uv[ri]) ** 2) / 2.0))
    w = field_weight(click_sigma, fit_rms, ok)[:, None]
    out = uv.copy()
    out[li] = uv[li] + w * (new_l - uv[li])
    out[ri] = uv[ri] + w * (new_r - uv[ri])
    weight[li] = weight[ri] = w[:, 0]
    return out, weight
