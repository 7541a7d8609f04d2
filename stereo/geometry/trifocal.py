"""The trifocal tensor: its estimation from matched points and lines, its
epipoles and the transfer of points and lines (001 sections 4-9).

``T`` is a ``(3, 3, 3)`` array with ``T[i]`` the paper's ``T_i`` and
``T[i, j, k] = T_ijk``. For cameras ``P1 = (I | 0)``, ``P2 = (A | a4)``,
``P3 = (B | b4)`` with columns ``a_i``, ``b_i``:

    T_i = a_i b4^T - a4 b_i^T.

001 eq. (4) prints ``a_1 b_4^T - a_4 b_1^T`` for every ``i``, a misprint: the
derivation above it (eq. (3)) and eq. (17) give ``a_i``, ``b_i``, and only this
form satisfies the line transfer (5) on synthetic scenes (tested). A line
``l1`` of the first image is transferred from ``l2``, ``l3`` by eq. (5),
``l1_i = l2^T T_i l3``; a point by eq. (13), which with eq. (18)
(``alpha_ijk = -T_kij``, confirmed numerically) reads
``u3_k ~ sum_ij u1_i l2_j T_ijk`` for any line ``l2`` through ``u2``. The three
expressions of eq. (13) are the three rows of ``[u2]_x`` as ``l2``; each fails
when its line is the epipolar line of ``u1`` (the first, a vertical line,
fails for nearly vertical epipolar lines), so :func:`transfer_point` uses the
line through ``u2`` perpendicular to the epipolar line, a combination of the
three. The overall sign and scale of ``T`` are immaterial.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.checks import as_matrix, as_points, null_vector
from stereo.geometry.lines import (
    as_lines,
    as_segments,
    lines_through,
    point_line_distance,
)
from stereo.geometry.normalize import (
    apply_transform,
    normalizing_transform,
    skew,
    to_homogeneous,
)

#: Equations needed: 27 entries up to scale (001 section 7: 2 #lines + 4 #points >= 26).
EQUATIONS_NEEDED = 26
#: The stopping rule of 001 section 8: stop once sum_j (|W_j^i / W_j^(i-1)| - 1)^2
#: falls below this. (The text says "continue as long as ... < 1e-8", which
#: would stop at once; "until" is meant.)
WEIGHT_TOL = 1e-8
#: Rank below which a T_i is treated as rank 1 in the epipole search, and below
#: which a stack of null vectors fails to fix an epipole (relative singular values).
RANK_TOL = 1e-9
#: A camera pair (A, B) given the epipoles has 18 entries; (A + a4 v^T, B + b4 v^T)
#: gives the same tensor for every v, so the tensors of eq. (4) span 15 dimensions.
CONSISTENT_DIM = 15


@dataclass(frozen=True)
class TrifocalEstimate:
    """A tensor estimated from matches, with the diagnostics of its iteration.

    Attributes
    ----------
    T : (3, 3, 3) array
        The tensor in pixel coordinates, unit Frobenius norm.
    iterations : int
        Re-weighted solutions computed (001 section 8); 0 without ``adaptive``.
    converged : bool
        Whether the stopping rule was met (always True without ``adaptive``).
    criterion : float
        The last value of ``sum_j (|W_j^i / W_j^(i-1)| - 1)^2``.
    residual : float
        RMS geometric residual in pixels over the distances of the first
        image's line end points from the transferred lines (eq. (5)) and the
        point transfer errors in the third image (eq. (13)).
    """

    T: np.ndarray
    iterations: int
    converged: bool
    criterion: float
    residual: float


@dataclass(frozen=True)
class _System:
    """The matches of one estimation in normalised coordinates."""

    H: tuple[np.ndarray, np.ndarray, np.ndarray]  # per-image normalising similarities
    x: tuple[np.ndarray, np.ndarray, np.ndarray]  # (N, 3) homogeneous points
    ends1: np.ndarray  # (L, 2, 3) end points in the first image
    l2: np.ndarray  # (L, 3) normalised lines in the second image
    l3: np.ndarray  # (L, 3) normalised lines in the third image
    rows: np.ndarray  # indices 0, 1 (eq. (14)) or 0, 1, 2 (all nine) of [u]_x


def parse_matches(points, lines):
    """``(uv1, uv2, uv3)`` as (N, 2) arrays and ``(seg1, seg2, seg3)`` as (L, 2, 3)."""
    if points is None or all(p is None or np.size(p) == 0 for p in points):
        uv = tuple(np.zeros((0, 2)) for _ in range(3))
    else:
        if len(points) != 3:
            raise InputError(f"points: expected three arrays (uv1, uv2, uv3), got {len(points)}")
        uv = tuple(as_points(p, f"uv{k + 1}") for k, p in enumerate(points))
        if len({len(u) for u in uv}) != 1:
            raise InputError(f"uv1, uv2, uv3: expected the same number of points, got {[len(u) for u in uv]}")
    if lines is None:
        ends = tuple(np.zeros((0, 2, 3)) for _ in range(3))
    else:
        if len(lines) != 3:
            raise InputError(f"lines: expected three arrays (seg1, seg2, seg3), got {len(lines)}")
        ends = tuple(as_segments(s, f"seg{k + 1}") for k, s in enumerate(lines))
        if len({len(e) for e in ends}) != 1:
            raise InputError(f"seg1, seg2, seg3: expected the same number of lines, got {[len(e) for e in ends]}")
    n, m = len(uv[0]), len(ends[0])
    if 2 * m + 4 * n < EQUATIONS_NEEDED:
        raise NotEnoughMatchesError(
            f"trifocal tensor: 2 #lines + 4 #points >= {EQUATIONS_NEEDED} is needed (e.g. 13 lines or 7 points), "
            f"got 2*{m} + 4*{n} = {2 * m + 4 * n}"
        )
    return uv, ends


def finite_points(uv: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """All finite image points of one view: the points and the finite end points."""
    flat = ends.reshape(-1, 3)
    w = flat[:, 2]
    finite = np.abs(w) > 1e-12 * np.linalg.norm(flat, axis=1)
    return np.vstack([uv, flat[finite, :2] / w[finite, None]])


def _normalise(uv, ends, rows) -> _System:
    """001 section 5 and section 12 step 1: per image, the similarity moving the
    centroid of all its coordinates to the origin and their mean distance to
    sqrt(2) (the package's convention; the paper's "range about [-1, 1]");
    then the lines of images 2 and 3 from their end points, normalised (step 2)."""
    H = tuple(normalizing_transform(finite_points(u, e)) for u, e in zip(uv, ends))
    x = tuple(to_homogeneous(apply_transform(h, u)) for h, u in zip(H, uv))
    ends_n = tuple(e @ h.T for h, e in zip(H, ends))
    lines_through(ends_n[0], "seg1")  # refuses coincident end points in the first image too
    return _System(H, x, ends_n[0], lines_through(ends_n[1], "seg2"), lines_through(ends_n[2], "seg3"), rows)


def _cross_rows(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Lines through each point: the selected rows of ``[x]_x``, (N, len(rows), 3).

    Row 0 is the horizontal line and row 1 the vertical line through the point
    (their ``(a, b)`` are unit vectors), row 2 the line through the origin.
    """
    z = np.zeros(len(x))
    u, v, w = x.T
    m = np.stack(
        [np.stack([z, -w, v], -1), np.stack([w, z, -u], -1), np.stack([-v, u, z], -1)], axis=1
    )
    return m[:, rows]


def _design(s: _System, l2_point: np.ndarray | None = None) -> np.ndarray:
    """The linear equations in the 27 entries ``T_ijk`` (C order), one a row.

    Lines, eq. (6): ``u^T (l2^T T_i l3)_i = 0`` for both end points ``u`` of the
    first image. Points, eq. (14): ``sum_ijk u1_i l2_j l3_k T_ijk = 0`` for
    lines ``l2`` through ``u2`` and ``l3`` through ``u3``, which is eq. (14)
    rewritten with ``alpha_ijk = -T_kij`` (eq. (18)). With ``l2_point`` None the
    lines are rows of ``[u2]_x`` and ``[u3]_x``: rows 0 and 1 give the four
    equations of eq. (14) ("those involving both w' and w''"), all three rows the
    nine of eq. (15). Otherwise ``l2_point`` (N, 2, 3) gives each point's two
    lines through ``u2`` (see :func:`_weights`). Checked against synthetic truth:
    the third line of eq. (14) as printed drops the trailing ``u`` on its
    right-hand side.
    """
    line_rows = np.einsum("lei,lj,lk->leijk", s.ends1, s.l2, s.l3).reshape(-1, 27)
    c2 = _cross_rows(s.x[1], s.rows) if l2_point is None else l2_point
    c3 = _cross_rows(s.x[2], s.rows)
    point_rows = np.einsum("ni,naj,nbk->nabijk", s.x[0], c2, c3).reshape(-1, 27)
    return np.vstack([line_rows, point_rows])


def _safe_inverse(d: np.ndarray) -> np.ndarray:
    """``1 / |d|`` with the smallest ``|d|`` floored, so no weight is infinite."""
    mag = np.abs(d)
    floor = 1e-12 * (mag.max() if mag.size and mag.max() > 0 else 1.0)
    return 1.0 / np.maximum(mag, floor)


def _weights(T: np.ndarray, s: _System) -> tuple[np.ndarray, np.ndarray]:
    """The adaptive weights of 001 section 8, one per row of :func:`_design`,
    and the lines through each ``u2`` they go with.

    Lines, eq. (19): ``W = 1 / sqrt(lambda^2 + mu^2)`` of the transferred line,
    which turns each row of eq. (6) into the distance of the end point from it.

    Points, eq. (20): ``W = 1 / x3_3``, ``x3 = sum_ij u1_i l2_j T_ij.`` the point
    transferred with the row's line ``l2``, turns a row into a coordinate
    difference in the third image. With the paper's lines (horizontal and
    vertical through ``u2``) this breaks down whenever one of them is close to
    the epipolar line of ``u1`` (then ``x3`` is nearly zero and its weight
    huge): on scenes of ``tests/conftest.py`` with 0.5 px noise it took the
    transfer error from 0.9 px to 2.4 px on average and above 5 px in one scene
    in five. So each point's pair of lines is turned within the pencil through
    ``u2`` (which leaves the unweighted equations' span and sum of squares
    unchanged) to the line ``l_perp`` best conditioned for transfer (largest
    ``|x3|``, perpendicular to the epipolar line) and the one along the
    epipolar line, ``l_par``. The ``l_perp`` rows get eq. (20). The ``l_par``
    rows measure how far ``u2`` is from its epipolar line: moving ``u2`` by
    ``d`` across it changes them by ``-d p . l3`` with ``p_k = sum_i u1_i T_i3k``,
    so both get ``W = 1 / ||(p . l3)_rows||`` and together weigh ``d^2``. Each
    row is thus divided by its derivative in the image coordinate it measures,
    as eqs. (19) and (20) are. The sign is dropped: the stopping rule uses
    ``|W^i / W^(i-1)|``.

    Returns
    -------
    W : (rows,) array
    l2_point : (N, 2, 3) array
        ``l_perp`` and ``l_par`` of each point.
    """
    lt = np.einsum("ijk,lj,lk->li", T, s.l2, s.l3)
    w_lines = np.repeat(_safe_inverse(np.hypot(lt[:, 0], lt[:, 1])), 2)
    pencil = _cross_rows(s.x[1], np.arange(2))  # (N, 2, 3), unit (a, b)
    x3 = np.einsum("ijk,ni,naj->nak", T, s.x[0], pencil)
    turn = np.linalg.svd(x3)[0]  # (N, 2, 2): columns to the largest, smallest |x3|
    l2_point = np.einsum("nab,naj->nbj", turn, pencil)
    x3_perp = np.einsum("ijk,ni,nj->nk", T, s.x[0], l2_point[:, 0])
    p = np.einsum("ik,ni->nk", T[:, 2, :], s.x[0])
    p_l3 = np.einsum("nk,nbk->nb", p, _cross_rows(s.x[2], s.rows))
    n_b = len(s.rows)
    w_perp = np.repeat(_safe_inverse(x3_perp[:, 2])[:, None], n_b, axis=1)
    w_par = np.repeat(_safe_inverse(np.linalg.norm(p_l3, axis=1))[:, None], n_b, axis=1)
    w_points = np.stack([w_perp, w_par], axis=1).ravel()
    return np.concatenate([w_lines, w_points]), l2_point


def camera_map(a4: np.ndarray, b4: np.ndarray) -> np.ndarray:
    """The ``27 x 18`` matrix taking ``(A.ravel(), B.ravel())`` to ``T.ravel()``
    by eq. (4) (as corrected): ``T_ijk = A_ji b4_k - a4_j B_ki`` (eq. (17))."""
    eye = np.eye(3)
    ea = np.einsum("jp,iq,k->ijkpq", eye, eye, b4).reshape(27, 9)
    eb = -np.einsum("j,kp,iq->ijkpq", a4, eye, eye).reshape(27, 9)
    return np.hstack([ea, eb])


def _smallest_right_vector(M: np.ndarray) -> np.ndarray:
    return np.linalg.svd(M)[2][-1]


def _iterate(s: _System, basis: np.ndarray, adaptive: bool, max_iterations: int, state=None):
    """Minimise ``||diag(W) C basis t||`` over unit ``t``, ``T = basis t``,
    re-weighting by 001 section 8 until the stopping rule holds.

    ``state`` is ``(W, l2_point)`` of an earlier stage, or None for the
    unweighted start (``W_0 = 1``, the paper's rows).
    """
    if state is None:
        C = _design(s)
        W = np.ones(len(C))
    else:
        W, l2_point = state
        C = _design(s, l2_point)
    T = (basis @ _smallest_right_vector(W[:, None] * C @ basis)).reshape(3, 3, 3)
    iterations, criterion, converged = 0, 0.0, not adaptive
    while adaptive and iterations < max_iterations:
        W_new, l2_point = _weights(T, s)
        if len(W) != len(W_new):  # from the nine trilinearities to two lines through u2
            W = np.ones(len(W_new))
        criterion = float(np.sum((W_new / W - 1.0) ** 2))
        W = W_new
        state = (W, l2_point)
        if criterion < WEIGHT_TOL:
            converged = True
            break
        C = _design(s, l2_point)
        T = (basis @ _smallest_right_vector(W[:, None] * C @ basis)).reshape(3, 3, 3)
        iterations += 1
    return T, state, iterations, converged, criterion


def _denormalise(Tn: np.ndarray, H) -> np.ndarray:
    """Undo the image normalisation (001 section 12 step 11).

    Lines map as ``l = H^T l_n``, so ``l1 = H1^T (l2n^T Tn_r l3n)_r`` gives
    ``T_i = sum_r H1_ri H2^-1 Tn_r H3^-T``.
    """
    T = np.einsum("ri,jb,rbc,kc->ijk", H[0], np.linalg.inv(H[1]), Tn, np.linalg.inv(H[2]))
    return T / np.linalg.norm(T)


def trifocal_estimate_from_matches(
    points=None,
    lines=None,
    *,
    all_trilinearities: bool = False,
    adaptive: bool = True,
    recompute: bool = True,
    max_iterations: int = 10,
) -> TrifocalEstimate:
    """The trifocal tensor from matched points and lines, with diagnostics
    (001 section 12 steps 1-8).

    Parameters
    ----------
    points : (uv1, uv2, uv3), each (N, 2) array, or None
        Matched points of the three images.
    lines : (seg1, seg2, seg3), each (L, 2, 2) or (L, 2, 3) array, or None
        Matched lines, each by two end points (the end points need not
        correspond between images); homogeneous weighted end points such as
        :func:`~stereo.geometry.lines.line_from_points` gives stand for lines
        fitted to many points (001 appendix).
    all_trilinearities : bool
        Use all nine trilinearities per point (eq. (15)) instead of the four
        independent ones of eq. (14) in the unweighted solution, and all three
        lines through ``u3`` (six equations) in the weighted ones.
    adaptive : bool
        Re-weight the equations by eqs. (19)-(20) and solve again until the
        stopping rule of 001 section 8 holds (at most ``max_iterations``).
    recompute : bool
        Then find the epipoles (section 9) and solve the same weighted equations
        again for ``A``, ``B`` with the epipoles fixed (the recomputation
        method), so that ``T`` has exactly the form of eq. (4) and its cameras
        (:func:`~stereo.geometry.trifocal_cameras.cameras_from_trifocal`) are exact.
    max_iterations : int
        Cap on the re-weighted solutions of each stage.

    Raises
    ------
    NotEnoughMatchesError
        ``2 #lines + 4 #points < 26``.
    DegenerateError
        Lines with coincident end points, a rank-deficient system (coplanar or
        otherwise critical scene), or a tensor whose epipoles are undetermined.
    """
    rows = np.arange(3) if all_trilinearities else np.arange(2)
    uv, ends = parse_matches(points, lines)
    s = _normalise(uv, ends, rows)
    # The unweighted system must have the rank the 26 equations need.
    null_vector(_design(s), "trifocal tensor: the point and line equations", EQUATIONS_NEEDED)
    Tn, state, iterations, converged, criterion = _iterate(s, np.eye(27), adaptive, max_iterations)
    if recompute:
        a4, b4 = trifocal_epipoles(Tn)
        basis = np.linalg.svd(camera_map(a4, b4))[0][:, :CONSISTENT_DIM]
        Tn, _, it2, converged_2, criterion = _iterate(s, basis, adaptive, max_iterations, state)
        iterations += it2
        converged = converged and converged_2
    T = _denormalise(Tn, s.H)
    residual = _pixel_residual(T, uv, ends)
    return TrifocalEstimate(T, iterations, converged, criterion, residual)


def _pixel_residual(T: np.ndarray, uv, ends) -> float:
    """RMS of the first-image end-point distances from the transferred lines and
    of the third-image point transfer errors, in pixels."""
    errs = []
    if len(ends[0]):
        l1 = transfer_line(T, lines_through(ends[1], "seg2"), lines_through(ends[2], "seg3"))
        errs.append(point_line_distance(l1[:, None, :], ends[0]).ravel())
    if len(uv[0]):
        with np.errstate(invalid="ignore", divide="ignore"):
            errs.append(np.linalg.norm(transfer_point(T, uv[0], uv[1]) - uv[2], axis=1))
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e**2)))


def trifocal_from_matches(
    points=None,
    lines=None,
    *,
    all_trilinearities: bool = False,
    adaptive: bool = True,
    recompute: bool = True,
    max_iterations: int = 10,
) -> np.ndarray:
    """The trifocal tensor ``T`` (3, 3, 3) from matched points and lines in
    three images, ``T[i]`` the paper's ``T_i`` (001 eqs. (5), (6), (14), (18),
    section 8; see :func:`trifocal_estimate_from_matches` for the parameters).

    Solvable once ``2 #lines + 4 #points >= 26`` (13 lines, 7 points, or a mix).
    """
    return trifocal_estimate_from_matches(
        points,
        lines,
        all_trilinearities=all_trilinearities,
        adaptive=adaptive,
        recompute=recompute,
        max_iterations=max_iterations,
    ).T


def as_tensor(T) -> np.ndarray:
    """``T`` as a finite, non-zero (3, 3, 3) float array."""
    arr = np.asarray(T, dtype=float)
    if arr.shape != (3, 3, 3):
        raise InputError(f"T: expected a (3, 3, 3) trifocal tensor, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError("T: has NaN or infinite entries")
    if not np.any(arr):
        raise DegenerateError("T: is the zero tensor")
    return arr


def trifocal_from_cameras(P1, P2, P3) -> np.ndarray:
    """The tensor of three cameras, unit Frobenius norm (001 eq. (4), corrected).

    The cameras need not be in the form ``P1 = (I | 0)``: a 4x4 ``G`` with
    ``P1 G = (I | 0)`` (``G`` the inverse of ``P1`` stacked on its centre)
    brings them there, and ``T_i = a_i b4^T - a4 b_i^T`` for
    ``P2 G = (A | a4)``, ``P3 G = (B | b4)``.
    """
    P1, P2, P3 = (as_matrix(P, (3, 4), f"P{k + 1}") for k, P in enumerate((P1, P2, P3)))
    centre = null_vector(P1, "P1: the camera matrix", 3)
    G = np.linalg.inv(np.vstack([P1, centre]))
    M2, M3 = P2 @ G, P3 @ G
    A, a4, B, b4 = M2[:, :3], M2[:, 3], M3[:, :3], M3[:, 3]
    T = np.einsum("ji,k->ijk", A, b4) - np.einsum("j,ki->ijk", a4, B)
    norm = np.linalg.norm(T)
    if not norm > 0:
        raise DegenerateError("P1, P2, P3: the cameras give a zero tensor (coincident camera centres)")
    return T / norm


def _common_normal(vectors: list[np.ndarray], what: str) -> np.ndarray:
    """The unit vector most nearly orthogonal to all ``vectors`` (section 9)."""
    stack = np.vstack(vectors)
    _, sv, vt = np.linalg.svd(stack)
    if len(sv) < 2 or not sv[1] > RANK_TOL * sv[0]:
        raise DegenerateError(
            f"T: the {what} null spaces of T_1, T_2, T_3 span fewer than 2 dimensions, so the epipole "
            "is undetermined (001 section 9); the tensor does not come from three cameras with distinct centres"
        )
    return vt[-1]


def trifocal_epipoles(T) -> tuple[np.ndarray, np.ndarray]:
    """The epipoles ``a4``, ``b4`` (unit 3-vectors): the images of the first
    camera's centre in the second and third images (001 section 9).

    ``(a4 x a_i)^T T_i = 0`` and ``T_i (b4 x b_i) = 0``, so ``a4`` is the common
    normal of the left null vectors of the ``T_i`` and ``b4`` of the right ones.
    A ``T_i`` of rank 1 contributes its whole 2-dimensional null space and a
    zero ``T_i`` nothing; the epipole is undetermined (DegenerateError) when the
    null vectors span fewer than two dimensions.
    """
    T = as_tensor(T)
    U, sv, Vt = np.linalg.svd(T)  # batched over the three T_i
    scale = sv[:, 0].max()
    left, right = [], []
    for i in range(3):
        if not sv[i, 0] > RANK_TOL * scale:
            continue
        first = 1 if sv[i, 1] <= RANK_TOL * scale else 2
        left.extend(U[i][:, first:].T)
        right.extend(Vt[i][first:])
    return _common_normal(left, "left"), _common_normal(right, "right")


def fundamental_12(T) -> np.ndarray:
    """``Q12`` (image 1 to image 2) straight from the tensor:
    ``[a4]_x (T_1 b4, T_2 b4, T_3 b4)``, which is ``[a4]_x A`` up to scale since
    ``T_i b4 = a_i - a4 (b_i . b4)`` for unit ``b4``."""
    T = as_tensor(T)
    a4, b4 = trifocal_epipoles(T)
    Q = skew(a4) @ np.einsum("ijk,k->ji", T, b4)
    return Q / np.linalg.norm(Q)


def transfer_point(T, uv1, uv2) -> np.ndarray:
    """Transfer matched points of images 1 and 2 to image 3 (001 eq. (13)).

    ``u3 ~ sum_ij u1_i l2_j T_ij.`` with ``l2`` the line through ``u2``
    perpendicular to the epipolar line ``Q12 u1``: the best-conditioned
    combination of the three expressions of eq. (13) (each of which fails for
    its own direction of epipolar line). Points whose transfer is undefined
    (``u1`` at the epipole of camera 2, the space point on the baseline of
    cameras 1 and 2) or at infinity get NaN.

    Returns
    -------
    (N, 2) array
        Points in the third image.
    """
    T = as_tensor(T)
    a = as_points(uv1, "uv1")
    b = as_points(uv2, "uv2")
    if len(a) != len(b):
        raise InputError(f"uv1 and uv2: expected the same number of points, got {len(a)} and {len(b)}")
    x1, x2 = to_homogeneous(a), to_homogeneous(b)
    epi = x1 @ fundamental_12(T).T  # (N, 3) epipolar lines in image 2
    perp = np.stack([epi[:, 1], -epi[:, 0], epi[:, 0] * x2[:, 1] - epi[:, 1] * x2[:, 0]], axis=1)
    x3 = np.einsum("ijk,ni,nj->nk", T, x1, perp)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = x3[:, :2] / x3[:, 2:]
    return np.where(np.isfinite(out), out, np.nan)


def transfer_line(T, l2, l3) -> np.ndarray:
    """Transfer matched lines of images 2 and 3 to image 1 (001 eq. (5)):
    ``l1_i = l2^T T_i l3``.

    ``l2``, ``l3`` are (L, 3) homogeneous lines or (L, 2, 2) end points.

    Returns
    -------
    (L, 3) array
        Lines in the first image, normalised to ``a^2 + b^2 = 1``.
    """
    T = as_tensor(T)
    m2, m3 = as_lines(l2, "l2"), as_lines(l3, "l3")
    if len(m2) != len(m3):
        raise InputError(f"l2 and l3: expected the same number of lines, got {len(m2)} and {len(m3)}")
    l1 = np.einsum("ijk,lj,lk->li", T, m2, m3)
    ab = np.hypot(l1[:, 0], l1[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        out = l1 / ab[:, None]
    return np.where(np.isfinite(out), out, np.nan)
