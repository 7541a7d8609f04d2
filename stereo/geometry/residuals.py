"""Residuals in pixels: distances to epipolar lines and reprojection errors,
and the nearest points on the epipolar lines.

These are the figures every estimator is judged by, in tests and in reports.
"""

from __future__ import annotations

import numpy as np

from stereo.errors import InputError
from stereo.geometry.checks import as_matrix, as_point_pairs, as_points
from stereo.geometry.normalize import to_homogeneous


def epipolar_distance(Q, uv1, uv2) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance in pixels, ``(N,)``.

    For each pair, the root mean square of the distance of ``u'`` to the line
    ``Q u`` in the second image (002 section 2.2: ``Q u`` is the epipolar line
    of ``u``) and of ``u`` to ``Q^T u'`` in the first:
    ``d = sqrt((d(u', Q u)^2 + d(u, Q^T u')^2) / 2)``.
    """
    Q = as_matrix(Q, (3, 3), "Q")
    a, b = as_point_pairs(uv1, uv2, 0)
    x1, x2 = to_homogeneous(a), to_homogeneous(b)
    l2 = x1 @ Q.T  # (N, 3) epipolar lines in the second image
    l1 = x2 @ Q  # (N, 3) epipolar lines in the first image
    alg = np.einsum("ij,ij->i", x2, l2)
    with np.errstate(divide="ignore", invalid="ignore"):
        d2 = alg**2 / (l2[:, 0] ** 2 + l2[:, 1] ** 2)
        d1 = alg**2 / (l1[:, 0] ** 2 + l1[:, 1] ** 2)
    return np.sqrt((d1 + d2) / 2.0)


def onto_epipolar_lines(Q, uv1, uv2) -> np.ndarray:
    """The point of each epipolar line ``Q u`` nearest ``u'``, ``(N, 2)``: the
    foot of the perpendicular, ``u' - (l . u') (a, b) / (a^2 + b^2)`` for
    ``l = (a, b, c) = Q u`` (002 section 2.2)."""
    Q = as_matrix(Q, (3, 3), "Q")
    a, b = as_point_pairs(uv1, uv2, 0)
    l2 = to_homogeneous(a) @ Q.T
    alg = np.einsum("ij,ij->i", to_homogeneous(b), l2)
    return b - (alg / (l2[:, 0] ** 2 + l2[:, 1] ** 2))[:, None] * l2[:, :2]


def reprojection_error(P, X, uv) -> np.ndarray:
    """Distance in pixels between ``uv`` (N, 2) and the projections ``P X``.

    ``X`` is ``(N, 4)`` homogeneous or ``(N, 3)`` Euclidean. Points that project
    to infinity get ``inf``.
    """
    P = as_matrix(P, (3, 4), "P")
    X = np.asarray(X, dtype=float)
    if X.ndim == 2 and X.shape[1] == 3:
        X = to_homogeneous(X)
    X = as_points(X, "X", dim=4)
    uv = as_points(uv, "uv")
    if len(X) != len(uv):
        raise InputError(f"X and uv: expected the same number of points, got {len(X)} and {len(uv)}")
    x = X @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = x[:, :2] / x[:, 2:]
    err = np.linalg.norm(proj - uv, axis=1)
    return np.where(np.isfinite(err), err, np.inf)
