"""A pair of camera matrices realising a fundamental matrix Q.

Owns the factorisation ``Q = R S`` of 000 section 4.2 (002 section 2.4) and the
realisation ``P1 = (I | 0)``, ``P2 = (R* | -R* t)`` of 000 Proposition 4.9.
The pair is one member of the family of pairs that share ``Q``; any other,
the true placement included, is ``(P1 H, P2 H)`` for a 4x4 ``H`` (000
Theorem 4.7, 002 Theorem 1), which the ground control points fix later
(:mod:`stereo.geometry.absolute`). Also owns the whitened frame of a set of
cameras, in which the linear estimators in space are well conditioned.
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError
from stereo.geometry.checks import as_matrix

# 000 section 4.2. With 000's Z, E Z = diag(1, 1, 0), so R S = U diag(r, s, 0) V^T
# = Q exactly; 002 section 2.4 prints Z with the opposite sign, which gives -Q
# (the same projective Q).
_E = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
_Z = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])

# Q is of rank < 2 when its second singular value is below this fraction of the first.
_RANK2_TOL = 1e-12


def cofactor_matrix(A: np.ndarray) -> np.ndarray:
    """The adjoint ``A*`` of 000 section 1.1 (the matrix of cofactors) of a 3x3 ``A``.

    ``A* = det(A) A^-T`` when ``A`` is invertible; computed from cross products
    of the rows, without an inverse.
    """
    A = np.asarray(A, dtype=float)
    return np.array([np.cross(A[1], A[2]), np.cross(A[2], A[0]), np.cross(A[0], A[1])])


def factor_fundamental(Q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R, S, t)`` with ``Q ~ R S``, ``S = [t]_x``, ``R`` non-singular (000 section 4.2).

    From the singular value decomposition ``Q = U diag(r, s, 0) V^T``:
    ``R = U diag(r, s, gamma) E V^T`` and ``S = V Z V^T`` with
    ``gamma = (r + s) / 2`` (between ``r`` and ``s``, which keeps the condition
    number of ``R`` at most ``r / s``). ``Q`` is first scaled to ``r = 1``; a
    ``Q`` of rank 3 (estimated from noisy matches) is replaced by the closest
    rank-2 matrix by setting its smallest singular value to 0, as both papers do.

    Parameters
    ----------
    Q : (3, 3) array
        Fundamental matrix, ``u'^T Q u = 0``.

    Returns
    -------
    R : (3, 3) array
    S : (3, 3) array
        Skew-symmetric, ``S = [t]_x``.
    t : (3,) array
        Unit vector spanning the null space of ``Q`` (the epipole of the first image).

    Raises
    ------
    DegenerateError
        ``Q`` is zero or of rank below 2.
    """
    Q = as_matrix(Q, (3, 3), "Q")
    U, sv, Vt = np.linalg.svd(Q)
    if not sv[1] > _RANK2_TOL * sv[0]:
        raise DegenerateError(
            f"Q: has rank below 2 (singular values {sv[0]:.3g}, {sv[1]:.3g}, {sv[2]:.3g}); "
            "a fundamental matrix has rank 2, so it cannot be realised by two cameras"
        )
    r, s = 1.0, sv[1] / sv[0]
    gamma = 0.5 * (r + s)
    R = U @ np.diag([r, s, gamma]) @ _E @ Vt
    S = Vt.T @ _Z @ Vt
    t = np.array([S[2, 1], S[0, 2], S[1, 0]])
    return R, S, t


def cameras_from_fundamental(Q) -> tuple[np.ndarray, np.ndarray]:
    """A pair of cameras ``(P1, P2)`` whose fundamental matrix is ``Q`` (000 Proposition 4.9).

    ``P1 = (I | 0)`` and ``P2 = (R* | -R* t)`` from the factorisation
    ``Q = R [t]_x`` of :func:`factor_fundamental`, ``R*`` the adjoint of ``R``.
    By 000 Proposition 4.4 the fundamental matrix of this pair is
    ``(R*)* [t]_x ~ R [t]_x = Q``.

    002 section 2.4 prints ``P2 = (U diag(r, s, gamma) E V^T | U (0, 0, gamma)^T)``,
    i.e. ``(R | -R t')`` with ``t' = -v3``. That is a misprint: by the same
    Proposition 4.4 its fundamental matrix is ``R* [v3]_x ~ U diag(s, r, 0) V^T``,
    which equals ``Q`` only when ``r = s``. ``tests/geometry/test_cameras.py``
    checks both statements against cameras with a known ``Q``.

    Parameters
    ----------
    Q : (3, 3) array
        Fundamental matrix mapping the first image to the second,
        ``u'^T Q u = 0``; a rank-3 estimate is first made rank 2.

    Returns
    -------
    P1 : (3, 4) array
        ``(I | 0)``.
    P2 : (3, 4) array
        Its left 3x3 block is non-singular (``P2`` has a finite centre).

    Raises
    ------
    DegenerateError
        ``Q`` is zero or of rank below 2.
    InputError
        ``Q`` is not 3x3 or has NaN or infinite entries.
    """
    R, _, t = factor_fundamental(Q)
    R_star = cofactor_matrix(R)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R_star, -(R_star @ t)[:, None]])
    return P1, P2


def conditioning_frame(cameras) -> np.ndarray:
    """A 4x4 ``S`` such that the stacked cameras ``P_k S`` have orthonormal columns.

    Linear estimators in space (the triangulation DLT, the absolute transform)
    are not invariant to the projective frame of the cameras: in the frame of
    ``P1 = (I | 0)`` in pixels, or in UTM coordinates, their equations are
    nearly parallel and the answers lose most of their digits. Solved in the
    frame where the cameras are whitened and mapped back by ``S``, they keep
    them. Any other frame of the same cameras whitens to this one up to a
    rotation, which an SVD-based solver does not see; so the cameras should
    be scaled comparably first (e.g. image coordinates normalised, rows of
    unit norm).

    Parameters
    ----------
    cameras : sequence of (3, 4) arrays

    Returns
    -------
    S : (4, 4) array
        A point ``Y`` in the whitened frame is ``X = S Y`` in the cameras' frame.

    Raises
    ------
    DegenerateError
        The stacked cameras have rank below 4 (all their centres coincide).
    """
    _, sv, Wt = np.linalg.svd(np.vstack([np.asarray(P, dtype=float) for P in cameras]))
    if len(sv) < 4 or not sv[3] > 1e-13 * sv[0]:
        raise DegenerateError(
            "cameras: they have a common centre (their stacked matrix has rank below 4), "
            "so rays through them cannot be intersected"
        )
    return Wt.T / sv


def fundamental_from_cameras(P1, P2) -> np.ndarray:
    """``Q`` with ``u2^T Q u1 = 0`` for cameras ``P1``, ``P2`` (000 Proposition 4.4).

    For finite cameras ``(M | -M t)``, ``(M' | -M' t')`` this is
    ``M'* M^T [M (t' - t)]_x``; computed in the form valid for any cameras of
    rank 3, ``Q[j, i] = (-1)^(i + j) det(P1 without row i; P2 without row j)``
    (the bilinear constraint of the 6x4 system ``P1 X = w u``, ``P2 X = w' u'``).

    Returns
    -------
    Q : (3, 3) array, unit Frobenius norm.

    Raises
    ------
    DegenerateError
        The cameras share a centre (``Q`` would be zero).
    """
    P1 = as_matrix(P1, (3, 4), "P1")
    P2 = as_matrix(P2, (3, 4), "P2")
    # Q does not change (but for scale) with the world's frame, so scale the
    # world's axes to balance the columns: with UTM-sized coordinates the
    # fourth column is a million times the others, and neither the
    # determinants nor the degeneracy test below would mean anything.
    balance = np.maximum(np.abs(P1).max(axis=0), np.abs(P2).max(axis=0))
    balance[balance == 0] = 1.0
    P1, P2 = P1 / balance, P2 / balance
    P1, P2 = P1 / np.linalg.norm(P1), P2 / np.linalg.norm(P2)
    Q = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            a = np.delete(P1, i, axis=0)
            b = np.delete(P2, j, axis=0)
            Q[j, i] = (-1) ** (i + j) * np.linalg.det(np.vstack([a, b]))
    norm = np.linalg.norm(Q)
    if not norm > 1e-12:
        raise DegenerateError("P1, P2: the cameras share a centre, so they have no fundamental matrix")
    return Q / norm
