"""The fundamental ("essential") matrix ``Q`` of 002 section 2.2 and 000 sections 2-3.

``Q`` maps the first image to the second: ``u2^T Q u1 = 0`` for every match
and ``Q u1`` is the epipolar line of ``u1`` in the second image. This module
owns its estimation from matches (linear 8-point, 7-point, robust, and the
affine ``Q`` of cameras far from the ground) and its epipoles. Every
estimator works on points normalised in each image and returns ``Q`` in
pixel coordinates with unit Frobenius norm, its entry of largest magnitude
positive.
"""

from __future__ import annotations

import cv2
import numpy as np

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.checks import as_matrix, as_point_pairs
from stereo.geometry.homography import RANK_TOL, require_not_collinear
from stereo.geometry.normalize import normalize_points, to_homogeneous
from stereo.geometry.residuals import epipolar_distance

# fundamental_from_matches: if the second-best solution of the normalised system
# fits less than this factor worse than the best (ratio of its two smallest
# singular values), the data do not single out one Q. Measured on the test
# scenes with 0.5 px noise: planar, 1.0-1.2 for 200 or more points (1.0-1.6 for
# 50, up to ~3 for 20 or fewer, which the guard then misses); relief 1 % of the
# extent, 2.7-6.6 for 20 or more points; relief 30 %, above 50.
CONDITION_MIN_RATIO = 1.5

# fundamental_from_matches_robust skips 7-point samples whose smaller principal spread is
# below this fraction of the larger in either image (nearly collinear).
SAMPLE_COLLINEAR_RATIO = 1e-2

# fundamental_from_matches_robust scores a hypothesis on a first block of this many points
# (in random order) and abandons it when that block's mean cost exceeds the
# best's by this many standard deviations of the block mean (at most
# t^2 / (2 sqrt(block))): for large N most hypotheses are then rejected at a
# fraction of the cost, and a better one is lost with probability about 3e-5
# at most (normal approximation of the block mean).
BAILOUT_BLOCK = 4096
BAILOUT_SIGMAS = 4.0

# Final re-fits of fundamental_from_matches_robust (linear fit on the inliers, new mask).
ROBUST_REFITS = 3


def _canonical(Q: np.ndarray) -> np.ndarray:
    """Unit Frobenius norm, entry of largest magnitude positive."""
    Q = Q / np.linalg.norm(Q)
    return Q * np.sign(Q.flat[np.argmax(np.abs(Q))])


def epipolar_matrix(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """The ``(N, 9)`` matrix of 000 eq. (2): ``A q = 0`` with ``q`` row-major ``Q``.

    Row ``i`` is 000 eq. (4), ``(u u', v u', u', u v', v v', v', u, v, 1)``:
    the equation ``u'^T Q u = 0`` of 002 eq. (9). The paper prints eq. (4)
    with eight entries, dropping the ``v'`` between ``v v'`` and ``u``.
    """
    u, v = x1[:, 0], x1[:, 1]
    up, vp = x2[:, 0], x2[:, 1]
    return np.column_stack([u * up, v * up, up, u * vp, v * vp, vp, u, v, np.ones(len(x1))])


def _denormalize(Qn: np.ndarray, T1: np.ndarray, T2: np.ndarray) -> np.ndarray:
    """``Q = T2^T Qn T1`` for ``x2n^T Qn x1n = 0``, ``xin = Ti xi``."""
    return T2.T @ Qn @ T1


def _rank2(Q: np.ndarray) -> np.ndarray:
    """Closest rank-2 matrix in Frobenius norm (002 section 2.2)."""
    U, s, Vt = np.linalg.svd(Q)
    return (U * np.array([s[0], s[1], 0.0])) @ Vt


def _linear_normalized(x1n: np.ndarray, x2n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank-2 ``Qn`` from normalised points and the singular values of the system."""
    # The full V for exactly 8 points, whose null vector is its ninth row.
    _, s, vt = np.linalg.svd(epipolar_matrix(x1n, x2n), full_matrices=len(x1n) < 9)
    return _rank2(vt[-1].reshape(3, 3)), s


def fundamental_from_matches(uv1, uv2, equal_singular_values: bool = False) -> np.ndarray:
    """``Q`` from ``N >= 8`` matches by the normalised 8-point algorithm (002 eq. (9), 000 eqs. (2)-(4)).

    The least-squares ``min ||A q||``, ``||q|| = 1`` of 000 section 2.1 on
    points normalised in each image, rank 2 enforced by zeroing the smallest
    singular value (002 section 2.2), normalisation undone.

    Parameters
    ----------
    uv1, uv2 : (N, 2) array_like
        Matched points, ``u2^T Q u1 = 0``.
    equal_singular_values : bool
        Replace the two non-zero singular values of the pixel-frame ``Q`` by
        their mean (002 section 2.2). Right only when the image coordinates are
        calibrated (identity internal parameters), which is not the general
        projective camera of the papers; off by default.

    Returns
    -------
    Q : (3, 3) array
        Rank 2, unit Frobenius norm, entry of largest magnitude positive.

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 8 correspondences.
    InputError
        Shapes differ, or NaN/inf coordinates.
    DegenerateError
        Coincident or collinear points, or a system that does not determine
        ``Q``: rank below 8 (for instance all points on one plane in space), or
        its two smallest singular values within a factor
        ``CONDITION_MIN_RATIO``.
    """
    a, b = as_point_pairs(uv1, uv2, 8)
    x1n, T1 = normalize_points(a)
    x2n, T2 = normalize_points(b)
    require_not_collinear(x1n, "uv1")
    require_not_collinear(x2n, "uv2")
    Qn, s = _linear_normalized(x1n, x2n)
    if s[7] <= RANK_TOL * s[0]:
        raise DegenerateError(
            f"Q: the {len(a)} correspondences do not determine the fundamental matrix (the system has rank "
            "below 8); the points may lie on one plane in space, where a homography relates the images, "
            "or the cameras share a centre"
        )
    if len(s) > 8 and s[7] < CONDITION_MIN_RATIO * s[8]:
        raise DegenerateError(
            f"Q: the {len(a)} correspondences do not single out a fundamental matrix (the two smallest "
            f"singular values of the normalised system are within a factor {s[7] / s[8]:.3g}); the points "
            "are nearly on one plane in space, or the noise swamps the parallax"
        )
    Q = _denormalize(Qn, T1, T2)
    if equal_singular_values:
        U, sq, Vt = np.linalg.svd(Q)
        m = (sq[0] + sq[1]) / 2.0
        Q = (U * np.array([m, m, 0.0])) @ Vt
    return _canonical(Q)



def fundamental_from_matches_near(uv1, uv2, Q0, weight: float) -> np.ndarray:
    """``Q`` from ``N >= 8`` matches, kept near ``Q0`` where they leave it free.

    The normalised 8-point system of :func:`fundamental_from_matches` (002
    eq. (9)) with a pull towards ``Q0``: ``q`` minimises ``|A q|^2 / N +
    lambda |q - q0|^2`` (``q0`` is ``Q0`` in the same normalised frames, of
    unit norm), ``q = lambda (A^T A / N + lambda I)^-1 q0``, with ``lambda``
    ``weight`` times the system's smallest eigenvalue (the matches' own
    algebraic noise); rank 2 is then enforced. Along the directions the
    matches determine (eigenvalues far above ``lambda``) ``q`` follows them
    as the plain fit does; along those they leave free (a scene nearly one
    plane, a short parallax range, where the plain fit's epipole goes where
    the noise puts it) it stays at ``Q0``'s.

    Parameters
    ----------
    uv1, uv2 : (N, 2) array_like
        Matched points, ``u2^T Q u1 = 0``.
    Q0 : (3, 3) array_like
        The fundamental matrix to stay near.
    weight : float
        ``lambda`` in units of the smallest eigenvalue, > 0.

    Returns
    -------
    Q : (3, 3) array
        Rank 2, unit Frobenius norm, entry of largest magnitude positive.
    """
    a, b = as_point_pairs(uv1, uv2, 8)
    Q0 = as_matrix(Q0, (3, 3), "Q0")
    if not weight > 0:
        raise InputError(f"weight: expected a number > 0, got {weight!r}")
    x1n, T1 = normalize_points(a)
    x2n, T2 = normalize_points(b)
    A = epipolar_matrix(x1n, x2n)
    normal = A.T @ A / len(A)
    q0 = (np.linalg.inv(T2).T @ Q0 @ np.linalg.inv(T1)).ravel()
    q0 /= np.linalg.norm(q0)
    lam = weight * max(np.linalg.eigvalsh(normal)[0], np.finfo(float).tiny)
    q = np.linalg.solve(normal + lam * np.eye(9), lam * q0)
    return _canonical(_denormalize(_rank2(q.reshape(3, 3)), T1, T2))


def fundamental_affine_from_matches(uv1, uv2) -> np.ndarray:
    """The affine ``Q`` (parallel epipolar lines in both images) from ``N >= 4``
    matches: the Gold Standard algorithm of Hartley and Zisserman,
    *Multiple View Geometry* (2nd ed.), algorithm 14.1.

    ``Q = [[0, 0, a], [0, 0, b], [c, d, e]]``, so that ``u2^T Q u1 = a u' +
    b v' + c u + d v + e``: the matches are points ``(u', v', u, v)`` of a
    hyperplane in 4-D, whose normal ``(a, b, c, d)`` is the direction of least
    spread of the centred points (their smallest singular vector), ``e``
    putting the centroid on it. It minimises the sum of squared distances of
    the matches to their lines over both images; the points are scaled by one
    common factor for the SVD, which leaves that minimum unchanged.

    It needs half the matches of the projective ``Q`` and holds where the
    epipoles lie far outside the images (satellite and high aerial views):
    from four or five tie points alone it gives lines right to a few px
    whenever the parallax off their affine fit exceeds their error.

    Parameters
    ----------
    uv1, uv2 : (N, 2) array_like
        Matched points, ``u2^T Q u1 = 0``.

    Returns
    -------
    Q : (3, 3) array
        Rank 2 (epipoles at infinity), unit Frobenius norm, entry of largest
        magnitude positive.

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 4 correspondences.
    InputError
        Shapes differ, or NaN/inf coordinates.
    DegenerateError
        Coincident points, or matches related by an affine map with no
        parallax off it, where any direction of the lines fits alike (the
        two smallest singular values of the centred points within a factor
        ``CONDITION_MIN_RATIO``).
    """
    a, b = as_point_pairs(uv1, uv2, 4)
    X = np.column_stack([b, a])  # (N, 4): (u', v', u, v)
    centroid = X.mean(axis=0)
    spread = np.sqrt(np.mean(np.sum((X - centroid) ** 2, axis=1)))
    if not spread > 1e-12 * max(1.0, float(np.abs(centroid).max())):
        raise DegenerateError("Q: the matches coincide; an affine Q needs 4 or more spread matches")
    _, s, vt = np.linalg.svd((X - centroid) / spread)
    if s[2] <= RANK_TOL * s[0] or s[2] < CONDITION_MIN_RATIO * s[3]:
        raise DegenerateError(
            f"Q: the {len(a)} matches do not single out the direction of affine epipolar lines (no parallax "
            "off an affine map between the images stands out of their noise)"
        )
    normal = vt[3]
    Q = np.zeros((3, 3))
    Q[:2, 2] = normal[:2]
    Q[2, :2] = normal[2:]
    Q[2, 2] = -normal @ centroid
    return _canonical(Q)

# A root of the cubic with |imag| at most this fraction of its modulus (or of 1)
# is real; the imaginary part of a real double root is about sqrt(eps) ~ 1e-8.
REAL_ROOT_TOL = 1e-7

# The cubic's leading coefficient, relative to the largest, below which the
# pencil member F1 - F2 (the root at infinity) is itself a solution.
INFINITE_ROOT_TOL = 1e-12


def rank_deficient_members(F1: np.ndarray, F2: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The members of ``F2 + l (F1 - F2)`` with zero determinant: ``(real, complex)``.

    ``det(F2 + l D) = c0 + c1 l + c2 l^2 + c3 l^3`` (000 section 3, the cubic in
    ``mu`` of eq. (5)) with ``c0 = det F2``, ``c3 = det D`` exact and ``c1``,
    ``c2`` from the values at ``l = +-1``. A vanishing ``c3`` means a root at
    infinity, the real member ``D``. Complex roots come as a conjugate pair,
    returned as two complex matrices.
    """
    D = F1 - F2
    c0, c3 = np.linalg.det(F2), np.linalg.det(D)
    p_plus, p_minus = np.linalg.det(F2 + D), np.linalg.det(F2 - D)
    c2 = (p_plus + p_minus) / 2.0 - c0
    c1 = (p_plus - p_minus) / 2.0 - c3
    coeffs = np.array([c3, c2, c1, c0])
    scale = np.abs(coeffs).max()
    if scale == 0.0:
        raise DegenerateError("the pencil of matrices is singular throughout; the matches do not determine Q")
    coeffs = coeffs / scale
    real, cplx = [], []
    if abs(coeffs[0]) <= INFINITE_ROOT_TOL:
        real.append(D)
        coeffs = coeffs[1:]
    for r in np.roots(coeffs):
        if abs(r.imag) <= REAL_ROOT_TOL * max(1.0, abs(r)):
            real.append(F2 + r.real * D)
        else:
            cplx.append(F2 + r * D)
    return real, cplx


def _cubic_roots(F1: np.ndarray, F2: np.ndarray) -> list[np.ndarray]:
    """Real rank-deficient members of the pencil (000 eq. (5)); none when the
    pencil is singular throughout (a degenerate sample)."""
    try:
        real, _ = rank_deficient_members(F1, F2)
    except DegenerateError:
        return []
    return real


def _seven_point_normalized(x1n: np.ndarray, x2n: np.ndarray) -> list[np.ndarray]:
    """Real ``Qn`` through 7 normalised matches; empty if the sample is degenerate."""
    _, s, vt = np.linalg.svd(epipolar_matrix(x1n, x2n), full_matrices=True)
    if s[6] <= RANK_TOL * s[0]:
        return []
    return _cubic_roots(vt[-2].reshape(3, 3), vt[-1].reshape(3, 3))


def fundamental_from_matches_7pt(uv1, uv2) -> list[np.ndarray]:
    """All real ``Q`` of rank 2 through exactly 7 matches (000 section 3, eq. (5)).

    The 7x9 system of 000 eq. (2) has a two-dimensional null space spanned by
    ``F1``, ``F2``; writing ``Q = l F1 + (1 - l) F2`` (the paper's
    ``q_ij = a_ij mu + b_ij``, without its ``q_11 = 1`` normalisation that fails
    when ``q_11 = 0``), ``det Q = 0`` is a cubic in ``l`` whose real roots,
    including one at infinity, give the solutions. Normalised coordinates.

    Parameters
    ----------
    uv1, uv2 : (7, 2) array_like

    Returns
    -------
    list of (3, 3) array
        One or three matrices, each of unit Frobenius norm, entry of largest
        magnitude positive.

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 7 correspondences.
    InputError
        More than 7, shapes differ, or NaN/inf coordinates.
    DegenerateError
        Coincident or collinear points, or a system of rank below 7.
    """
    a, b = as_point_pairs(uv1, uv2, 7)
    if len(a) != 7:
        raise InputError(
            f"uv1, uv2: the 7-point solver takes exactly 7 correspondences, got {len(a)}; "
            "use fundamental_from_matches or fundamental_from_matches_robust for more"
        )
    x1n, T1 = normalize_points(a)
    x2n, T2 = normalize_points(b)
    require_not_collinear(x1n, "uv1")
    require_not_collinear(x2n, "uv2")
    members = _seven_point_normalized(x1n, x2n)
    if not members:
        raise DegenerateError(
            "Q: the 7 correspondences do not determine a one-parameter family of fundamental matrices "
            "(the system has rank below 7); points may be coplanar in space or nearly coincident"
        )
    return [_canonical(_denormalize(Qn, T1, T2)) for Qn in members]


class _EpipolarScorer:
    """Squared symmetric epipolar distances of many hypotheses over fixed matches.

    The square of :func:`~stereo.geometry.residuals.epipolar_distance`, for
    points held once as ``(3, N)`` homogeneous rows, with work buffers
    allocated once: fresh ``(N,)`` temporaries on every hypothesis cost more
    than the arithmetic for large ``N``. The points should be in random order,
    so that any leading block of them is a random sample (for
    :meth:`msac`'s bail-out).
    """

    def __init__(self, uv1: np.ndarray, uv2: np.ndarray):
        n = len(uv1)
        self.n = n
        self.h1 = np.ascontiguousarray(to_homogeneous(uv1).T)  # (3, N)
        self.h2 = np.ascontiguousarray(to_homogeneous(uv2).T)  # (3, N)
        self.l2 = np.empty((3, n))
        self.l1 = np.empty((3, n))
        self.d2 = np.empty(n)
        self.inv2 = np.empty(n)
        self.tmp = np.empty(n)

    def _fill(self, Q: np.ndarray, lo: int, hi: int) -> None:
        """Squared distances of points ``lo:hi`` into ``self.d2[lo:hi]``."""
        sl = slice(lo, hi)
        h1, h2, l2, l1 = self.h1[:, sl], self.h2[:, sl], self.l2[:, sl], self.l1[:, sl]
        d2, inv2, tmp = self.d2[sl], self.inv2[sl], self.tmp[sl]
        np.matmul(Q, h1, out=l2)  # lines Q u1 in the second image
        np.matmul(Q.T, h2, out=l1)  # lines Q^T u2 in the first image
        np.multiply(l2[0], h2[0], out=d2)
        d2 += np.multiply(l2[1], h2[1], out=tmp)
        d2 += np.multiply(l2[2], h2[2], out=tmp)
        d2 *= d2  # (u2^T Q u1)^2
        with np.errstate(divide="ignore", invalid="ignore"):
            np.multiply(l2[0], l2[0], out=inv2)
            inv2 += np.multiply(l2[1], l2[1], out=tmp)
            np.divide(0.5, inv2, out=inv2)
            np.multiply(l1[0], l1[0], out=tmp)
            tmp += np.multiply(l1[1], l1[1], out=l2[0])
            np.divide(0.5, tmp, out=tmp)
            inv2 += tmp
            d2 *= inv2

    def sq_distance(self, Q: np.ndarray) -> np.ndarray:
        """``(N,)`` squared distances (a buffer overwritten by the next call); NaN
        for a point at an epipole, where its epipolar line is undefined."""
        self._fill(Q, 0, self.n)
        return self.d2

    def msac(self, Q: np.ndarray, t2: float, best: float = np.inf) -> float:
        """MSAC cost ``sum min(d^2, t2)`` (a NaN distance costs ``t2``), or
        ``inf`` once it is clearly above ``best``.

        The bail-out: the mean cost over the first ``BAILOUT_BLOCK`` points is
        an unbiased estimate of the mean over all, with standard deviation at
        most ``t2 / (2 sqrt(block))``; a hypothesis whose estimate exceeds
        ``best / N`` by ``BAILOUT_SIGMAS`` of those is abandoned unscored.
        """
        m = min(self.n, BAILOUT_BLOCK)
        self._fill(Q, 0, m)
        head = float(np.fmin(self.d2[:m], t2, out=self.tmp[:m]).sum())
        if m == self.n:
            return head
        if head / m > best / self.n + BAILOUT_SIGMAS * t2 / (2.0 * np.sqrt(m)):
            return np.inf
        self._fill(Q, m, self.n)
        return head + float(np.fmin(self.d2[m:], t2, out=self.tmp[m:]).sum())


def _required_iterations(inlier_ratio: float, confidence: float, sample: int, cap: int) -> int:
    """Draws for ``confidence`` that one sample was all inliers."""
    good = inlier_ratio**sample
    if good >= 1.0:
        return 1
    if good <= 0.0:
        return cap
    return int(min(cap, np.ceil(np.log1p(-confidence) / np.log1p(-good))))


def _lo_msac_inliers(a: np.ndarray, b: np.ndarray, threshold_px: float, confidence: float, max_iters: int,
                     seed: int) -> np.ndarray:
    """Inliers (N,) of the best ``Q`` of LO-MSAC over 7-point samples (all
    False when none has 8): see :func:`fundamental_from_matches_robust`."""
    n = len(a)
    x1n, T1 = normalize_points(a)
    x2n, T2 = normalize_points(b)
    rng = np.random.default_rng(seed)
    # Random order, so that the scorer's bail-out block is a random sample.
    order = rng.permutation(n)
    x1n, x2n = x1n[order], x2n[order]
    scorer = _EpipolarScorer(a[order], b[order])
    t2 = float(threshold_px) ** 2

    def local_optimum(Q: np.ndarray, cost: float) -> tuple[float, np.ndarray]:
        """Cost and inliers after linear re-fits on the inliers while the MSAC cost falls."""
        mask = scorer.sq_distance(Q) <= t2
        for _ in range(ROBUST_REFITS):
            if np.count_nonzero(mask) < 8:
                break
            Qn, s = _linear_normalized(x1n[mask], x2n[mask])
            if s[7] <= RANK_TOL * s[0]:
                break
            refit = _denormalize(Qn, T1, T2)
            refit /= np.linalg.norm(refit)
            refit_cost = scorer.msac(refit, t2)
            if refit_cost >= cost:
                break
            cost, mask = refit_cost, scorer.sq_distance(refit) <= t2
        return cost, mask

    best_cost, best_mask = np.inf, np.zeros(n, dtype=bool)
    needed, it = max_iters, 0
    while it < needed:
        it += 1
        idx = rng.choice(n, 7, replace=False)
        s1, s2 = x1n[idx], x2n[idx]
        spread = np.linalg.svd(np.stack([s1 - s1.mean(axis=0), s2 - s2.mean(axis=0)]), compute_uv=False)
        # Nearly collinear samples give unstable or degenerate hypotheses.
        if np.any(spread[:, 1] < SAMPLE_COLLINEAR_RATIO * spread[:, 0]):
            continue
        for Qn in _seven_point_normalized(s1, s2):
            Q = _denormalize(Qn, T1, T2)
            Q /= np.linalg.norm(Q)
            cost = scorer.msac(Q, t2, best_cost)
            if cost < best_cost:
                best_cost, best_mask = local_optimum(Q, cost)
                needed = _required_iterations(np.count_nonzero(best_mask) / n, confidence, 7, max_iters)
    mask = np.empty(n, dtype=bool)
    mask[order] = best_mask
    return mask


def _usac_inliers(a: np.ndarray, b: np.ndarray, threshold_px: float, confidence: float, max_iters: int,
                  seed: int) -> np.ndarray:
    """Inliers (N,) by ``epipolar_distance <= threshold_px`` of OpenCV USAC's
    ``Q`` (MAGSAC++ scoring, sigma-consensus local optimisation, its
    degeneracy test; all False when it finds none)."""
    params = cv2.UsacParams()
    params.threshold = float(threshold_px)
    params.confidence = float(confidence)
    params.maxIterations = int(max_iters)
    params.randomGeneratorState = int(seed)
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.final_polisher = cv2.NONE_POLISHER
    Q, _ = cv2.findFundamentalMat(a, b, params)
    if Q is None or Q.shape != (3, 3):
        return np.zeros(len(a), dtype=bool)
    return epipolar_distance(Q, a, b) <= threshold_px


def _refit_inliers(a: np.ndarray, b: np.ndarray, mask: np.ndarray,
                   threshold_px: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fundamental_from_matches` on the inliers ``mask`` (N,) and the
    mask recomputed with the new ``Q``, until the mask stops changing (at most
    ``ROBUST_REFITS`` times): ``Q`` and its inliers."""
    n = len(a)
    for _ in range(ROBUST_REFITS):
        Q = fundamental_from_matches(a[mask], b[mask])
        new_mask = epipolar_distance(Q, a, b) <= threshold_px
        if np.count_nonzero(new_mask) < 8:
            raise NotEnoughMatchesError(
                f"Q: only {int(np.count_nonzero(new_mask))} of {n} matches are inliers within "
                f"{threshold_px} px after the final fit; at least 8 are needed"
            )
        converged = np.array_equal(new_mask, mask)
        mask = new_mask
        if converged:
            break
    return Q, mask


def fundamental_from_matches_robust(
    uv1,
    uv2,
    threshold_px: float = 1.0,
    confidence: float = 0.999,
    max_iters: int = 10000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``Q`` and its inliers from matches with outliers: the better of LO-MSAC and OpenCV's USAC.

    Both search for the ``Q`` of least MSAC cost, the sum over all points of
    ``min(d^2, t^2)`` with ``d`` the symmetric epipolar distance of
    :func:`~stereo.geometry.residuals.epipolar_distance` and
    ``t = threshold_px``:

    - LO-MSAC: RANSAC with the 7-point solver of 000 section 3 on minimal
      samples, scored by the MSAC cost; each new best hypothesis is polished
      by local optimisation (the linear 8-point fit on its inliers, repeated
      while the cost falls). The number of draws adapts to the best inlier
      ratio ``w``: ``log(1 - confidence) / log(1 - w^7)``, at most
      ``max_iters``. Samples whose 7 points are nearly collinear in either
      image are skipped.
    - OpenCV's USAC (:func:`cv2.findFundamentalMat` with
      :class:`cv2.UsacParams`): MAGSAC++ scoring with sigma-consensus local
      optimisation, and a degeneracy test that rejects a ``Q`` whose support
      is mostly one plane and recovers the epipolar geometry from the matches
      off it.

    Each answer's inliers are re-fitted by :func:`fundamental_from_matches`
    and the mask recomputed with the new ``Q``, until the mask stops changing
    (at most ``ROBUST_REFITS`` times); the re-fit of lower MSAC cost is
    returned (LO-MSAC's on a tie). Why two: on gentle terrain, where most
    matches lie near one plane, LO-MSAC can settle on a ``Q`` of the plane's
    family that keeps the plane's matches and loses the few hundred that carry
    the relief (the scene h104 of ``scripts/bench_corpus.py``; the test
    ``test_robust_where_a_plane_dominates``), which USAC's degeneracy test
    escapes; elsewhere MAGSAC++'s answer re-fits to a worse ``Q`` than
    LO-MSAC's on some scenes of the corpus (mountains whose matches come from
    the tie points' epipolar lines), so neither alone is kept.

    Parameters
    ----------
    uv1, uv2 : (N, 2) array_like
        Matched points, ``N >= 8``.
    threshold_px : float
        Inlier threshold on the symmetric epipolar distance, pixels. With
        Gaussian noise ``sigma`` in both images the distance of a true match is
        about ``sigma * sqrt(2)`` rms, so ``3 sigma`` keeps about 96 % of the
        true matches and ``4 sigma`` about 99.5 %.
    confidence : float
        Probability in (0, 1) of drawing at least one outlier-free sample.
    max_iters : int
        Upper bound on the number of samples.
    seed : int
        Seed of :func:`numpy.random.default_rng` and of USAC's generator; equal
        seeds give equal answers.

    Returns
    -------
    Q : (3, 3) array
        Unit Frobenius norm, rank 2.
    inliers : (N,) bool array
        ``epipolar_distance(Q, uv1, uv2) <= threshold_px``.

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 8 matches, or fewer than 8 inliers found.
    InputError
        Shapes differ, NaN/inf coordinates or a parameter out of range.
    DegenerateError
        Coincident or collinear points, or inliers that do not determine ``Q``.
    """
    a, b = as_point_pairs(uv1, uv2, 8)
    if not threshold_px > 0:
        raise InputError(f"threshold_px: must be positive, got {threshold_px}")
    if not 0.0 < confidence < 1.0:
        raise InputError(f"confidence: must be in (0, 1), got {confidence}")
    if max_iters < 1:
        raise InputError(f"max_iters: must be at least 1, got {max_iters}")
    require_not_collinear(normalize_points(a)[0], "uv1")
    require_not_collinear(normalize_points(b)[0], "uv2")
    masks = [search(a, b, threshold_px, confidence, max_iters, seed) for search in (_lo_msac_inliers, _usac_inliers)]
    fits, errors = [], []
    for i, mask in enumerate(masks):
        # Both searches often agree (dense matches): the same inliers re-fit to the same Q.
        if np.count_nonzero(mask) < 8 or any(np.array_equal(mask, other) for other in masks[:i]):
            continue
        try:
            fits.append(_refit_inliers(a, b, mask, threshold_px))
        except (NotEnoughMatchesError, DegenerateError) as err:
            errors.append(err)
    if not fits:
        if errors:
            raise errors[0]
        raise NotEnoughMatchesError(
            f"Q: only {max(int(np.count_nonzero(m)) for m in masks)} of {len(a)} matches agree on an epipolar "
            f"geometry within {threshold_px} px; at least 8 inliers are needed (raise threshold_px, or check the "
            "matches)"
        )
    t2 = float(threshold_px) ** 2
    costs = [float(np.fmin(epipolar_distance(Q, a, b) ** 2, t2).sum()) for Q, _ in fits]  # NaN (at an epipole): t2
    return fits[int(np.argmin(costs))]


def epipoles(Q) -> tuple[np.ndarray, np.ndarray]:
    """Epipoles ``(e1, e2)`` of ``Q``: ``Q e1 = 0`` and ``Q^T e2 = 0`` (000 section 4.1, Lemma 4.6).

    ``e1`` is the right null vector (the image of the second camera centre in
    the first image), ``e2`` the left one (the first centre in the second
    image), from the SVD of ``Q``.

    Parameters
    ----------
    Q : (3, 3) array_like
        Rank 2.

    Returns
    -------
    e1, e2 : (3,) arrays
        Homogeneous, unit norm, last coordinate non-negative (zero for an
        epipole at infinity).

    Raises
    ------
    InputError
        ``Q`` is not of rank 2 (smallest singular value above ``1e-6`` of the
        largest).
    DegenerateError
        ``Q`` has rank below 2.
    """
    Q = as_matrix(Q, (3, 3), "Q")
    U, s, Vt = np.linalg.svd(Q)
    if s[1] <= RANK_TOL * s[0]:
        raise DegenerateError("Q: has rank below 2, so its epipoles are not defined")
    if s[2] > 1e-6 * s[0]:
        raise InputError(
            f"Q: must have rank 2, but its smallest singular value is {s[2] / s[0]:.2g} of the largest"
        )
    e1, e2 = Vt[2], U[:, 2]
    return (e1 if e1[2] >= 0 else -e1), (e2 if e2[2] >= 0 else -e2)
