"""The image-to-image transformation ``M_I`` of 002 sections 2.1 and 2.3.

``M_I`` is the plane projective transformation (homography) taking a point
``u`` of the first image near its match ``u'`` in the second: ``u' ~ M_I u``.
This module owns its linear estimation from matches (002 eq. (8)), the
constraint system that makes it compatible with a fundamental matrix ``Q``
(002 eq. (11)) and the constrained estimate of 002 section 2.3, for which
``M_I u`` lies on the epipolar line ``Q u`` for every ``u``.
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError, InputError
from stereo.geometry.checks import as_matrix, as_point_pairs
from stereo.geometry.normalize import normalize_points

# A point set whose smaller principal variance (across its best line), relative
# to the larger, is below this is treated as collinear: a standard deviation
# ratio of 1e-5, 0.01 px across a line 1000 px long. Exactly collinear points
# come out near 1e-15 after rounding (also through the leave-one-out sums).
COLLINEAR_TOL = 1e-10

# Rank decisions on normalised linear systems: a singular value below this
# fraction of the largest is zero up to rounding.
RANK_TOL = 1e-10


def _principal_variance_ratio(cov: np.ndarray) -> np.ndarray:
    """``l_min / l_max`` of a stack of 2x2 covariance matrices ``(..., 2, 2)``."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    half_trace = (a + c) / 2.0
    root = np.sqrt(((a - c) / 2.0) ** 2 + b**2)
    l_max = half_trace + root
    l_min = np.maximum(half_trace - root, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = l_min / l_max
    return np.where(l_max > 0, ratio, 0.0)


def require_not_collinear(xn: np.ndarray, name: str, allow_one_off: bool = False) -> None:
    """Raise :class:`DegenerateError` if the normalised points ``xn`` (N, 2) are collinear.

    With ``allow_one_off`` it also raises when all points but one are collinear
    (for ``N = 4``: three of the four), which leaves a homography undetermined:
    the points on the line fix only 5 of its 8 degrees of freedom and the one
    off it 2 more. The leave-one-out covariances are formed from running sums,
    so the check costs ``O(N)``.
    """
    n = len(xn)
    centred = xn - xn.mean(axis=0)
    cov = centred.T @ centred / n
    if _principal_variance_ratio(cov) < COLLINEAR_TOL:
        raise DegenerateError(f"{name}: all {n} points are collinear; points spread over the image are needed")
    if not allow_one_off:
        return
    # Leave-one-out covariances of the centred points: (N, 2, 2).
    s = centred.sum(axis=0)
    ss = centred.T @ centred
    loo_sum = s - centred
    loo_mean = loo_sum / (n - 1)
    loo_ss = ss - np.einsum("ni,nj->nij", centred, centred)
    loo_cov = loo_ss / (n - 1) - np.einsum("ni,nj->nij", loo_mean, loo_mean)
    bad = np.flatnonzero(_principal_variance_ratio(loo_cov) < COLLINEAR_TOL)
    if bad.size:
        raise DegenerateError(
            f"{name}: all points but point {int(bad[0])} are collinear ({n - 1} of {n}), which leaves the "
            "homography undetermined; at least 4 points with no 3 of any 4 on a line are needed"
        )


def dlt_matrix(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """The ``(2N, 9)`` matrix ``A`` of 002 eq. (8): ``A vec(M_I) = 0`` for ``x2 ~ M_I x1``.

    ``x1``, ``x2`` are ``(N, 2)`` (normally normalised) points and ``vec`` is
    row-major, ``(m11, m12, ..., m33)``. The paper prints the second equation
    of (8) with ``u'_i``; it must be ``v'_i`` (the ``v`` row of eq. (7)), as
    the exact-homography test confirms.
    """
    n = len(x1)
    u, v = x1[:, 0], x1[:, 1]
    up, vp = x2[:, 0], x2[:, 1]
    one, zero = np.ones(n), np.zeros(n)
    rows_u = np.column_stack([u, v, one, zero, zero, zero, -up * u, -up * v, -up])
    rows_v = np.column_stack([zero, zero, zero, u, v, one, -vp * u, -vp * v, -vp])
    return np.vstack([rows_u, rows_v])


def _scaled(M: np.ndarray) -> np.ndarray:
    """``M`` with ``M[2, 2] = 1``, or unit Frobenius norm (largest entry positive)
    when ``M[2, 2]`` vanishes (the image origin maps to infinity)."""
    M = M / np.linalg.norm(M)
    if abs(M[2, 2]) > 1e-8:
        return M / M[2, 2]
    return M * np.sign(M.flat[np.argmax(np.abs(M))])


def _solve_constrained(A: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Unit ``x = basis @ y`` minimising ``||A x||``; ``basis`` has orthonormal columns.

    ``A @ basis`` must have rank ``k - 1`` (``k`` columns) for ``y`` to be unique.
    """
    k = basis.shape[1]
    # Full matrices only when there are fewer rows than unknowns: U of a tall
    # system (dense matches) would be N x N.
    _, s, vt = np.linalg.svd(A @ basis, full_matrices=A.shape[0] < k)
    if len(s) < k - 1 or s[k - 2] <= RANK_TOL * s[0]:
        raise DegenerateError(
            "M_I: the correspondences do not determine the transformation (the linear system is "
            "rank deficient; points may be collinear or coincident)"
        )
    return basis @ vt[-1]


def homography_from_matches(uv1, uv2) -> np.ndarray:
    """Image-to-image transformation ``M_I`` with ``u2 ~ M_I u1`` (002 eqs. (7)-(8)).

    The least-squares solution of 002 eq. (8), ``min ||A x||`` with
    ``||x|| = 1`` by SVD, on points normalised in each image (centroid 0, mean
    distance ``sqrt(2)``); the normalisation is undone on the answer.

    Parameters
    ----------
    uv1, uv2 : (N, 2) array_like
        Matched points, ``N >= 4``.

    Returns
    -------
    M : (3, 3) array
        Scaled so that ``M[2, 2] = 1``; if ``M[2, 2]`` vanishes (the image
        origin of the first image maps to infinity) it has unit Frobenius norm
        instead.

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 4 correspondences.
    InputError
        Shapes differ, or NaN/inf coordinates.
    DegenerateError
        Coincident points, all points collinear, all but one collinear (three
        of four), or a rank-deficient system.
    """
    a, b = as_point_pairs(uv1, uv2, 4)
    x1, T1 = normalize_points(a)
    x2, T2 = normalize_points(b)
    require_not_collinear(x1, "uv1", allow_one_off=True)
    require_not_collinear(x2, "uv2", allow_one_off=True)
    Mn = _solve_constrained(dlt_matrix(x1, x2), np.eye(9)).reshape(3, 3)
    return _scaled(np.linalg.solve(T2, Mn @ T1))


def constraint_matrix(Q) -> np.ndarray:
    """The ``6x9`` matrix ``B`` of 002 eq. (11): ``B vec(M_I) = 0`` iff ``M_I^T Q`` is skew-symmetric.

    ``vec`` is row-major, ``(m11, m12, ..., m33)``. Row ``k`` for the pair
    ``(i, j)``, ``i <= j``, is ``(M^T Q)_ij + (M^T Q)_ji = 0`` with
    ``(M^T Q)_ij = sum_k m_ki q_kj``: the three diagonal and the three
    off-diagonal equations of (11), in the paper's order. For ``Q`` of rank 2
    it has rank 5 (002 Observation 2).

    Parameters
    ----------
    Q : (3, 3) array_like

    Returns
    -------
    B : (6, 9) array
    """
    Q = as_matrix(Q, (3, 3), "Q")
    pairs = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
    B = np.zeros((6, 3, 3))  # B[r, k, i] multiplies m_ki
    for r, (i, j) in enumerate(pairs):
        B[r, :, i] += Q[:, j]
        if i != j:
            B[r, :, j] += Q[:, i]
    return B.reshape(6, 9)


def homography_from_matches_compatible(uv1, uv2, Q) -> np.ndarray:
    """``M_I`` compatible with ``Q``: ``min ||A x||`` subject to ``B x = 0`` (002 section 2.3).

    ``A`` is the system of 002 eq. (8) and ``B`` that of eq. (11), so that
    ``M_I^T Q`` is skew-symmetric (002 eq. (10)) and ``M_I u`` lies on the
    epipolar line ``Q u`` for every ``u``. Solved by the SVD procedure of the
    paper: with ``B = U D V^T``, ``x = V4 y`` where ``V4`` holds the last four
    right singular vectors (``B`` has rank 5, 002 Observation 2), and ``y``
    minimises ``||A V4 y||`` with ``||y|| = 1``.

    The work is done in normalised image frames: with ``T1``, ``T2`` the
    normalising similarities, ``Qn = T2^-T Q T1^-1`` and ``M = T2^-1 Mn T1``.
    The constraint survives the change of frame exactly, because
    ``M^T Q = T1^T Mn^T T2^-T T2^T Qn T1 = T1^T (Mn^T Qn) T1`` and a congruence
    of a skew-symmetric matrix is skew-symmetric.

    If the matched points lie on one plane in space, the answer is that
    plane's homography.

    Parameters
    ----------
    uv1, uv2 : (N, 2) array_like
        Matched points, ``N >= 4``.
    Q : (3, 3) array_like
        Fundamental matrix of rank 2, ``u2^T Q u1 = 0``.

    Returns
    -------
    M : (3, 3) array
        Scaled as by :func:`homography_from_matches`.

    Raises
    ------
    NotEnoughMatchesError, InputError, DegenerateError
        As :func:`homography_from_matches`; also ``InputError`` if ``Q`` is not of rank
        2 and ``DegenerateError`` if its rank is below 2.
    """
    a, b = as_point_pairs(uv1, uv2, 4)
    Q = as_matrix(Q, (3, 3), "Q")
    x1, T1 = normalize_points(a)
    x2, T2 = normalize_points(b)
    require_not_collinear(x1, "uv1")
    require_not_collinear(x2, "uv2")
    Qn = np.linalg.solve(T2.T, Q) @ np.linalg.inv(T1)
    Qn /= np.linalg.norm(Qn)
    sq = np.linalg.svd(Qn, compute_uv=False)
    if sq[1] <= RANK_TOL * sq[0]:
        raise DegenerateError("Q: has rank below 2, so it defines no epipolar geometry")
    if sq[2] > 1e-6 * sq[0]:
        raise InputError(
            f"Q: must have rank 2, but its smallest singular value is {sq[2] / sq[0]:.2g} of the largest; "
            "enforce rank 2 first (fundamental_from_matches does)"
        )
    _, _, vt = np.linalg.svd(constraint_matrix(Qn), full_matrices=True)
    Mn = _solve_constrained(dlt_matrix(x1, x2), vt[5:].T).reshape(3, 3)
    return _scaled(np.linalg.solve(T2, Mn @ T1))
