"""The fundamental matrix from line correspondences in three views (000 section 8).

Lines carry no information on the cameras in two views, but in three they do:
each space line seen as ``n0``, ``n1``, ``n2`` satisfies 000 eq. (33),
``n0 x (n1^T E n2, n1^T F n2, n1^T G n2) = 0``, two linear equations on the 27
entries of ``E``, ``F``, ``G`` (eq. (32); they are the trifocal tensor of 001
with the first view as reference, up to sign). This module owns the linear
estimate of ``(E, F, G)`` from 13 or more lines and the fundamental matrix
``Q01`` it determines: its columns up to scale from the left null vectors of
``E``, ``F``, ``G``, and the scales from the same construction with views 0
and 1 interchanged (000 section 8, the column-scaling argument).

The method is linear and enforces none of the internal constraints of the
27 entries, so it is sensitive to noise: on the synthetic scenes of the tests,
60 lines with 0.2 px noise on their end points give ``Q`` with a median
epipolar distance of 0.3 to 6 px (extracting ``Q`` from the same tensor by its
epipoles, :func:`stereo.geometry.trifocal.fundamental_12`, does no better).
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.checks import null_vector
from stereo.geometry.lines import check_lines
from stereo.geometry.normalize import normalizing_transform

MIN_LINES = 13

# E, F and G must have rank 2 for their left null vectors to define the columns
# of Q01 (000 section 8): the ratio of their second to first singular value
# must exceed this.
RANK2_TOL = 1e-8


def _check_views(n0, n1, n2) -> list[np.ndarray]:
    views = [check_lines(n, f"n{k}") for k, n in enumerate((n0, n1, n2))]
    counts = [len(v) for v in views]
    if len(set(counts)) != 1:
        raise InputError(f"n0, n1, n2: expected the same number of lines in each view, got {counts}")
    if counts[0] < MIN_LINES:
        raise NotEnoughMatchesError(
            f"n0, n1, n2: at least {MIN_LINES} line correspondences in three views are needed, got {counts[0]}"
        )
    return views


def _line_normalization(n: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Lines in the normalised image frame and the point transform ``T`` of that frame.

    With only lines given, the frame is the similarity normalising the feet of
    the perpendiculars from the origin to the lines (centroid 0, mean distance
    ``sqrt(2)``); a point transform ``T`` maps lines by ``T^-T``. Each
    normalised line is scaled to unit norm.
    """
    feet = -n[:, 2:] * n[:, :2] / (n[:, 0] ** 2 + n[:, 1] ** 2)[:, None]
    try:
        T = normalizing_transform(feet)
    except DegenerateError:
        raise DegenerateError(
            f"{name}: the feet of the perpendiculars from the origin to the lines coincide (all lines are one "
            "line, or all pass through the origin), which leaves their normalising frame undefined"
        ) from None
    ln = n @ np.linalg.inv(T)  # rows (T^-T l)^T = l^T T^-1
    return ln / np.linalg.norm(ln, axis=1, keepdims=True), T


def _tensor_normalized(l0: np.ndarray, l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """``(E, F, G)`` (3, 3, 3), unit norm, from normalised lines by 000 eq. (33)."""
    n = len(l0)
    outer = np.einsum("ni,nj->nij", l1, l2).reshape(n, 9)  # n1^T X n2 = outer . vec(X)
    K = np.zeros((n, 3, 27))
    for k in range(3):
        K[:, k, 9 * k: 9 * (k + 1)] = outer  # B = K g, g = (vec E, vec F, vec G)
    cross = np.zeros((n, 3, 3))  # [n0]_x
    cross[:, 0, 1], cross[:, 0, 2] = -l0[:, 2], l0[:, 1]
    cross[:, 1, 0], cross[:, 1, 2] = l0[:, 2], -l0[:, 0]
    cross[:, 2, 0], cross[:, 2, 1] = -l0[:, 1], l0[:, 0]
    A = np.einsum("nij,njk->nik", cross, K).reshape(3 * n, 27)
    g = null_vector(A, "E, F, G from line correspondences (000 eq. (33))", 26)
    return g.reshape(3, 3, 3)


def line_tensor(n0, n1, n2) -> np.ndarray:
    """The matrices ``E``, ``F``, ``G`` of 000 eq. (32) from ``N >= 13`` lines in three views.

    The least-squares null vector of the ``3N x 27`` system of 000 eq. (33)
    (two independent rows per line), on lines normalised in each image, with
    the normalisation undone: if ``Ti`` are the image point transforms,
    ``E_i = sum_m T0[m, i] T1^-1 E'_m T2^-T``.

    Parameters
    ----------
    n0, n1, n2 : (N, 3) arrays
        Homogeneous image lines ``(a, b, c)`` (``a u + b v + c = 0``), row
        ``j`` of each the same space line.

    Returns
    -------
    T : (3, 3, 3) array
        ``T[0] = E``, ``T[1] = F``, ``T[2] = G``, with
        ``n0 ~ (n1^T T[i] n2)_i``; unit Frobenius norm.

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 13 lines.
    InputError
        Bad shapes or entries, unequal counts.
    DegenerateError
        The lines do not determine the tensor (the system has rank below 26).
    """
    views = _check_views(n0, n1, n2)
    normed = [_line_normalization(v, f"n{k}") for k, v in enumerate(views)]
    Tn = _tensor_normalized(*(ln for ln, _ in normed))
    T0, T1, T2 = (T for _, T in normed)
    out = np.einsum("mi,ab,mbc,dc->iad", T0, np.linalg.inv(T1), Tn, np.linalg.inv(T2))
    return out / np.linalg.norm(out)


def _left_null_columns(Tn: np.ndarray, what: str) -> np.ndarray:
    """``(3, 3)`` matrix whose column ``i`` is the unit left null vector of ``Tn[i]``."""
    cols = []
    for i, name in enumerate("EFG"):
        U, s, _ = np.linalg.svd(Tn[i])
        if not s[1] > RANK2_TOL * s[0]:
            raise DegenerateError(
                f"{what}: {name} has rank below 2 (singular values {s[0]:.3g}, {s[1]:.3g}), so its null vector "
                "does not fix a column of Q (the special case 000 section 8 leaves to its reference [14])"
            )
        cols.append(U[:, 2])
    return np.column_stack(cols)


def fundamental_from_lines(n0, n1, n2) -> np.ndarray:
    """``Q01`` from ``N >= 13`` line correspondences in three views (000 section 8, eqs. (30)-(33)).

    With ``E = r1 u^T - t s1^T`` (eq. (32)), ``E^T (t x r1) = 0``: the left null
    vectors of ``E``, ``F``, ``G`` are the columns ``t x r_i`` of
    ``Q01 = [t]_x (r1, r2, r3)`` up to individual scales. Solving again with
    views 0 and 1 interchanged gives ``Q10`` up to column scales, i.e. the rows
    of ``Q01 = Q10^T`` up to scales; the six scales follow from
    ``C_ij x_j = D_ji y_i`` (9 homogeneous equations) by least squares. All on
    lines normalised per image; rank 2 enforced as for points; normalisation
    undone (``Q = T1^T Qn T0``).

    Parameters
    ----------
    n0, n1, n2 : (N, 3) arrays
        Homogeneous image lines; row ``j`` of each the same space line.

    Returns
    -------
    Q01 : (3, 3) array
        ``u1^T Q01 u0 = 0`` (maps view 0 to view 1); rank 2, unit Frobenius
        norm, entry of largest magnitude positive. Call with the views
        permuted for another pair (``fundamental_from_lines(n0, n2, n1)`` is
        ``Q02``).

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 13 lines.
    InputError
        Bad shapes or entries.
    DegenerateError
        A rank-deficient system, or ``E``, ``F`` or ``G`` of rank below 2.
    """
    views = _check_views(n0, n1, n2)
    (l0, T0), (l1, T1), (l2, _) = (_line_normalization(v, f"n{k}") for k, v in enumerate(views))
    C = _left_null_columns(_tensor_normalized(l0, l1, l2), "Q01")  # columns of Q01 up to scale
    D = _left_null_columns(_tensor_normalized(l1, l0, l2), "Q10")  # columns of Q10 = rows of Q01
    # Q01[i, j] = C[i, j] x[j] = D[j, i] y[i]: unknowns (x0, x1, x2, y0, y1, y2).
    A = np.zeros((9, 6))
    for i in range(3):
        for j in range(3):
            A[3 * i + j, j] = C[i, j]
            A[3 * i + j, 3 + i] = -D[j, i]
    xy = null_vector(A, "Q01 column scales (000 section 8)", 5)
    Qn = 0.5 * (C * xy[:3] + xy[3:, None] * D.T)
    U, s, Vt = np.linalg.svd(Qn)
    Qn = (U * np.array([s[0], s[1], 0.0])) @ Vt
    Q = T1.T @ Qn @ T0
    Q = Q / np.linalg.norm(Q)
    return Q * np.sign(Q.flat[np.argmax(np.abs(Q))])
