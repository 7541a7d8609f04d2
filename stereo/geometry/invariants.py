"""Projective invariants of six points and of four lines in space, and their comparison (000 sections 4.4-6, 9.1).

Owns the general method of 000 section 4.4 (``Q`` -> a realisation -> space
points up to a collineation, Theorem 4.10), the six-point invariant of section
5 in its two formulations (coordinates of the sixth point in the frame of the
first five; cross ratio of the four planes through the line of two points),
the four-line invariants of section 6 (algebraic, eq. (13) from the
determinants of eq. (9); geometric, the cross ratios on the two
transversals, related by eq. (19)), the detection of the degenerate line
configurations of section 6.3 and the metric of eq. (34).

Invariants are homogeneous vectors, returned with unit norm and their
component of largest magnitude positive; only their direction means anything,
and :func:`invariant_distance` compares them.

Degeneracy decisions are made on unit vectors in the *isotropic position* of
the data: the frame, reached by iterating "whiten, then rescale each point (or
line basis) to unit norm" (Tyler's iteration), in which the unit points ``x_i``
satisfy ``sum x_i x_i^T = (n / 4) I`` (for lines, the projections onto their
2-D spans sum to ``(n / 2) I``). That frame is unique up to a rotation, so the
determinants of eq. (9) and of four points of a frame (each at most 1 in
magnitude) do not depend on the frame the data came in (the arbitrary frame of
000 Proposition 4.9, or UTM coordinates). Exact degenerate data give
determinants near 1e-15 (a degenerate set has no isotropic position; the
iteration is stopped before it costs their digits). Data reconstructed from
noisy images give about their relative noise, so callers with noisy data pass
a larger ``tol`` (:data:`NOISY_POINT_TOL`, :data:`NOISY_LINE_TOL`) and judge
each subset in the frame of the whole scene: the batched
:func:`six_point_invariants` and :func:`four_line_invariants` take the
isotropic position of all the points or lines given. A noisy degenerate set
cannot be recognised in its own isotropic position, where it is projectively
just another set.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.cameras import cameras_from_fundamental
from stereo.geometry.checks import as_points
from stereo.geometry.lines3d import (
    RANK_TOL,
    as_lines,
    line_determinant,
    orthonormal_lines,
    plane_through,
    transversals,
)
from stereo.geometry.normalize import normalizing_transform, to_homogeneous
from stereo.geometry.triangulation import triangulate

# Default degeneracy threshold on a determinant of unit vectors in the isotropic
# position, for exact or nearly exact data (see the module docstring).
DEGENERACY_TOL = 1e-6

# Thresholds for sets reconstructed from images with 0.5 px noise on about
# 1000 px, judged in the isotropic position of the whole scene. Measured on the
# house scene of scripts/invariant_tables.py (30 seeds, views 1-2 and 2-3):
# line pairs that meet give |eq. (9)| with median 0.003, 99 % below 0.032
# (max 0.056), pairs that do not meet 99 % above 0.018; four coplanar points
# give determinants with median 0.002, 99 % below 0.014, four in general
# position 99 % above 0.004. The distributions overlap: near-degenerate sets
# are a matter of degree, and these values only separate clear cases.
NOISY_LINE_TOL = 0.035
NOISY_POINT_TOL = 0.015

# Tyler's iteration to the isotropic position: stop when the scatter matrix is
# the identity to this tolerance, or after this many steps (it converges
# linearly, in about 100 steps to 1e-12 for six points or four lines).
ISOTROPY_TOL = 1e-9
ISOTROPY_ITERATIONS = 200
# ... or when the collineation would exceed this condition number (see _isotropic_frame).
ISOTROPY_MAX_COND = 1e6

_ON_DEGENERATE = ("raise", "nan")


def _canonical_rows(v: np.ndarray) -> np.ndarray:
    """Rows of unit norm with their component of largest magnitude positive."""
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    big = np.take_along_axis(v, np.argmax(np.abs(v), axis=-1)[..., None], axis=-1)
    return v * np.where(big < 0, -1.0, 1.0)


def _as_space_points(X, name: str, min_count: int) -> np.ndarray:
    """``(N, 4)`` homogeneous points from ``(N, 4)`` or Euclidean ``(N, 3)`` input.

    Euclidean points are first normalised (centroid 0, mean distance
    ``sqrt(3)``): a collineation, so invariants are unchanged, and it keeps the
    digits of large (UTM) coordinates.
    """
    arr = np.asarray(X, dtype=float)
    if arr.ndim == 2 and arr.shape[1] == 3:
        arr = as_points(arr, name, dim=3, min_count=min_count)
        T = normalizing_transform(arr)
        return to_homogeneous(arr) @ T.T
    arr = as_points(arr, name, dim=4, min_count=min_count)
    zero = np.flatnonzero(~np.any(arr, axis=1))
    if zero.size:
        raise InputError(f"{name}: row {int(zero[0])} is (0, 0, 0, 0), which is not a point")
    return arr


def _inverse_sqrt(M: np.ndarray) -> np.ndarray:
    e, V = np.linalg.eigh(M)
    return (V / np.sqrt(e)) @ V.T


def _isotropic_frame(rows) -> np.ndarray:
    """The 4x4 collineation ``T`` (acting on rows, ``x -> x T``) to the isotropic position.

    ``rows(T)`` gives the unit data rows in the frame ``T`` (unit points, or
    the stacked orthonormal bases of lines), ``m`` of them; in the isotropic
    position their scatter ``R^T R`` is ``(m / 4) I``. ``T`` starts as the SVD
    whitening ``V S^-1`` of ``rows(I)`` (stable even for a very anisotropic input
    frame), then each step multiplies it by the inverse square root of the
    normalised scatter. The steps after the first stop before their product
    exceeds the condition number :data:`ISOTROPY_MAX_COND`: a degenerate set
    has no isotropic position and makes it diverge, which would cost the
    digits of its vanishing determinants.
    """
    R = rows(np.eye(4))
    _, s, vt = np.linalg.svd(R, full_matrices=False)
    T0 = vt.T / s
    C = np.eye(4)
    for _ in range(ISOTROPY_ITERATIONS):
        R = rows(T0 @ C)
        M = R.T @ R * (4.0 / len(R))
        if np.abs(M - np.eye(4)).max() <= ISOTROPY_TOL:
            break
        step = C @ _inverse_sqrt(M)
        if not np.linalg.cond(step) <= ISOTROPY_MAX_COND:
            break
        C = step / np.linalg.norm(step)
    return T0 @ C


def _isotropic_points(X: np.ndarray, name: str) -> np.ndarray:
    """Unit rows of ``X`` (N, 4) in their isotropic position (see the module docstring).

    Raises when all points lie in one plane (no collineation spreads them).
    """
    Xu = X / np.linalg.norm(X, axis=1, keepdims=True)
    s = np.linalg.svd(Xu, compute_uv=False)
    if not s[3] > RANK_TOL * s[0]:
        raise DegenerateError(
            f"{name}: all {len(X)} points lie in one plane, so no six of them form a projective frame"
        )

    def unit(T):
        Y = Xu @ T
        return Y / np.linalg.norm(Y, axis=1, keepdims=True)

    return unit(_isotropic_frame(unit))


_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def _as_subsets(subsets, size: int, n: int, name: str, what: str) -> np.ndarray:
    """``subsets`` as an ``(S, size)`` integer array of distinct row indices below ``n``."""
    idx = np.asarray(subsets)
    if idx.ndim != 2 or idx.shape[1] != size or not np.issubdtype(idx.dtype, np.integer):
        raise InputError(f"subsets: expected an (S, {size}) integer array, got shape {idx.shape} of {idx.dtype}")
    if idx.size and (idx.min() < -n or idx.max() >= n):
        raise InputError(f"subsets: indices must be rows of {name} (0..{n - 1}), got {idx.min()}..{idx.max()}")
    idx = idx % n
    srt = np.sort(idx, axis=1)
    rep = np.flatnonzero(np.any(srt[:, 1:] == srt[:, :-1], axis=1))
    if rep.size:
        raise InputError(
            f"subsets: row {int(rep[0])} {idx[rep[0]].tolist()} repeats a row; {size} distinct {what} are needed"
        )
    return idx


def invariant_distance(v1, v2) -> np.ndarray:
    """The distance of 000 eq. (34) between homogeneous invariants, broadcast over leading axes.

    ``d = (1 - |v1 . v2| / (|v1| |v2|))^(1/2)``, between 0 and 1. Computed as
    ``min(|a - b|, |a + b|) / sqrt(2)`` for the unit vectors ``a``, ``b``, which
    is the same number (``|a - b|^2 = 2 - 2 a . b``) but keeps full relative
    precision near 0, where the printed form loses half the digits (an error
    of ``1e-16`` in the cosine is ``1e-8`` in ``d``).

    Parameters
    ----------
    v1, v2 : (..., n) array_like
        Invariants (any non-zero scale); shapes broadcast, e.g.
        ``invariant_distance(A[:, None], B[None, :])`` for a table. NaN rows
        (degenerate sets from ``on_degenerate="nan"``) give NaN.

    Returns
    -------
    d : (...) array

    Raises
    ------
    InputError
        Different lengths ``n``, infinite entries or a zero vector.
    """
    a = np.asarray(v1, dtype=float)
    b = np.asarray(v2, dtype=float)
    if a.ndim == 0 or b.ndim == 0 or a.shape[-1] != b.shape[-1]:
        raise InputError(f"v1, v2: expected vectors of the same length, got shapes {a.shape} and {b.shape}")
    if np.any(np.isinf(a)) or np.any(np.isinf(b)):
        raise InputError("v1, v2: have infinite entries")
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    if np.any(na == 0) or np.any(nb == 0):
        raise InputError("v1, v2: a zero vector is not a homogeneous invariant")
    a, b = a / na, b / nb
    return np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1)) / np.sqrt(2.0)


def points_from_two_views(Q, uv1, uv2) -> np.ndarray:
    """Space points of matches, up to a collineation of ``P^3`` (000 Theorem 4.10, section 4.4 steps 1-3).

    ``Q`` is realised by the cameras ``(I | 0)``, ``(R* | -R* t)`` of 000
    Proposition 4.9 (:func:`stereo.geometry.cameras.cameras_from_fundamental`)
    and the matches are triangulated linearly (000 section 4.3). Any other
    realisation, the true cameras included, gives the same points up to one
    collineation (000 Theorem 4.7), so the projective invariants of the result
    are those of the scene.

    Parameters
    ----------
    Q : (3, 3) array
        Fundamental matrix, ``u2^T Q u1 = 0``.
    uv1, uv2 : (N, 2) arrays
        Matched points.

    Returns
    -------
    X : (N, 4) array
        Homogeneous points, unit rows.

    Raises
    ------
    DegenerateError
        ``Q`` of rank below 2.
    InputError
        Bad shapes or entries.
    """
    P1, P2 = cameras_from_fundamental(Q)
    return triangulate(P1, P2, uv1, uv2, method="linear")


def six_point_invariants(X, subsets, tol: float = DEGENERACY_TOL, on_degenerate: str = "raise") -> np.ndarray:
    """The six-point invariant (000 sections 5 and 9.2) of many six-point subsets at once.

    For a subset ``(x1, ..., x6)``: the coordinates of ``x6`` in the projective
    frame sending ``x1..x4`` to the standard basis and ``x5`` to
    ``(1, 1, 1, 1)``. With ``A`` the matrix of rows ``x1..x4`` and
    ``A[i <- y]`` that matrix with row ``i`` replaced by ``y``, the frame is
    ``(A^T diag(c))^-1`` with ``A^T c = x5``, and by Cramer's rule component
    ``i`` is ``det A[i <- x6] / det A[i <- x5]``, computed for all subsets by
    batched determinants.

    Parameters
    ----------
    X : (N, 4) or (N, 3) array
        Homogeneous or Euclidean points (Euclidean ones, e.g. UTM, are
        normalised first).
    subsets : (S, 6) int array_like
        Rows of ``X``; the first five of each row are the frame, the sixth the
        point whose coordinates are the invariant.
    tol : float
        A subset is degenerate when a determinant of four of its first five
        points (unit vectors in the isotropic position of all of ``X``) is at most
        ``tol``: four of them coplanar, or three collinear.
    on_degenerate : {"raise", "nan"}
        Raise :class:`DegenerateError` naming the first degenerate subset, or
        return NaN rows for the degenerate subsets.

    Returns
    -------
    v : (S, 4) array
        Unit rows, component of largest magnitude positive.

    Raises
    ------
    InputError
        Bad shapes, indices out of range or repeated within a subset, NaN.
    DegenerateError
        A degenerate subset (with ``on_degenerate="raise"``), or all of ``X``
        in one plane.
    """
    if on_degenerate not in _ON_DEGENERATE:
        raise InputError(f"on_degenerate: expected one of {_ON_DEGENERATE}, got {on_degenerate!r}")
    Xh = _as_space_points(X, "X", 6)
    idx = _as_subsets(subsets, 6, len(Xh), "X", "points")
    W = _isotropic_points(Xh, "X")
    P = W[idx]  # (S, 6, 4)
    base = P[:, :4]
    diag = np.arange(4)
    with5 = np.repeat(base[:, None], 4, axis=1)  # (S, 4, 4, 4): row i replaced by x5 in copy i
    with5[:, diag, diag, :] = P[:, None, 4, :]
    with6 = np.repeat(base[:, None], 4, axis=1)
    with6[:, diag, diag, :] = P[:, None, 5, :]
    D = np.linalg.det(with5)  # (S, 4)
    E = np.linalg.det(with6)
    frame = np.abs(np.column_stack([np.linalg.det(base), D]))  # (S, 5): the five quadruples of x1..x5
    bad = frame.min(axis=1) <= tol if len(frame) else np.zeros(0, dtype=bool)
    if np.any(bad) and on_degenerate == "raise":
        s = int(np.flatnonzero(bad)[0])
        q = int(np.argmin(frame[s]))
        four = [0, 1, 2, 3] if q == 0 else [i for i in range(4) if i != q - 1] + [4]
        rows = idx[s, four].tolist()
        raise DegenerateError(
            f"X: in subset {s} {idx[s].tolist()}, points {rows} are coplanar (or three of them collinear; "
            f"determinant {frame[s, q]:.2g} <= tol {tol:g}), so the first five do not form a projective frame"
        )
    v = np.full((len(P), 4), np.nan)
    good = ~bad
    v[good] = _canonical_rows(E[good] / D[good])
    return v


def six_point_invariant(X, tol: float = DEGENERACY_TOL) -> np.ndarray:
    """The invariant of six points (000 section 5): ``x6`` in the frame of ``x1..x5``.

    See :func:`six_point_invariants`; here ``X`` holds exactly the six points,
    in order, and a degenerate frame raises.

    Parameters
    ----------
    X : (6, 4) or (6, 3) array
        Homogeneous (or Euclidean) points.
    tol : float
        Degeneracy threshold (see :func:`six_point_invariants`).

    Returns
    -------
    v : (4,) array
        Unit norm, component of largest magnitude positive.
    """
    Xh = _as_space_points(X, "X", 6)
    if len(Xh) != 6:
        raise InputError(f"X: expected exactly 6 points, got {len(Xh)}; use six_point_invariants for subsets")
    return six_point_invariants(Xh, np.arange(6)[None, :], tol)[0]


def cross_ratio(p) -> np.ndarray:
    """Cross ratio of four points of a line, ``(..., 4, 2) -> (...)``, real or complex.

    ``p[0]``'s coordinate in the frame where ``p[1]``, ``p[2]``, ``p[3]`` are
    0, 1 and infinity: ``|p0 p1| |p2 p3| / (|p0 p3| |p2 p1|)`` with ``|a b|``
    the 2x2 determinant of homogeneous coordinates on the line. This is the
    convention of 000 section 6.8, where ``a1 = (alpha, 1)``, ``a2 = (0, 1)``,
    ``a3 = (1, 1)``, ``a4 = (1, 0)`` have cross ratio ``alpha``. Infinite when
    ``p[0] = p[3]``.
    """
    p = np.asarray(p)

    def det2(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    num = det2(p[..., 0, :], p[..., 1, :]) * det2(p[..., 2, :], p[..., 3, :])
    den = det2(p[..., 0, :], p[..., 3, :]) * det2(p[..., 2, :], p[..., 1, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        return num / den


def six_point_cross_ratio(X, base: tuple[int, int] = (0, 1), line=None) -> float:
    """The six-point invariant as a cross ratio of four planes (000 section 5, second formulation).

    The planes through the line ``x_i x_j`` (``base = (i, j)``, two of the
    first four points, from 0) and each of the four other points meet any line
    skew to ``x_i x_j`` in four points, whose cross ratio (:func:`cross_ratio`)
    is invariant. The planes are taken in the order ``x6, x_l, x5, x_k``
    (``k < l`` the other two of the first four; ``x5``, ``x6`` rows 4 and 5),
    so that in the frame of :func:`six_point_invariant` the planes through
    ``x_l``, ``x5`` and ``x_k`` have the coordinates 0, 1 and infinity of the
    pencil ``(x_k : x_l)``, and the value is ``v[k] / v[l]`` for the invariant
    ``v`` (checked in ``tests/geometry/test_invariants.py``). The six pairs
    ``(i, j)`` give the six ratios of the components of ``v``, hence its three
    independent invariants.

    Parameters
    ----------
    X : (6, 4) or (6, 3) array
        The six points.
    base : (int, int)
        Indices of the two base points among the first four.
    line : (2, 4) array, optional
        Two points of the line the planes are cut with; it must be skew to the
        base line. By default the line spanned by the orthogonal complement of
        the base points' span, which is skew to it. Its choice does not change
        the value (000 section 5).

    Returns
    -------
    float
        ``inf`` when the plane through ``x6`` is the one through ``x_k``.

    Raises
    ------
    InputError
        Bad shapes or ``base``.
    DegenerateError
        A point collinear with the two base points (footnote 3 of 000), or a
        ``line`` meeting the base line.
    """
    Xh = _as_space_points(X, "X", 6)
    if len(Xh) != 6:
        raise InputError(f"X: expected exactly 6 points, got {len(Xh)}")
    i, j = (int(b) for b in base)
    if not (0 <= i < 4 and 0 <= j < 4 and i != j):
        raise InputError(f"base: expected two different indices among the first four points (0..3), got {base}")
    k, l_ = sorted({0, 1, 2, 3} - {i, j})
    Xu = Xh / np.linalg.norm(Xh, axis=1, keepdims=True)
    axis_line = Xu[[i, j]]
    if line is None:
        lam = np.linalg.svd(axis_line)[2][2:]
    else:
        lam = orthonormal_lines(as_lines(np.asarray(line, dtype=float)[None], "line", 1))[0]
        if abs(line_determinant(orthonormal_lines(axis_line), lam)) <= RANK_TOL:
            raise DegenerateError(f"line: meets the line through base points {i} and {j}; a skew line is needed")
    order = [5, l_, 4, k]
    planes = plane_through(np.stack([np.stack([Xu[i], Xu[j], Xu[m]]) for m in order]))  # (4, 4)
    norms = np.linalg.norm(planes, axis=1)
    if np.any(norms <= RANK_TOL):
        m = order[int(np.argmin(norms))]
        raise DegenerateError(
            f"X: point {m} is collinear with base points {i} and {j}, so it defines no plane through them"
        )
    planes = planes / norms[:, None]
    # Point of lam = (a, b) on each plane, in lam's coordinates: (pi . b, -pi . a).
    coords = np.stack([planes @ lam[1], -(planes @ lam[0])], axis=1)  # (4, 2)
    return float(cross_ratio(coords))


def _isotropic_lines(B: np.ndarray) -> np.ndarray | None:
    """Orthonormal lines ``B`` (n, 2, 4) in their isotropic position; None if all lie in one plane."""
    _, s, _ = np.linalg.svd(B.reshape(-1, 4), full_matrices=False)
    if not s[3] > RANK_TOL * s[0]:
        return None
    return orthonormal_lines(B @ _isotropic_frame(lambda T: orthonormal_lines(B @ T).reshape(-1, 4)))


def _line_conditions(W: np.ndarray, idx: np.ndarray, d: np.ndarray, tol: float) -> list[str | None]:
    """The degenerate configuration of 000 section 6.3 of each subset, or None.

    ``W`` are the isotropic lines, ``idx`` (S, 4) the subsets, ``d`` (S, 6)
    their pair determinants in the order of :data:`_PAIRS`.
    """
    meet = np.abs(d) <= tol  # (S, 6)
    pair = {p: meet[:, k] for k, p in enumerate(_PAIRS)}
    out: list[str | None] = [None] * len(idx)
    for tri in combinations(range(4), 3):
        hit = pair[tri[0], tri[1]] & pair[tri[0], tri[2]] & pair[tri[1], tri[2]]
        for s in np.flatnonzero(hit):
            if out[s] is None:
                rows = idx[s, list(tri)]
                # Three pairwise meeting lines are coplanar or concurrent; coplanar
                # ones span only a 3-dimensional subspace of R^4.
                sv = np.linalg.svd(W[rows].reshape(6, 4), compute_uv=False)
                kind = "lie in one plane" if sv[3] <= tol * sv[0] else "pass through one point"
                out[s] = f"lines {rows[0]}, {rows[1]} and {rows[2]} {kind}"
    for i in range(4):
        others = [tuple(sorted((i, j))) for j in range(4) if j != i]
        hit = pair[others[0]] & pair[others[1]] & pair[others[2]]
        for s in np.flatnonzero(hit):
            if out[s] is None:
                out[s] = f"line {idx[s, i]} meets the other three"
    return out


def _four_line_raw(L, subsets, tol: float) -> tuple[np.ndarray, np.ndarray, list[str | None]]:
    """Subsets, unnormalised eq. (13) vectors (S, 3) and conditions, in the isotropic frame of all ``L``."""
    B = orthonormal_lines(as_lines(L, "L"))
    if len(B) < 4:
        raise NotEnoughMatchesError(f"L: at least 4 lines are needed, got {len(B)}")
    idx = _as_subsets(subsets, 4, len(B), "L", "lines")
    W = _isotropic_lines(B)
    if W is None:
        raise DegenerateError(
            f"L: all {len(B)} lines lie in one plane, so every four of them include three coplanar lines "
            "and the invariant of 000 eq. (13) is (0, 0, 0) (000 section 6.3)"
        )
    Ws = W[idx]  # (S, 4, 2, 4)
    d = np.stack([line_determinant(Ws[:, i], Ws[:, j]) for i, j in _PAIRS], axis=1)  # (S, 6)
    v = np.column_stack([d[:, 0] * d[:, 5], d[:, 1] * d[:, 4], d[:, 2] * d[:, 3]])
    return idx, v, _line_conditions(W, idx, d, tol)


def four_line_degeneracy(L, tol: float = DEGENERACY_TOL, subset=None) -> str | None:
    """Which degenerate configuration of 000 section 6.3 four lines form, or None.

    The invariant (13) is ``(0, 0, 0)`` exactly when three lines meet pairwise
    (three coplanar lines, as the paper lists, or three concurrent lines, its
    dual, which the paper's enumeration omits) or one line meets the other
    three. Two lines are taken to meet when their eq. (9) determinant, for
    orthonormal points in the isotropic position of all of ``L``, is at most
    ``tol`` (parallel lines meet, at infinity).

    Parameters
    ----------
    L : (N, 2, 4) array
        Lines, two homogeneous points each. With noisy data pass all the lines
        of the scene: their isotropic position is the frame in which "nearly
        meeting" is judged. Four lines alone are projectively equivalent to
        any others with the same invariant, so a noisy degenerate set cannot
        be recognised from itself.
    tol : float
        See the module docstring; :data:`NOISY_LINE_TOL` for lines
        reconstructed from noisy images.
    subset : sequence of 4 ints, optional
        The four rows of ``L`` to judge; by default ``L`` must hold exactly 4.

    Returns
    -------
    str or None
        E.g. ``"lines 0, 1 and 2 lie in one plane"``, ``"line 3 meets the other
        three"``, with row indices of ``L``.
    """
    if subset is None:
        as_lines(L, "L", 4)
        subset = range(4)
    return _four_line_raw(L, [list(subset)], tol)[2][0]


def four_line_invariants(L, subsets, tol: float = DEGENERACY_TOL, on_degenerate: str = "raise") -> np.ndarray:
    """The algebraic invariant of 000 eq. (13) of many four-line subsets at once.

    ``I = (|l1 l2| |l3 l4|, |l1 l3| |l2 l4|, |l1 l4| |l2 l3|)`` with the
    determinants of eq. (9): changing the two points of a line, or the
    projective frame, scales all three components by one factor (000 section
    6.2), so ``I`` is a homogeneous invariant. Computed, with the degeneracy
    check of :func:`four_line_degeneracy`, in the isotropic position of all of
    ``L`` (a collineation).

    Parameters
    ----------
    L : (N, 2, 4) array
        Lines, two homogeneous points each (e.g. from
        :func:`stereo.geometry.lines3d.lines_from_two_views`).
    subsets : (S, 4) int array_like
        Rows of ``L``, in the order ``l1..l4``.
    tol : float
        Degeneracy threshold; 0 disables the check (only exact zeros count).
    on_degenerate : {"raise", "nan"}
        Raise :class:`DegenerateError` naming the first degenerate subset and
        its configuration, or return NaN rows for degenerate subsets.

    Returns
    -------
    I : (S, 3) array
        Unit rows, component of largest magnitude positive.

    Raises
    ------
    DegenerateError
        A degenerate subset (000 section 6.3) with ``on_degenerate="raise"``.
    NotEnoughMatchesError
        Fewer than 4 lines.
    InputError
        Bad shapes, indices or entries.
    """
    if on_degenerate not in _ON_DEGENERATE:
        raise InputError(f"on_degenerate: expected one of {_ON_DEGENERATE}, got {on_degenerate!r}")
    idx, v, conditions = _four_line_raw(L, subsets, tol)
    norm = np.linalg.norm(v, axis=1)
    bad = np.array([c is not None for c in conditions], dtype=bool) | ~(norm > 0)
    if np.any(bad) and on_degenerate == "raise":
        s = int(np.flatnonzero(bad)[0])
        condition = conditions[s] or "the determinants of eq. (9) vanish"
        raise DegenerateError(
            f"L: in subset {s} {idx[s].tolist()}, {condition}, so the four-line invariant of 000 eq. (13) "
            "is (0, 0, 0) and undefined (000 section 6.3)"
        )
    out = np.full((len(v), 3), np.nan)
    out[~bad] = _canonical_rows(v[~bad])
    return out


def four_line_invariant(L, tol: float = DEGENERACY_TOL) -> np.ndarray:
    """The algebraic invariant of four lines, 000 eq. (13); see :func:`four_line_invariants`.

    Parameters
    ----------
    L : (4, 2, 4) array
        Four lines, two homogeneous points each.
    tol : float
        Degeneracy threshold, judged in the isotropic position of these four
        lines (right for exact data; for noisy data use
        :func:`four_line_invariants` on all the scene's lines).

    Returns
    -------
    I : (3,) array
        Unit norm, component of largest magnitude positive.

    Raises
    ------
    DegenerateError
        A degenerate configuration of 000 section 6.3 (the message names it).
    """
    as_lines(L, "L", 4)
    return four_line_invariants(L, [[0, 1, 2, 3]], tol)[0]


def four_line_cross_ratios(L, tol: float = DEGENERACY_TOL) -> np.ndarray:
    """The geometric invariants of four lines: cross ratios on their two transversals (000 sections 6.4-6.5).

    For each transversal ``tau`` (:func:`stereo.geometry.lines3d.transversals`,
    via the quadric through the first three lines and its intersection with the
    fourth), the cross ratio (:func:`cross_ratio`) of the points where
    ``l1, l2, l3, l4`` meet it, in that order.

    Parameters
    ----------
    L : (4, 2, 4) array
        Four pairwise skew lines.
    tol : float
        Lines whose eq. (9) determinant (orthonormal points) is at most ``tol``
        are taken to meet.

    Returns
    -------
    (alpha, beta) : (2,) array
        Real when the transversals are real; complex conjugates when they are
        complex (000 section 6.5). Related to eq. (13) by
        :func:`four_line_invariant_from_cross_ratios`.

    Raises
    ------
    DegenerateError
        Two of the lines meet, or the fourth lies on the quadric of the others.
    """
    B = orthonormal_lines(as_lines(L, "L", 4))
    T = transversals(B, tol)
    alphas = []
    for k in range(2):
        coords = []
        for i in range(4):
            # tau^T d = l_i^T c: the null vector of (tau; l_i)^T, its first two entries.
            M = np.concatenate([T[k], B[i]]).T
            coords.append(np.linalg.svd(M)[2][-1].conj()[:2])
        alphas.append(cross_ratio(np.array(coords)))
    out = np.array(alphas)
    return out.real if not np.iscomplexobj(T) else out


def four_line_invariant_from_cross_ratios(alpha, beta) -> np.ndarray:
    """The algebraic invariant (13) from the geometric ones (000 eq. (19), corrected order).

    000 section 6.8 prints ``I = (alpha beta, 1, 1 + alpha beta - alpha - beta)``.
    Evaluating the determinants of eq. (9) on the paper's own configuration
    (``a1 = (0, 0, alpha, 1)``, ..., ``b4 = (1, 0, 0, 0)``) gives instead
    ``(alpha beta, 1 + alpha beta - alpha - beta, 1)`` in the order of eq. (13)
    (``|l1 l2||l3 l4|, |l1 l3||l2 l4|, |l1 l4||l2 l3|``): eq. (19) swaps its
    last two components. (The printed order would hold for the cross ratios
    ``alpha / (alpha - 1)``, another of the six values of a cross ratio, but
    the paper puts ``alpha`` itself in the coordinates, which is the
    convention of :func:`cross_ratio`.) This function follows eq. (13);
    ``tests/geometry/test_invariants.py`` checks it on random lines, with real
    and with complex transversals.

    Parameters
    ----------
    alpha, beta : float or complex
        Cross ratios on the two transversals (:func:`four_line_cross_ratios`).

    Returns
    -------
    I : (3,) array
        Unit norm, component of largest magnitude positive (real: for complex
        conjugate ``alpha``, ``beta`` the components are real).

    Raises
    ------
    InputError
        The components are not real (``alpha``, ``beta`` complex but not
        conjugate).
    """
    a = complex(alpha)
    b = complex(beta)
    v = np.array([a * b, 1.0 + a * b - a - b, 1.0])
    if np.abs(v.imag).max() > 1e-9 * np.abs(v).max():
        raise InputError(f"alpha, beta: complex cross ratios must be conjugate, got {alpha} and {beta}")
    return _canonical_rows(v.real)
