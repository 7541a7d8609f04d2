"""Cameras and fundamental matrices from a trifocal tensor, and their
Levenberg-Marquardt refinement (001 sections 9 and 11.1).

The cameras are ``P1 = (I | 0)``, ``P2 = (A | a4)``, ``P3 = (B | b4)`` with
``T_i = a_i b4^T - a4 b_i^T`` (see :mod:`stereo.geometry.trifocal`); they are
determined up to the projective maps fixing ``P1``,
``(A, B) -> (A + a4 v^T, B + b4 v^T)`` and scales.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from stereo.errors import DegenerateError, InputError
from stereo.geometry.cameras import fundamental_from_cameras
from stereo.geometry.checks import as_matrix
from stereo.geometry.lines import lines_through, point_line_distance
from stereo.geometry.normalize import normalizing_transform, skew, to_homogeneous
from stereo.geometry.trifocal import (
    as_tensor,
    camera_map,
    finite_points,
    parse_matches,
    trifocal_epipoles,
)

#: Smallest ratio of a camera's third to first singular value accepted as rank 3.
CAMERA_RANK_TOL = 1e-9


def _check_rank(P: np.ndarray, name: str) -> None:
    sv = np.linalg.svd(P, compute_uv=False)
    if not sv[2] > CAMERA_RANK_TOL * sv[0]:
        raise DegenerateError(
            f"{name}: the camera retrieved from T has rank below 3; the tensor is degenerate "
            "(001 section 9 needs cameras with distinct centres)"
        )


def _balance(T: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """``T`` in images rescaled by ``H_k = diag(1, 1, h_k)``, and the ``H_k``.

    In pixel coordinates the entries of ``T`` (and of its cameras) that go with
    the third homogeneous coordinate of each image differ from the others by
    about the image size, and a least-squares fit keeps only absolute
    precision: cameras so found reproject to ~1e-8 px. ``h_k`` equalises the
    norms of the slices of ``T`` along image ``k``'s index (a data-free stand-in
    for 001 section 5's scaling, which needs the matches); with it they
    reproject to ~1e-12 px. ``Tn = T h2_j h3_k / h1_i`` is the tensor for the
    image points ``H_k x`` (the rule of :func:`~stereo.geometry.trifocal._denormalise`).
    """
    def rms(a, b):
        return np.sqrt((np.linalg.norm(a) ** 2 + np.linalg.norm(b) ** 2) / 2)

    with np.errstate(divide="ignore", invalid="ignore"):
        h = [
            np.linalg.norm(T[2]) / rms(T[0], T[1]),
            rms(T[:, 0], T[:, 1]) / np.linalg.norm(T[:, 2]),
            rms(T[:, :, 0], T[:, :, 1]) / np.linalg.norm(T[:, :, 2]),
        ]
    h = [v if np.isfinite(v) and v > 0 else 1.0 for v in h]
    d = [np.array([1.0, 1.0, v]) for v in h]
    Tn = np.einsum("ijk,i,j,k->ijk", T, 1.0 / d[0], d[1], d[2])
    return Tn / np.linalg.norm(Tn), [np.diag(v) for v in d]


def cameras_from_trifocal(T, method: str = "linear") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera matrices ``(P1, P2, P3)`` with ``P1 = (I | 0)`` from a tensor
    (001 section 9).

    Parameters
    ----------
    T : (3, 3, 3) array
    method : {"linear", "closed_form"}
        ``"linear"``: with the epipoles ``a4``, ``b4`` known, eq. (4) is linear in
        ``A`` and ``B``; its least-squares solution of least norm (the
        ``v``-freedom of the module docstring makes it unique only up to that)
        is taken. For a tensor of the exact form of eq. (4), such as
        :func:`~stereo.geometry.trifocal.trifocal_from_matches` returns with
        ``recompute=True``, this reproduces it exactly. ``"closed_form"``:
        eq. (21), ``A = ((I - a4 a4^T) T_i b4)_i``, ``B = (-T_i^T a4)_i``, kept
        for comparison. 001 calls it unstable; checked (tests), it is the same
        least-squares solution of eq. (4) in the gauge ``a_i . a4 = 0`` (set the
        derivatives of ``||T_i - a_i b4^T + a4 b_i^T||^2`` to zero with unit
        ``a4``, ``b4``), so both methods give the same cameras. What is stable
        is the recomputation method: fit to a noisy tensor, either transfers
        points several times worse than ``recompute=True`` (11 px against
        1.5 px RMS with 1 px noise on 30 points, in the tests).
        Both run on the balanced tensor of :func:`_balance`.

    Returns
    -------
    P1, P2, P3 : 3x4 arrays
        ``P2``, ``P3`` of unit Frobenius norm.
    """
    Tn, H = _balance(as_tensor(T))
    a4, b4 = trifocal_epipoles(Tn)
    if method == "linear":
        m = np.linalg.lstsq(camera_map(a4, b4), Tn.ravel(), rcond=None)[0]
        A, B = m[:9].reshape(3, 3), m[9:].reshape(3, 3)
    elif method == "closed_form":
        A = (np.eye(3) - np.outer(a4, a4)) @ np.einsum("ijk,k->ji", Tn, b4)
        B = -np.einsum("ijk,j->ki", Tn, a4)
    else:
        raise InputError(f"method: expected 'linear' or 'closed_form', got {method!r}")
    # Back to pixels: P_k = H_k^-1 Pn_k G^-1 with G = diag(H1^-1, 1), so P1 = (I | 0).
    G_inv = np.eye(4)
    G_inv[:3, :3] = H[0]
    P2 = np.linalg.solve(H[1], np.column_stack([A, a4])) @ G_inv
    P3 = np.linalg.solve(H[2], np.column_stack([B, b4])) @ G_inv
    _check_rank(P2, "P2")
    _check_rank(P3, "P3")
    return np.eye(3, 4), P2 / np.linalg.norm(P2), P3 / np.linalg.norm(P3)


def fundamental_from_trifocal(T) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fundamental matrices ``(Q12, Q13, Q23)`` of the three image pairs
    (001 abstract and section 12), ``u_j^T Q_ij u_i = 0``, through the cameras of
    :func:`cameras_from_trifocal` (for ``Q12`` this equals ``[a4]_x A``, for ``Q13``
    ``[b4]_x B``)."""
    P1, P2, P3 = cameras_from_trifocal(T)
    return fundamental_from_cameras(P1, P2), fundamental_from_cameras(P1, P3), fundamental_from_cameras(P2, P3)


def _canonical_frame(cameras, name: str = "cameras") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three 3x4 cameras with ``P1`` a multiple of ``(I | 0)`` (scaled to it)."""
    if len(cameras) != 3:
        raise InputError(f"{name}: expected three camera matrices (P1, P2, P3), got {len(cameras)}")
    P1, P2, P3 = (as_matrix(P, (3, 4), f"P{k + 1}") for k, P in enumerate(cameras))
    scale = P1[0, 0]
    if scale == 0 or not np.allclose(P1 / scale, np.eye(3, 4), atol=1e-9):
        raise InputError("P1: expected a multiple of (I | 0), as cameras_from_trifocal returns")
    return np.eye(3, 4), P2, P3


def _tensor_of(P2: np.ndarray, P3: np.ndarray) -> np.ndarray:
    """Eq. (4) (corrected) for ``P1 = (I | 0)``."""
    return np.einsum("ji,k->ijk", P2[:, :3], P3[:, 3]) - np.einsum("j,ki->ijk", P2[:, 3], P3[:, :3])


def _gauge_complement(P2: np.ndarray, P3: np.ndarray) -> np.ndarray:
    """An orthonormal ``24 x 18`` basis across the gauge directions at ``(P2, P3)``."""
    gauge = np.zeros((6, 2, 3, 4))
    gauge[0, 0], gauge[1, 1] = P2, P3
    for i in range(3):
        gauge[2 + i, 0, :, i] = P2[:, 3]
        gauge[2 + i, 1, :, i] = P3[:, 3]
    gauge[5, 0, :, 3], gauge[5, 1, :, 3] = P2[:, 3], P3[:, 3]
    U = np.linalg.svd(gauge.reshape(6, 24).T)[0]
    return U[:, 6:]


def refine_cameras(cameras, points=None, lines=None, *, max_nfev: int = 200):
    """Levenberg-Marquardt refinement of the 24 entries of ``P2``, ``P3``
    (001 section 11.1).

    The first image carries the error: the lines of images 2 and 3 and the
    points of images 1 and 2 are taken as exact, the tensor is formed from the
    varying cameras by eq. (4), and the sum of squares of (a) the distances of
    the first image's line end points from the transferred lines (eq. (5)) and
    (b) the distances of the third image's points from the transferred points
    (eq. (13), with the line through ``u2`` perpendicular to its epipolar line)
    is minimised, in pixels. One term is added to the paper's: (c) the
    distance of each ``u2`` from the epipolar line of ``u1``. Transfer uses
    ``u2`` only along its epipolar line, so without (c) nothing measures the
    first two images' epipolar geometry from the points; on noisy point-only
    scenes the cameras then drifted, to a rank-deficient ``P2`` in one of six.
    The optimisation runs in each image's normalised coordinates (001
    section 5) with ``scipy.optimize.least_squares``
    (MINPACK's LM where there are at least 18 residuals, else trust region),
    over the 18 directions of the 24 entries that change the tensor.

    Parameters
    ----------
    cameras : (P1, P2, P3)
        Initial cameras, ``P1`` a multiple of ``(I | 0)`` (from
        :func:`cameras_from_trifocal`).
    points, lines
        The matches, as for :func:`~stereo.geometry.trifocal.trifocal_from_matches`.
    max_nfev : int
        Cap on residual evaluations (Jacobian ones aside). Tens are typical;
        with 2 px noise on 15 lines one run in five hundred crawls on for
        thousands, for a gain below 0.1 %, which the cap stops.

    Returns
    -------
    P1, P2, P3 : 3x4 arrays
        ``P1 = (I | 0)``; ``P2``, ``P3`` of unit norm.
    """
    _, P2, P3 = _canonical_frame(cameras)
    uv, ends = parse_matches(points, lines)
    H = [normalizing_transform(finite_points(u, e)) for u, e in zip(uv, ends)]
    scale = [h[0, 0] for h in H]  # pixels per normalised unit is 1 / scale
    # P1 G = H1 (I | 0) G = (I | 0) for G = diag(H1^-1, 1).
    G = np.eye(4)
    G[:3, :3] = np.linalg.inv(H[0])
    Pn2, Pn3 = H[1] @ P2 @ G, H[2] @ P3 @ G
    Pn2, Pn3 = Pn2 / np.linalg.norm(Pn2), Pn3 / np.linalg.norm(Pn3)
    ends1 = ends[0] @ H[0].T
    l2 = lines_through(ends[1] @ H[1].T, "seg2")
    l3 = lines_through(ends[2] @ H[2].T, "seg3")
    x1 = to_homogeneous(uv[0]) @ H[0].T
    x2 = to_homogeneous(uv[1]) @ H[1].T
    u3 = (to_homogeneous(uv[2]) @ H[2].T)[:, :2]

    def residuals(p: np.ndarray) -> np.ndarray:
        M2, M3 = p[:12].reshape(3, 4), p[12:].reshape(3, 4)
        T = _tensor_of(M2, M3)
        lt = np.einsum("ijk,lj,lk->li", T, l2, l3)
        lt = lt / np.hypot(lt[:, 0], lt[:, 1]).clip(min=1e-300)[:, None]
        r_lines = point_line_distance(lt[:, None, :], ends1).ravel() / scale[0]
        epi = x1 @ (skew(M2[:, 3]) @ M2[:, :3]).T
        ab = np.hypot(epi[:, 0], epi[:, 1]).clip(min=1e-300)
        r_epi = np.einsum("nj,nj->n", epi, x2) / ab / scale[1]
        perp = np.stack([epi[:, 1], -epi[:, 0], epi[:, 0] * x2[:, 1] - epi[:, 1] * x2[:, 0]], axis=1)
        x3 = np.einsum("ijk,ni,nj->nk", T, x1, perp)
        r_points = (x3[:, :2] / x3[:, 2:] - u3).ravel() / scale[2]
        return np.concatenate([r_lines, r_epi, r_points])

    p0 = np.concatenate([Pn2.ravel(), Pn3.ravel()])
    # The 24 entries vary in the 18 directions across the 6 that leave every
    # residual unchanged (the scales of P2 and P3, the map (A, B) -> (A + a4 v^T,
    # B + b4 v^T), the scale of the last columns): a full-rank Jacobian makes
    # LM converge in tens of steps instead of hundreds.
    step = _gauge_complement(Pn2, Pn3)

    def reduced(q: np.ndarray) -> np.ndarray:
        return residuals(p0 + step @ q)

    n_res = 2 * len(ends1) + 3 * len(x1)
    method = "lm" if n_res >= step.shape[1] else "trf"
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        fit = least_squares(reduced, np.zeros(step.shape[1]), method=method, max_nfev=max_nfev)
    p = p0 + step @ fit.x
    if not np.all(np.isfinite(p)):
        raise DegenerateError("refine_cameras: the refinement diverged (non-finite cameras)")
    M2, M3 = p[:12].reshape(3, 4), p[12:].reshape(3, 4)
    Ginv = np.linalg.inv(G)
    P2 = np.linalg.solve(H[1], M2) @ Ginv
    P3 = np.linalg.solve(H[2], M3) @ Ginv
    _check_rank(P2, "P2")
    _check_rank(P3, "P3")
    return np.eye(3, 4), P2 / np.linalg.norm(P2), P3 / np.linalg.norm(P3)
