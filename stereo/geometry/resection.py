"""Camera resection: a projective camera from space points and their images.

Owns :func:`camera_from_points` (the robust direct linear transform of a
camera from six or more points of any projective frame),
:func:`camera_from_gcps` (the plain least-squares direct linear transform
of a camera from six or more ground control points in world coordinates)
and :func:`projective_cameras` (a realisation of ``Q`` in a frame well
conditioned for resecting further cameras in it). The three-view run
resects its third camera with them (002 section 4); ``stereo check-gcps``
resects each image's camera from the GCPs alone
(:mod:`stereo.gcpcheck.resection_opinion`).
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.cameras import cameras_from_fundamental
from stereo.geometry.checks import as_points, null_vector
from stereo.geometry.normalize import apply_transform, normalizing_transform, to_homogeneous
from stereo.geometry.projection import project
from stereo.robust import robust_sigma

# Least median of squares over RESECTION_SAMPLES minimal samples, then least
# squares on the points within RESECTION_SIGMAS robust sigmas (at least
# RESECTION_FLOOR_PX).
RESECTION_SAMPLES = 300
RESECTION_SIGMAS = 3.0
RESECTION_FLOOR_PX = 0.5


def _whitening(X: np.ndarray) -> np.ndarray:
    """The symmetric 4x4 ``G`` giving the homogeneous points ``X G`` (unit
    rows first) unit second moment: the DLT's conditioning in space."""
    Xu = X / np.linalg.norm(X, axis=1, keepdims=True)
    evals, evecs = np.linalg.eigh(Xu.T @ Xu / len(Xu))
    if not evals[0] > 1e-14 * evals[-1]:
        raise DegenerateError("space points: they lie in a plane, so no camera can be resected from them")
    return evecs @ np.diag(evals**-0.5) @ evecs.T


def _dlt_rows(Xw: np.ndarray, un: np.ndarray) -> np.ndarray:
    """The two DLT rows of each correspondence ``un ~ P Xw``, shape (..., 2, 12)."""
    zero = np.zeros_like(Xw)
    r1 = np.concatenate([Xw, zero, -un[..., :1] * Xw], axis=-1)
    r2 = np.concatenate([zero, Xw, -un[..., 1:] * Xw], axis=-1)
    return np.stack([r1, r2], axis=-2)


def camera_from_points(X: np.ndarray, uv: np.ndarray, seed: int = 0) -> np.ndarray:
    """A camera ``P`` (3, 4) with ``uv ~ P X`` from space points ``X`` (N, 4)
    of any projective frame and their image points ``uv`` (N, 2), robustly.

    The direct linear transform (the camera counterpart of 002 eq. (8):
    two equations ``C u = A``, ``C v = B`` a point, linear in the 12 entries
    of ``P``), in normalised image coordinates and a whitened frame of space;
    least median of squares over minimal samples of six points, then least
    squares on the points within :data:`RESECTION_SIGMAS` robust sigmas
    (at least :data:`RESECTION_FLOOR_PX`), three times. ``P`` has unit norm.
    """
    if len(X) < 6:
        raise NotEnoughMatchesError(f"resection: at least 6 points are needed, got {len(X)}")
    Tn = normalizing_transform(uv)
    un = apply_transform(Tn, uv)
    G = _whitening(X)
    Xw = X / np.linalg.norm(X, axis=1, keepdims=True) @ G
    rows = _dlt_rows(Xw, un)  # (N, 2, 12)
    rng = np.random.default_rng(seed)
    samples = np.array([rng.choice(len(X), 6, replace=False) for _ in range(RESECTION_SAMPLES)])
    systems = rows[samples].reshape(RESECTION_SAMPLES, 12, 12)
    hypotheses = np.linalg.svd(systems)[2][:, -1, :].reshape(-1, 3, 4)  # (S, 3, 4)
    x = hypotheses @ Xw.T  # (S, 3, N)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(x[:, :2] / x[:, 2:] - un.T, axis=1)  # (S, N)
    err = np.where(np.isfinite(err), err, np.inf)
    P = hypotheses[int(np.argmin(np.median(err, axis=1)))]
    floor = RESECTION_FLOOR_PX * Tn[0, 0]
    for _ in range(3):
        e = np.linalg.norm(project(P, Xw) - un, axis=1)
        e = np.where(np.isfinite(e), e, np.inf)
        inliers = e <= max(RESECTION_SIGMAS * robust_sigma(e), floor)
        P = null_vector(rows[inliers].reshape(-1, 12), "resection", 11).reshape(3, 4)
    P = np.linalg.inv(Tn) @ P @ G
    return P / np.linalg.norm(P)


def camera_from_gcps(world_xyz, uv) -> np.ndarray:
    """A camera ``P`` (3, 4) with ``uv ~ P (x, y, z, 1)`` from ground control
    points ``world_xyz`` (N, 3), ``N >= 6``, and their image points ``uv``
    (N, 2), by least squares.

    The direct linear transform, as in :func:`camera_from_points` (the camera
    counterpart of 002 eq. (8): with the scale ``w`` eliminated, each point
    gives the two equations ``C u = A``, ``C v = B`` of 002 section 2.5,
    linear in the 12 entries of ``P``; 11 unknowns up to scale from ``2 N``
    equations), solved once over all the points: ``P`` is the null vector of
    the stacked system. It is solved in normalised coordinates: world points
    ``Xn = Tw X`` (the similarity of
    :func:`~stereo.geometry.normalize.normalizing_transform`, mean distance
    ``sqrt(3)``: UTM-sized coordinates would leave the system a few digits)
    and image points ``un = Tn u`` (``sqrt(2)``), so ``P = Tn^-1 Pn Tw``.
    ``P`` has unit norm.

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 6 points.
    DegenerateError
        Points that do not determine ``P`` (coplanar, collinear or coincident).
    InputError
        Bad shapes, NaN or infinite values.
    """
    X = as_points(world_xyz, "world_xyz", dim=3)
    uv = as_points(uv, "uv")
    if len(uv) != len(X):
        raise InputError(f"world_xyz and uv: expected one row per point in each, got {len(X)} and {len(uv)}")
    if len(X) < 6:
        raise NotEnoughMatchesError(f"resection: at least 6 ground control points are needed, got {len(X)}")
    Tw = normalizing_transform(X)
    Tn = normalizing_transform(uv)
    Xn = to_homogeneous(X) @ Tw.T  # (N, 4)
    rows = _dlt_rows(Xn, apply_transform(Tn, uv))  # (N, 2, 12)
    Pn = null_vector(rows.reshape(-1, 12), "resection from ground control", 11).reshape(3, 4)
    P = np.linalg.inv(Tn) @ Pn @ Tw
    return P / np.linalg.norm(P)


def projective_cameras(Q: np.ndarray, uv1: np.ndarray, uv2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A realisation ``(P1, P2)`` of ``Q`` (000 Proposition 4.9) made in
    normalised image coordinates (each image's matches ``uv1``, ``uv2``
    (N, 2) centred and scaled): in pixels the frame of ``P1 = (I | 0)``
    squeezes a scene into a sliver of projective space (measured on a
    synthetic triplet: second moments of the points 1e-17 of the largest),
    too thin to resect a third camera from."""
    T1, T2 = normalizing_transform(uv1), normalizing_transform(uv2)
    A, B = cameras_from_fundamental(np.linalg.inv(T2).T @ Q @ np.linalg.inv(T1))
    return np.linalg.inv(T1) @ A, np.linalg.inv(T2) @ B
