"""The resection opinion on ground control points: each image's camera from the GCPs alone, each GCP left out.

Owns the third opinion of ``stereo check-gcps``. Per image, a projective
camera is resected from the GCPs seen in it by the direct linear transform
(:func:`~stereo.geometry.resection.camera_from_gcps`: the camera counterpart
of 002 eq. (8), the equations ``C u = A``, ``C v = B`` of 002 section 2.5
with ``P`` in place of ``P_i H``; 11 unknowns from ``2 N`` equations), and
each GCP is judged by a camera fitted to the others (leave one out): a
blunder cannot bend the camera that judges it, so its whole error shows,
where least squares over all the points (the residual opinion) spreads it
over the others. Two figures per GCP:

- **image score**, per image: the leave-one-out residual (observed minus
  predicted position) over its predicted spread and a robust scale of the
  other GCPs' leave-one-out residuals. The spread: to first order the
  residual is the click noise plus the error of the camera fitted to the
  others, of covariance ``sigma^2 (I + h)`` with ``h = J_k (J^T J)^+ J_k^T``
  (``J`` the Jacobian of the others' projections in the 12 entries of
  ``P``, whose null direction is ``P``'s scale, and ``J_k`` that of the GCP);
  the residual is whitened by it, so a GCP far out, where the camera
  extrapolates, is not called a blunder for the camera's uncertainty there.
  ``sigma`` is :func:`~stereo.robust.robust_sigma` of the whitened u and v
  components of the other GCPs in both images (in pixels: the click noise is
  taken alike in the two), each judged by a camera that leaves out the GCP
  under test as well; so the score needs no noise model, and a blunder,
  whose leverage (a wrong elevation above all) bends every camera that
  includes it, does not raise the scale it is judged by.
- **height score**, for a GCP seen in both images: with its surveyed ``x,
  y``, the ``z`` whose projections through the two leave-one-out cameras best
  fit both its image positions (the reprojection error, weighted by the
  residuals' covariances, minimised by Gauss-Newton from the linear solution
  of the projection equations in ``z``: the two-ray reconstruction of 002
  section 2.4, "Computation of 3-D Points", with ``x, y`` given), against
  its surveyed ``z``, over the spread of that difference. Given ``x, y``,
  each image alone fixes ``z`` by the relief displacement, so both images
  measure it, not only their parallax (as they would if the whole point were
  triangulated): the height is the more precise, and a wrong ``z`` is named
  as such rather than as two image positions that disagree. The spread is
  that of the height the images give, with the covariances ``I + h`` where
  that height puts the point, not at the surveyed point (the survey is taken
  as exact, the images and cameras are what is uncertain). This matters
  for a wrong ``z``: its surveyed point lies outside the other GCPs' heights
  by the size of the blunder, where the cameras extrapolate and ``h`` grows
  without bound, so a spread taken there grows with the blunder and a large
  enough one scores less than a small one; the images see the point among
  the others, where the cameras are known as well as for any sound GCP, so
  the score grows with the blunder. (The image score keeps the spread at
  the surveyed point: that is where it predicts.)

A blunder still enters the cameras that judge the other GCPs and raises
their residuals, by more than its own where the cameras are weakly
determined; so, as in the invariant check, while some GCP's image score or
height score exceeds its threshold one is set aside (from both images: a
wrong world point is wrong in each): of those above a threshold, the one
without which the other GCPs agree best (the smallest scale). The height
score takes part because a wrong ``z`` may keep its image scores low (the
cameras extrapolate at its surveyed point) while it bends the cameras of
all the others. The others are judged again without it, and each GCP set
aside is judged by the cameras of those remaining.

:data:`RESECTION_THRESHOLD` and :data:`HEIGHT_THRESHOLD` are chosen by
``scripts/bench_gcp_blunders.py`` on synthetic pairs of ``stereo synth``
(several terrains and seeds, 12 GCPs with Gaussian click noise, many noise
seeds): above the largest score of the clean GCPs of nearly every clean set,
and below the scores of every ten-pixel image blunder and every wrong
elevation of a few tens of metres; where the two sides come close (the image
score) the threshold leans to the clean side, so that no such blunder is
missed. The script prints both sides and BENCHMARKS.md holds its figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo.errors import DegenerateError, NotEnoughMatchesError
from stereo.geometry.normalize import apply_transform, normalizing_transform, to_homogeneous
from stereo.geometry.resection import _dlt_rows, camera_from_gcps
from stereo.robust import robust_sigma

# A GCP is a blunder when an image score exceeds this (chosen by scripts/bench_gcp_blunders.py) ...
RESECTION_THRESHOLD = 7.0
# ... or its height score exceeds this (the same script).
HEIGHT_THRESHOLD = 7.0

# An image is judged when it sees at least this many GCPs: each is then
# judged by a camera fitted to at least 7 (14 equations for 11 unknowns).
# GCPs are set aside only while as many remain.
MIN_RESECTION_GCPS = 8

# Gauss-Newton steps of the height (from the linear solution in z, which is
# near the height the images give whatever the surveyed z, so a few suffice).
HEIGHT_STEPS = 5


@dataclass(frozen=True, eq=False)
class ResectionOpinion:
    """Per-GCP figures of the resection opinion, in the order of the points given.

    Attributes
    ----------
    residual_px : (K, 2) array
        Length of the leave-one-out residual in the left and right image,
        pixels; NaN where the GCP is unseen or the image not judged.
    score : (K, 2) array
        The image scores (see the module docstring).
    sigma_px : (2,) array
        Robust scale of the whitened residuals of the GCPs kept in each image,
        pixels per coordinate; NaN for an image not judged.
    height_error_m : (K,) array
        Surveyed ``z`` minus the height the two images give it with the
        leave-one-out cameras; NaN unless seen and judged in both images.
    height_score : (K,) array
        ``|height_error_m|`` over its spread.
    flagged : (K,) bool array
        An image score above ``threshold`` or the height score above
        ``height_threshold``.
    reason : (K,) str array
        What the opinion sees in a flagged GCP ("" elsewhere).
    set_aside : (K, 2) bool array
        Judged by the camera of the GCPs remaining after the worst were set aside.
    threshold, height_threshold : float
    notes : tuple of str
        Why an image, or a GCP in it, could not be judged.
    """

    residual_px: np.ndarray
    score: np.ndarray
    sigma_px: np.ndarray
    height_error_m: np.ndarray
    height_score: np.ndarray
    flagged: np.ndarray
    reason: np.ndarray
    set_aside: np.ndarray
    threshold: float
    height_threshold: float
    notes: tuple[str, ...]

    @property
    def judged(self) -> np.ndarray:
        """(K,) bool: some image score or the height score was given."""
        return np.any(np.isfinite(self.score), axis=1) | np.isfinite(self.height_score)


@dataclass(frozen=True)
class _Judge:
    """The camera that judges one GCP in one image (normalised frames) and the figures it gives."""

    P: np.ndarray  # (3, 4), normalised world to normalised image
    inverse: np.ndarray  # (12, 12), the pseudo-inverse of J^T J of P's points: P's covariance over sigma^2
    cov: np.ndarray  # (2, 2), covariance of the residual over sigma^2: I + h, at the surveyed point
    residual: np.ndarray  # (2,), normalised image units
    white: np.ndarray  # (2,), residual whitened by cov

    def at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The projection ``(2,)`` of the normalised point ``x`` (3,), its Jacobian in ``z`` ``(2,)`` and
        the covariance over sigma^2 ``(2, 2)`` of an observation of it minus the projection: ``I + h``."""
        pred, J_p, J_z = _predict(self.P, to_homogeneous(x[None]))
        return pred[0], J_z[0], np.eye(2) + J_p[0] @ self.inverse @ J_p[0].T


def _predict(P: np.ndarray, Xh: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projections ``(N, 2)`` of ``Xh`` (N, 4) through ``P``, their Jacobians in
    ``P``'s 12 entries ``(N, 2, 12)`` and in ``z`` ``(N, 2)``."""
    x = Xh @ P.T  # (N, 3)
    w = x[:, 2:]
    uv = x[:, :2] / w
    J_p = _dlt_rows(Xh, uv) / w[:, :, None]  # the DLT rows at the projections, over w
    J_z = (P[:2, 2][None, :] - uv * P[2, 2]) / w
    return uv, J_p, J_z


def _camera(Xn: np.ndarray, un: np.ndarray, fit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The camera of the points ``fit`` and the pseudo-inverse of ``J^T J`` (12, 12) in its 11 free directions."""
    P = camera_from_gcps(Xn[fit], un[fit])
    _, J_fit, _ = _predict(P, to_homogeneous(Xn[fit]))
    # From the singular vectors of J itself (not the eigenvectors of J^T J, which round off to negative
    # eigenvalues when a camera bent by a blunder is poorly conditioned): the smallest is P's scale
    # (J_fit P = 0); the camera's covariance lives in the other 11.
    _, s, vt = np.linalg.svd(J_fit.reshape(-1, 12), full_matrices=False)
    if not s[10] > 1e-12 * s[0]:
        raise DegenerateError("the GCPs do not determine the camera's covariance")
    return P, (vt[:11].T / s[:11] ** 2) @ vt[:11]


def _judge(Xn: np.ndarray, un: np.ndarray, fit, k: int, cache: dict) -> _Judge:
    """Judge point ``k`` by the camera of the points ``fit`` (indices into ``Xn``, ``un``);
    ``cache`` keeps the cameras by their points."""
    key = tuple(sorted(int(i) for i in fit))
    if key not in cache:
        cache[key] = _camera(Xn, un, np.array(key))
    P, inverse = cache[key]
    pred, J_k, _ = _predict(P, to_homogeneous(Xn[k : k + 1]))
    cov = np.eye(2) + J_k[0] @ inverse @ J_k[0].T
    residual = un[k] - pred[0]
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(residual))):
        raise DegenerateError("the camera of the other GCPs does not project this one")
    white = np.linalg.solve(np.linalg.cholesky(cov), residual)
    return _Judge(P, inverse, cov, residual, white)


def _loo(Xn: np.ndarray, un: np.ndarray, rows, cache: dict) -> dict:
    """The judge of each of ``rows`` by the camera of the other ``rows``; rows whose others do not
    determine a camera are left out."""
    judges = {}
    for k in rows:
        try:
            judges[k] = _judge(Xn, un, [j for j in rows if j != k], k, cache)
        except DegenerateError:
            continue
    return judges


def _images_opinion(Xn: np.ndarray, un: dict, px: dict, threshold: float, height_threshold: float):
    """Judges, scores and scales of the GCPs of the images ``un`` (view ->
    normalised (K, 2) array, NaN where unseen; ``px`` view -> normalised units
    per pixel), setting GCPs aside while some image score is above
    ``threshold`` or some height score above ``height_threshold``.

    A GCP's scale is :func:`~stereo.robust.robust_sigma` of the whitened
    leave-one-out residuals, in pixels, of the other GCPs in both images, with
    the GCP left out of their cameras too: a blunder, given the leverage of a
    wrong elevation over the cameras that include it, would otherwise raise
    the scale it is judged by. Both images are pooled (the click noise, in
    pixels, is taken alike in the two): an image's redundancy alone (two
    equations a GCP, 11 unknowns) leaves a median-based scale too loose.

    While some GCP scores above a threshold (an image score or the height
    score: a wrong elevation may leave its image scores low, the cameras
    extrapolating at its surveyed point, yet it bends the cameras of all the
    others), the one of those whose
    absence leaves the others' residuals the smallest scale is set aside from
    both images (a wrong world point is wrong in each, and the cameras that
    include a blunder misjudge the others, those that share its leverage,
    such as the few highest, by as much as the blunder itself or more).

    Returns ``(judges, score, sigma, set_aside)``: ``judges[view][k]``,
    ``score[(k, view)]``, ``sigma[k]`` (pixels) and ``set_aside[view]``.
    """
    accepted = {v: [int(k) for k in np.flatnonzero(np.all(np.isfinite(u), axis=1))] for v, u in un.items()}
    set_aside: dict = {v: [] for v in un}
    caches: dict = {v: {} for v in un}

    def whitened(v, rows):
        return [j.white / px[v] for j in _loo(Xn, un[v], rows, caches[v]).values()]

    while True:
        judges = {v: _loo(Xn, un[v], accepted[v], caches[v]) for v in un}
        score, sigma = {}, {}
        for k in sorted(set().union(*judges.values())):
            others = [w for v in un for w in whitened(v, [i for i in accepted[v] if i != k])]
            if len(others) < 2:
                continue
            sigma[k] = robust_sigma(np.concatenate(others))
            for v in un:
                if k in judges[v]:
                    score[(k, v)] = float(np.linalg.norm(judges[v][k].white) / px[v] / sigma[k])
        if not score:
            raise DegenerateError("the GCPs do not determine a camera without one or two of them")
        # Of the GCPs above a threshold, the one without which the others agree best (the smallest
        # scale): a blunder drags the cameras of the others, so their residuals may exceed its own.
        above = {k for (k, _), value in score.items() if value > threshold}
        above |= {k for k, (z, sd, _) in _heights(Xn, un, px, judges, sigma).items()
                  if abs(Xn[k, 2] - z) / sd > height_threshold}
        above = sorted(above, key=sigma.get)
        if above:
            k = above[0]
            holding = [v for v in un if k in accepted[v]]
            if all(len(accepted[v]) - 1 >= MIN_RESECTION_GCPS for v in holding):
                # Out of both images: a wrong world point is wrong in each.
                for v in holding:
                    accepted[v].remove(k)
                    set_aside[v].append(k)
                continue
        break
    kept = robust_sigma(np.concatenate([w for v in un for w in whitened(v, accepted[v])]))
    for v in un:
        for g in set_aside[v]:
            judges[v][g] = _judge(Xn, un[v], accepted[v], g, caches[v])
            score[(g, v)] = float(np.linalg.norm(judges[v][g].white) / px[v] / kept)
            sigma.setdefault(g, kept)
    return judges, score, sigma, set_aside


def _height(Xn: np.ndarray, un: np.ndarray, judges, sigmas) -> tuple[float, float, float]:
    """The normalised ``z`` that best fits both images with ``x, y`` fixed, its
    standard deviation, and the whitened residual left (4 equations, 1
    unknown: its norm over the scale, the larger of its norms with the
    covariances at the height found and at the surveyed point).

    It starts from the ``z`` that solves the four projection equations
    linearly (``u (p3 . X) = p1 . X``, ``v (p3 . X) = p2 . X`` of each image:
    linear in ``z`` given ``x, y``), not from the surveyed ``z``: that may be
    any distance off, even beyond a camera, where the projections are far
    from linear in ``z``. Each Gauss-Newton step weights the residuals by
    their covariance ``I + h`` at the current height, and the standard
    deviation is taken at the height found: the spread of a height the images
    give is that of the cameras where the images put the point, not where
    the survey does. A wrong ``z`` far outside the other GCPs' heights has the
    cameras extrapolate at the surveyed point, not at the point the images
    see, so its spread stays that of a sound GCP there, and the larger the
    blunder the larger its score.
    """
    x = Xn.copy()
    base = np.array([x[0], x[1], 0.0, 1.0])
    a = np.array([u[i] * j.P[2, 2] - j.P[i, 2] for j, u in zip(judges, un) for i in range(2)])
    b = np.array([j.P[i] @ base - u[i] * (j.P[2] @ base) for j, u in zip(judges, un) for i in range(2)])
    if a @ a > 0:
        x[2] = (a @ b) / (a @ a)

    def normal_equations(x):
        normal, rhs, left = 0.0, 0.0, 0.0
        for j, s, u in zip(judges, sigmas, un):
            pred, J_z, cov = j.at(x)
            W = np.linalg.inv(cov) / s**2
            r = u - pred
            normal += J_z @ W @ J_z
            rhs += J_z @ W @ r
            left += r @ W @ r
        return normal, rhs, left

    for _ in range(HEIGHT_STEPS):
        normal, rhs, _ = normal_equations(x)
        x[2] += rhs / normal
    normal, _, left = normal_equations(x)
    # What is left is judged by the cameras at the surveyed point too, and the larger taken: a wrong
    # image position may put the height found far outside the others' heights, where the cameras
    # extrapolate and would whiten away the disagreement it leaves.
    at_survey = sum(r @ np.linalg.solve(j.cov * s**2, r)
                    for j, s, u in zip(judges, sigmas, un) for r in [u - j.at(x)[0]])
    return float(x[2]), float(normal**-0.5), float(np.sqrt(max(left, at_survey)))


def _heights(Xn: np.ndarray, un: dict, px: dict, judges: dict, sigma: dict) -> dict:
    """``k -> (z, sd, left)`` of :func:`_height` for each GCP judged in both images (``un``, ``px``,
    ``judges``: view -> as in :func:`_images_opinion`; ``sigma``: ``k`` -> pixels)."""
    if len(un) != 2:
        return {}
    v0, v1 = sorted(un)
    heights = {}
    for k in sorted(set(judges[v0]) & set(judges[v1]) & set(sigma)):
        z, sd, left = _height(Xn[k], (un[v0][k], un[v1][k]), (judges[v0][k], judges[v1][k]),
                              (sigma[k] * px[v0], sigma[k] * px[v1]))
        if np.isfinite(z) and np.isfinite(sd) and sd > 0:
            heights[k] = (z, sd, left)
    return heights


def resection_opinion(uv, world_xyz, ids, threshold: float = RESECTION_THRESHOLD,
                      height_threshold: float = HEIGHT_THRESHOLD,
                      views: tuple[str, str] = ("left", "right")) -> ResectionOpinion:
    """Judge each GCP by the cameras resected from the other GCPs (see the module docstring).

    Parameters
    ----------
    uv : (K, 2, 2) array
        Each GCP's ``(u, v)`` in the left and right image, NaN where unseen.
    world_xyz : (K, 3) array
        Surveyed coordinates (UTM-sized values are normalised).
    ids : (K,) array of str
        For the reasons and notes.
    threshold : float
        Image score above which a GCP is flagged.
    height_threshold : float
        Height score above which a GCP is flagged.
    views : the two image names, for the messages.

    Returns
    -------
    ResectionOpinion

    Raises
    ------
    NotEnoughMatchesError
        Neither image sees :data:`MIN_RESECTION_GCPS` GCPs.
    DegenerateError
        No image's GCPs determine a camera.
    """
    uv = np.asarray(uv, dtype=float)
    world = np.asarray(world_xyz, dtype=float)
    k_all = len(world)
    seen = np.all(np.isfinite(uv), axis=2)  # (K, 2)
    Tw = normalizing_transform(world)
    Xn = apply_transform(Tw, world)
    residual_px = np.full((k_all, 2), np.nan)
    score = np.full((k_all, 2), np.nan)
    sigma_px = np.full(2, np.nan)
    set_aside = np.zeros((k_all, 2), dtype=bool)
    un: dict = {}
    px: dict = {}
    notes: list[str] = []
    failures: list[str] = []
    for v, name in enumerate(views):
        rows = np.flatnonzero(seen[:, v])
        if len(rows) < MIN_RESECTION_GCPS:
            failures.append(f"the {name} image sees {len(rows)} GCPs, {MIN_RESECTION_GCPS} are needed "
                            "(each judged by a camera of 7 others)")
            continue
        try:
            camera_from_gcps(world[rows], uv[rows, v])
        except DegenerateError as exc:
            failures.append(f"the {name} image: {exc}")
            continue
        Tn = normalizing_transform(uv[rows, v])
        un[v] = np.full((k_all, 2), np.nan)
        un[v][rows] = apply_transform(Tn, uv[rows, v])
        px[v] = Tn[0, 0]
    if not un:
        error = NotEnoughMatchesError if all("GCPs, " in f for f in failures) else DegenerateError
        raise error("resection check: " + "; ".join(failures))
    notes.extend(f"resection: {f}; that image is not judged" for f in failures)
    judges, scores, sigma, aside = _images_opinion(Xn, un, px, threshold, height_threshold)
    for v in un:
        set_aside[aside[v], v] = True
        for k, j in judges[v].items():
            residual_px[k, v] = np.linalg.norm(j.residual) / px[v]
            score[k, v] = scores[(k, v)]
        kept = [j.white for k, j in judges[v].items() if k not in aside[v]]
        sigma_px[v] = robust_sigma(np.concatenate(kept)) / px[v]
        blind = [g for g in np.flatnonzero(seen[:, v]) if g not in judges[v]]
        if blind:
            notes.append(f"{', '.join(str(ids[g]) for g in blind)}: not judged in the {views[v]} image (without "
                         f"{'it' if len(blind) == 1 else 'them'} the other GCPs do not determine its camera)")

    height_error = np.full(k_all, np.nan)
    height_score = np.full(k_all, np.nan)
    height_left = np.full(k_all, np.nan)
    for k, (z, sd, left) in _heights(Xn, un, px, judges, sigma).items():
        height_error[k] = (Xn[k, 2] - z) / Tw[0, 0]
        height_score[k] = abs(Xn[k, 2] - z) / sd
        height_left[k] = left

    flagged = np.any(score > threshold, axis=1) | (height_score > height_threshold)
    reason = np.full(k_all, "", dtype=object)
    for k in np.flatnonzero(flagged):
        reason[k] = _reason(k, views, residual_px, score, height_error, height_score, height_left,
                            threshold, height_threshold)
    return ResectionOpinion(
        residual_px=residual_px,
        score=score,
        sigma_px=sigma_px,
        height_error_m=height_error,
        height_score=height_score,
        flagged=flagged,
        reason=reason.astype(str),
        set_aside=set_aside,
        threshold=float(threshold),
        height_threshold=float(height_threshold),
        notes=tuple(notes),
    )


def _reason(k, views, residual_px, score, height_error, height_score, height_left, threshold, height_threshold):
    """What the resection opinion sees in flagged GCP ``k``: a wrong ``z`` when
    the height explains both images (what is left after fitting ``z`` is
    within the threshold), else the image positions that disagree."""
    parts = []
    if height_score[k] > height_threshold:
        if height_left[k] <= threshold:
            return (f"its z looks wrong: {height_error[k]:+.1f} m from the height that both images give it "
                    f"with the cameras of the other GCPs (height score {height_score[k]:.1f} > "
                    f"{height_threshold:g}; with that height both images agree)")
        parts.append(f"its z is {height_error[k]:+.1f} m from the height the images give it "
                     f"(height score {height_score[k]:.1f})")
    images = [
        f"in the {views[v]} image it is {residual_px[k, v]:.1f} px from where the camera of the other GCPs "
        f"puts it (score {score[k, v]:.1f} > {threshold:g})"
        for v in range(2)
        if score[k, v] > threshold
    ]
    return "; ".join(images + parts)
