"""Lines in space: from two views, their determinants, quadrics and transversals (000 section 6).

A line in ``P^3`` is held as a ``(2, 4)`` array of two homogeneous points
spanning it (000 section 6.2: "each line is specified as a pair of
4-tuples"); ``(L, 2, 4)`` for ``L`` lines. This module owns the line of two
image lines seen by two cameras (000 Lemma 6.11), the line determinant
``|l_i l_j|`` of 000 eq. (9), the unique quadric through three lines (000
Lemma 6.12) and the two transversals of four lines (000 Theorem 6.13). The
invariants built on them are in :mod:`stereo.geometry.invariants`.
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError, InputError
from stereo.geometry.checks import as_matrix
from stereo.geometry.lines import check_lines

# Rank decisions on unit-norm rows: a singular value below this fraction of the
# largest is zero up to rounding (exact data give ~1e-16; genuine structure in a
# well-conditioned frame is many orders above).
RANK_TOL = 1e-10


def as_lines(L, name: str, count: int | None = None) -> np.ndarray:
    """``L`` as a finite float ``(n, 2, 4)`` array of lines with two distinct points each.

    Raises :class:`InputError` for a wrong shape or NaN/inf entries and
    :class:`DegenerateError` when the two points of a line coincide.
    """
    arr = np.asarray(L, dtype=float)
    if arr.ndim != 3 or arr.shape[1:] != (2, 4):
        raise InputError(
            f"{name}: expected an (n, 2, 4) array of lines (two homogeneous points each), got shape {arr.shape}"
        )
    if count is not None and len(arr) != count:
        raise InputError(f"{name}: expected {count} lines, got {len(arr)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: has NaN or infinite entries")
    s = np.linalg.svd(arr, compute_uv=False)  # (n, 2)
    bad = np.flatnonzero(~(s[:, 1] > RANK_TOL * s[:, 0]))
    if bad.size:
        raise DegenerateError(
            f"{name}: the two points of line {int(bad[0])} coincide (or are zero); a line needs two distinct points"
        )
    return arr


def orthonormal_lines(L: np.ndarray) -> np.ndarray:
    """Each line's two points replaced by an orthonormal basis of its 2-D span, ``(..., 2, 4)``.

    The same line (000 section 6.2: any two points of it will do); the
    determinants of eq. (9) then have magnitude at most 1.
    """
    _, _, vt = np.linalg.svd(L, full_matrices=False)
    return vt


def lines_from_two_views(P1, P2, l1, l2) -> np.ndarray:
    """Lines in space from their images in two views (000 Lemma 6.11, section 6.1).

    The image line ``l`` of camera ``P`` back-projects to the plane
    ``pi = P^T l``; the space line is the intersection of ``P1^T l1`` and
    ``P2^T l2``, returned as an orthonormal basis of the null space of the
    ``2x4`` matrix of the two planes. With cameras realising ``Q`` (000
    Proposition 4.9) the lines are those of space up to the same collineation
    as the points (000 section 6.1).

    Parameters
    ----------
    P1, P2 : (3, 4) arrays
        Cameras.
    l1, l2 : (L, 3) arrays
        Homogeneous image lines ``(a, b, c)``, ``a u + b v + c = 0``; row ``j``
        of each the image of the same space line.

    Returns
    -------
    lines : (L, 2, 4) array
        Two orthonormal homogeneous points spanning each space line.

    Raises
    ------
    InputError
        Bad shapes, NaN/inf entries, unequal counts.
    DegenerateError
        A zero image line, or the two planes of a line coincide: the line lies
        in an epipolar plane (its images are corresponding epipolar lines) and
        two views do not determine it.
    """
    P1 = as_matrix(P1, (3, 4), "P1")
    P2 = as_matrix(P2, (3, 4), "P2")
    lines = [check_lines(l1, "l1"), check_lines(l2, "l2")]
    if len(lines[0]) != len(lines[1]):
        raise InputError(f"l1 and l2: expected the same number of lines, got {len(lines[0])} and {len(lines[1])}")
    if len(lines[0]) == 0:
        return np.zeros((0, 2, 4))
    planes = np.stack([lines[0] @ P1, lines[1] @ P2], axis=1)  # (L, 2, 4): P^T l per view
    norms = np.linalg.norm(planes, axis=2, keepdims=True)
    if np.any(norms == 0):
        raise DegenerateError("l1, l2: an image line back-projects to the zero plane (a camera has rank below 3)")
    _, s, vt = np.linalg.svd(planes / norms, full_matrices=True)
    bad = np.flatnonzero(~(s[:, 1] > RANK_TOL * s[:, 0]))
    if bad.size:
        raise DegenerateError(
            f"l1, l2: the back-projected planes of line {int(bad[0])} coincide (it lies in an epipolar plane, "
            "its two images are corresponding epipolar lines), so two views do not determine it"
        )
    return vt[:, 2:, :]


def line_determinant(Li: np.ndarray, Lj: np.ndarray) -> np.ndarray:
    """``|l_i l_j|`` of 000 eq. (9): the 4x4 determinant of the two lines' points, ``(...)``.

    Zero exactly when the two lines meet (are coplanar), 000 section 6.3.
    ``Li``, ``Lj`` are ``(..., 2, 4)``, real or complex.
    """
    return np.linalg.det(np.concatenate([Li, Lj], axis=-2))


def plane_through(points: np.ndarray) -> np.ndarray:
    """The plane through three points, ``(..., 3, 4) -> (..., 4)``, real or complex.

    000 eq. (14): ``(-1)^j p_j`` is the 3x3 minor with column ``j`` (from 1)
    deleted, so that ``p . x = det(a; b; c; x)``; zero when the points are
    collinear.
    """
    cols = [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]
    minors = np.stack([np.linalg.det(points[..., :, c]) for c in cols], axis=-1)
    return minors * np.array([-1.0, 1.0, -1.0, 1.0])


def meet_line_plane(line: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """The point where ``line`` ``(..., 2, 4)`` meets ``plane`` ``(..., 4)``: ``(pi . b) a - (pi . a) b``."""
    a, b = line[..., 0, :], line[..., 1, :]
    pa = np.sum(plane * a, axis=-1)[..., None]
    pb = np.sum(plane * b, axis=-1)[..., None]
    return pb * a - pa * b


def _require_skew(B: np.ndarray, tol: float, what: str) -> None:
    """Raise if two of the (orthonormal) lines ``B`` meet (|eq. (9)| <= tol)."""
    n = len(B)
    for i in range(n):
        for j in range(i + 1, n):
            if abs(line_determinant(B[i], B[j])) <= tol:
                raise DegenerateError(
                    f"{what}: lines {i} and {j} meet (or are parallel: they meet at infinity); "
                    "the construction needs pairwise skew lines"
                )


def _quadric_design(points: np.ndarray) -> np.ndarray:
    """Rows ``x_i x_j`` (``i <= j``, off-diagonal doubled) of ``x^T S x`` for ``(n, 4)`` points, ``(n, 10)``."""
    iu = np.triu_indices(4)
    w = np.where(iu[0] == iu[1], 1.0, 2.0)
    return points[:, iu[0]] * points[:, iu[1]] * w


def quadric_through_lines(L, tol: float = 1e-9) -> np.ndarray:
    """The unique quadric ``x^T S x = 0`` containing three pairwise skew lines (000 Lemma 6.12).

    Solved linearly: a quadric contains a line when it vanishes at three of its
    points, so three points on each line give 9 equations on the 10
    coefficients of ``S``, whose null vector is the quadric. It is the locus
    ``R(x, y, z, t) = 0`` of the lemma's proof (the points through which a line
    meets all three), as ``tests/geometry/test_lines3d.py`` checks against the
    lemma's rank-2 condition on the three planes ``pi_i``.

    Parameters
    ----------
    L : (3, 2, 4) array
        Three lines, two homogeneous points each.
    tol : float
        Two lines (orthonormal points) whose eq. (9) determinant is at most
        ``tol`` are taken to meet.

    Returns
    -------
    S : (4, 4) symmetric array, unit Frobenius norm.

    Raises
    ------
    DegenerateError
        Two of the lines meet: the quadrics through them form a family
        (the plane of the two lines with any plane through the third).
    """
    B = orthonormal_lines(as_lines(L, "L", 3))
    _require_skew(B, tol, "quadric through three lines")
    pts = np.concatenate([B[:, 0, :], B[:, 1, :], B[:, 0, :] + B[:, 1, :]])  # (9, 4): three per line
    _, s, vt = np.linalg.svd(_quadric_design(pts), full_matrices=True)
    if not s[8] > RANK_TOL * s[0]:
        raise DegenerateError("quadric through three lines: the lines do not determine a unique quadric")
    q = vt[-1]
    S = np.zeros((4, 4))
    S[np.triu_indices(4)] = q
    S = S + S.T - np.diag(np.diag(S))
    return S / np.linalg.norm(S)


def transversals(L, tol: float = 1e-9) -> np.ndarray:
    """The two transversals of four pairwise skew lines (000 Theorem 6.13, section 6.5).

    The fourth line ``a + s b`` meets the quadric ``S`` through the first three
    (:func:`quadric_through_lines`) where the binary quadratic form
    ``[[a S a, a S b], [a S b, b S b]]`` vanishes: at two real points, a double
    point (tangent) or two complex conjugate points. Through each point ``x``
    the transversal is the line meeting the first two lines: it lies in the
    plane of ``x`` and the first line and passes through the point where that
    plane meets the second line (000 eq. (14) for the plane).

    Parameters
    ----------
    L : (4, 2, 4) array
        Four lines, two homogeneous points each.
    tol : float
        Lines (orthonormal points) whose eq. (9) determinant is at most ``tol``
        are taken to meet.

    Returns
    -------
    T : (2, 2, 4) array
        Two points of each transversal, each of unit norm: a real array when
        the transversals are real, complex conjugates (``T[1] = conj(T[0])``)
        otherwise. The first point of transversal ``k`` lies on the fourth line.

    Raises
    ------
    DegenerateError
        Two lines meet, or the fourth line lies on the quadric of the other
        three (every point of it has a transversal).
    """
    B = orthonormal_lines(as_lines(L, "L", 4))
    _require_skew(B, tol, "transversals of four lines")
    S = quadric_through_lines(B[:3], tol)
    a, b = B[3]
    form = np.array([[a @ S @ a, a @ S @ b], [a @ S @ b, b @ S @ b]])
    e, R = np.linalg.eigh(form)  # e[0] <= e[1]
    if not np.abs(e).max() > RANK_TOL:
        raise DegenerateError(
            "transversals of four lines: the fourth line lies on the quadric of the other three, "
            "so infinitely many lines meet all four"
        )
    # Isotropic vectors of the 2x2 form: w^T diag(e) w = 0.
    if e[0] * e[1] <= 0:
        w = np.array([[np.sqrt(max(e[1], 0.0)), np.sqrt(max(-e[0], 0.0))],
                      [np.sqrt(max(e[1], 0.0)), -np.sqrt(max(-e[0], 0.0))]])
    else:
        w = np.array([[np.sqrt(abs(e[1])), 1j * np.sqrt(abs(e[0]))],
                      [np.sqrt(abs(e[1])), -1j * np.sqrt(abs(e[0]))]])
    coeff = w @ R.T  # (2, 2): coefficients of (a, b) for each meeting point
    x = coeff[:, :1] * a + coeff[:, 1:] * b  # (2, 4)
    plane1 = plane_through(np.stack([np.broadcast_to(B[0, 0], x.shape), np.broadcast_to(B[0, 1], x.shape), x], axis=1))
    q = meet_line_plane(np.broadcast_to(B[1], (2, 2, 4)), plane1)  # (2, 4): where tau meets line 2
    T = np.stack([x, q], axis=1)
    T = T / np.linalg.norm(T, axis=2, keepdims=True)
    return T.real if not np.iscomplexobj(w) else T
