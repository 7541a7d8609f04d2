"""Six points seen in three views: structure, cameras and fundamental matrices (000 section 7).

In the frame where the first five points are ``e1, e2, e3, e4`` and
``(1, 1, 1, 1)``, each view confines the sixth point to a quadric (000
Proposition 7.14, :func:`view_quadric`), and three views to the intersection
of three quadrics (Proposition 7.15), from which the cameras follow by
eq. (20) and the pairwise ``Q`` by Proposition 4.4. This module owns that
construction.

Of the eight intersections of the three quadrics that 000 counts, five are
the frame points themselves (each quadric contains ``e1..e4`` and
``(1, 1, 1, 1)``, see :func:`view_quadric`, checked in
``tests/geometry/test_six_points.py``); they would put the sixth point on one
of the first five and are not solutions. The other three are found as the
roots of a cubic, by exchanging the roles of points and cameras: in image
frames where ``u1..u4`` are ``e1, e2, e3, (1, 1, 1)``, camera ``k`` is
``(diag(a, b, c) | d 1)`` and the image of ``(X, Y, Z, T)`` is
``(diag(X, Y, Z) | T 1) (a, b, c, d)^T``. So the images of points 5 and 6 in
the three views are matches between two "dual" views, whose fundamental
matrix has zero diagonal and zero sum (the frame points match themselves);
three matches leave a pencil of such matrices, and ``det = 0`` is a cubic
(the "reduced fundamental matrix" of Hartley and Zisserman, and the count of
Quan, "Invariants of six points and projective reconstruction from three
uncalibrated images", PAMI 1995). There are therefore one or three real
solutions, not up to eight. A real cubic always has a real root, so "complex
only" cannot occur, but a root can be spurious (a sixth point on a face of the
frame), and such roots are rejected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo.errors import DegenerateError, InputError
from stereo.geometry.cameras import fundamental_from_cameras
from stereo.geometry.checks import as_points, null_vector
from stereo.geometry.fundamental import rank_deficient_members
from stereo.geometry.normalize import normalize_points, to_homogeneous

# Three image points (unit homogeneous, normalised image) whose determinant is
# below this are collinear.
COLLINEAR_TOL = 1e-9

# A solution is kept when it reprojects all six points within this fraction of
# the image spread (the normalised mean distance sqrt(2)); exact data give ~1e-12.
REPROJECTION_TOL = 1e-6

_FRAME = np.vstack([np.eye(4), np.ones(4)])  # (5, 4): e1..e4, (1, 1, 1, 1)


@dataclass(frozen=True)
class SixPointSolution:
    """One reconstruction of six points in three views (000 Proposition 7.15).

    Attributes
    ----------
    X : (6, 4) array
        The points in the frame of the first five (rows ``e1..e4``,
        ``(1, 1, 1, 1)``, then the sixth, unit norm): the sixth row is their
        six-point invariant (:func:`stereo.geometry.invariants.six_point_invariant`).
    cameras : (3, 3, 4) array
        The cameras in that frame (000 eq. (20)), unit Frobenius norm.
    fundamentals : dict
        ``{(i, j): Q_ij}`` for ``(0, 1), (0, 2), (1, 2)``, ``u_j^T Q_ij u_i = 0``,
        unit Frobenius norm.
    """

    X: np.ndarray
    cameras: np.ndarray
    fundamentals: dict[tuple[int, int], np.ndarray]


def _view_points(uv, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit homogeneous normalised points ``(6, 3)`` of view ``k`` and the normalising transform."""
    arr = as_points(uv, f"uv{k + 1}", min_count=6)
    if len(arr) != 6:
        raise InputError(f"uv{k + 1}: expected exactly 6 points, got {len(arr)}")
    xn, T = normalize_points(arr)
    x = to_homogeneous(xn)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    for tri in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
        if abs(np.linalg.det(x[list(tri)])) <= COLLINEAR_TOL:
            raise DegenerateError(
                f"uv{k + 1}: points {list(tri)} are collinear, so the first four points of the view do not form "
                "a projective frame of the image"
            )
    return x, T


def view_quadric(uv) -> np.ndarray:
    """The quadric on which the sixth point lies, given its view (000 Proposition 7.14).

    In the frame where points 1..5 are ``e1..e4``, ``(1, 1, 1, 1)``, a camera
    with ``P e_i ~ u_i`` is ``P = (l1 u1, ..., l4 u4)``, and ``P (1, 1, 1, 1) ~ u5``
    confines ``l`` to the 2-D null space ``N`` (4x2) of ``(U | -u5)``. Then
    ``P x6 ~ u6`` needs ``w_k^T U diag(x6) N mu = 0`` (k = 1, 2) for some
    ``mu``, with ``w_1``, ``w_2`` orthogonal to ``u6``: the 2x2 determinant
    ``sum_ij x_i x_j a_1i a_2j (N_i ^ N_j) = 0`` (``a_ki = w_k . u_i``), a quadric
    with no square terms, so through ``e1..e4``; it also contains
    ``(1, 1, 1, 1)`` and the camera centre. It is the paper's ``det(A) = 0``
    (eq. (20), 12x12) reduced to degree 2.

    Parameters
    ----------
    uv : (6, 2) array
        The six points in one view.

    Returns
    -------
    S : (4, 4) symmetric array, unit Frobenius norm: ``x6^T S x6 = 0``.

    Raises
    ------
    DegenerateError
        Three of the first four image points collinear.
    """
    x, _ = _view_points(uv, 0)
    U = x[:4].T  # (3, 4)
    N = np.linalg.svd(np.hstack([U, -x[4][:, None]]))[2][-2:, :4].T  # (4, 2): l of the null space
    w = np.linalg.svd(x[5][None, :])[2][1:]  # (2, 3), orthogonal to u6
    a = w @ U  # (2, 4)
    wedge = N[:, None, 0] * N[None, :, 1] - N[:, None, 1] * N[None, :, 0]  # N_i ^ N_j
    K = a[0][:, None] * a[1][None, :] * wedge
    S = (K + K.T) / 2.0
    return S / np.linalg.norm(S)


def _reprojection(X: np.ndarray, P: np.ndarray, x: np.ndarray, T: np.ndarray) -> float:
    """Largest distance between ``T P X`` and the normalised image points ``x`` (unit homogeneous rows)."""
    proj = X @ (T @ P).T
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - x[:, :2] / x[:, 2:], axis=1).max()
    return float(err) if np.isfinite(err) else np.inf


def _image_frame(x: np.ndarray) -> np.ndarray:
    """The 3x3 ``G`` with ``G u1..G u4 ~ e1, e2, e3, (1, 1, 1)`` (rows of ``x`` homogeneous)."""
    B = x[:3].T
    c = np.linalg.solve(B, x[3])
    return np.linalg.inv(B * c)


_OFF_DIAGONAL = (np.array([0, 0, 1, 1, 2, 2]), np.array([1, 2, 0, 2, 0, 1]))


def _reduced_matrix(f: np.ndarray) -> np.ndarray:
    """The 3x3 matrix of zero diagonal with off-diagonal entries ``f`` (row-major)."""
    F = np.zeros((3, 3))
    F[_OFF_DIAGONAL] = f
    return F


def _sixth_point(F: np.ndarray) -> np.ndarray | None:
    """The sixth point ``(X, Y, Z, T)`` of a reduced fundamental matrix, or None if spurious.

    The dual cameras of points 5 and 6 are ``(I | 1)`` and
    ``(diag(X, Y, Z) | T 1)``, with epipoles ``e_A ~ (1/X - 1/T, ...)`` (right
    null vector) and ``e_B ~ (X - T, ...)`` (left): so ``X_i = kappa e_B,i / e_A,i``
    and ``X_i - T = s e_B,i``, three linear equations in ``(kappa, s, T)``.
    """
    U, _, Vt = np.linalg.svd(F)
    eA, eB = Vt[2], U[:, 2]
    if np.min(np.abs(eA)) <= 1e-9 * np.abs(eA).max():
        return None
    r = eB / eA
    M = np.column_stack([r, -eB, -np.ones(3)])
    _, s, vt = np.linalg.svd(M)
    kappa, _, T = vt[2]
    x6 = np.array([kappa * r[0], kappa * r[1], kappa * r[2], T])
    if not s[1] > 1e-9 * s[0] or not np.linalg.norm(x6) > 0:
        return None
    return x6 / np.linalg.norm(x6)


def _camera(X: np.ndarray, xn: np.ndarray, T: np.ndarray, k: int) -> np.ndarray:
    """DLT camera from six space points and their normalised images (000 eq. (20)), in pixels."""
    u, v = xn[:, 0] / xn[:, 2], xn[:, 1] / xn[:, 2]
    zero = np.zeros_like(X)
    rows = np.vstack([
        np.hstack([X, zero, -u[:, None] * X]),
        np.hstack([zero, X, -v[:, None] * X]),
    ])
    p = null_vector(rows, f"camera of view {k + 1} from six points (000 eq. (20))", 11)
    P = np.linalg.solve(T, p.reshape(3, 4))
    return P / np.linalg.norm(P)


def six_points_three_views(uv1, uv2, uv3) -> list[SixPointSolution]:
    """All real reconstructions of six points from three views (000 section 7, Proposition 7.15).

    Steps: in each view, the image frame ``G_k`` sending ``u1..u4`` to
    ``e1, e2, e3, (1, 1, 1)``; the reduced fundamental matrix ``F`` (zero
    diagonal, zero sum) with ``(G_k u6)^T F (G_k u5) = 0`` for the three views,
    a pencil; its real members with ``det F = 0`` (a cubic); for each, the sixth
    point from its epipoles, which lies on the three quadrics of
    :func:`view_quadric`; then the cameras from the six points by eq. (20) and
    the pairwise ``Q`` by Proposition 4.4 (:func:`fundamental_from_cameras`).
    Roots that do not reproject the six points are dropped.

    Parameters
    ----------
    uv1, uv2, uv3 : (6, 2) arrays
        The same six points in three views; the first five must be in general
        position in space (no four coplanar).

    Returns
    -------
    list of SixPointSolution
        One to three solutions; the true one is among them.

    Raises
    ------
    InputError
        Not six points per view, bad entries.
    DegenerateError
        Three of the first four points collinear in a view, a system that does
        not determine the pencil, or no root giving a valid reconstruction.
    """
    views = [_view_points(uv, k) for k, uv in enumerate((uv1, uv2, uv3))]
    rows = []
    for x, _ in views:
        G = _image_frame(x)
        p5, p6 = G @ x[4], G @ x[5]
        p5, p6 = p5 / np.linalg.norm(p5), p6 / np.linalg.norm(p6)
        rows.append(p6[_OFF_DIAGONAL[0]] * p5[_OFF_DIAGONAL[1]])  # p6^T F p5 over the off-diagonal F_ij
    rows.append(np.ones(6) / np.sqrt(6.0))  # the frame points (1, 1, 1) <-> (1, 1, 1)
    _, s, vt = np.linalg.svd(np.array(rows))
    if not s[3] > 1e-10 * s[0]:
        raise DegenerateError(
            "uv1, uv2, uv3: the images of points 5 and 6 do not determine the reduced fundamental matrix "
            "(rank below 4); the sixth point may coincide with the fifth or the views may be related by a homography"
        )
    real, _ = rank_deficient_members(_reduced_matrix(vt[-2]), _reduced_matrix(vt[-1]))
    solutions = []
    for F in real:
        x6 = _sixth_point(F)
        if x6 is None:
            continue
        X = np.vstack([_FRAME / np.linalg.norm(_FRAME, axis=1, keepdims=True), x6])
        try:
            cams = np.array([_camera(X, x, T, k) for k, (x, T) in enumerate(views)])
        except DegenerateError:
            continue
        if max(_reprojection(X, P, x, T) for P, (x, T) in zip(cams, views)) > REPROJECTION_TOL * np.sqrt(2.0):
            continue
        Qs = {(i, j): fundamental_from_cameras(cams[i], cams[j]) for i, j in ((0, 1), (0, 2), (1, 2))}
        solutions.append(SixPointSolution(X=X, cameras=cams, fundamentals=Qs))
    if not solutions:
        raise DegenerateError(
            "uv1, uv2, uv3: none of the real roots of the cubic gives six points and three cameras that reproject "
            "the images; the first five points may not be in general position in space"
        )
    return solutions
