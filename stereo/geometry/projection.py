"""Points through a camera and through a homography: the two maps every stage applies.

Owns :func:`project` (space points to pixels through a 3x4 camera ``P``,
002 eq. (2)), :func:`apply_homography` (image points through a 3x3 ``H``
such as ``M_I``, 002 eq. (1)), :func:`translation` (the homography that
shifts image points, to move ``M_I`` between windows of the images) and
:func:`inside_image` (which image points fall in an image). None checks
its arguments: they run on millions of points inside loops; the
estimators that make ``P`` and ``H`` check theirs.
"""

from __future__ import annotations

import numpy as np


# From this many points on, P X is written out column by column: a matrix
# product with an inner dimension of 3 or 4 is several times slower through
# BLAS for a million points, and faster for a few thousand.
COLUMNS_FROM_POINTS = 50_000


def homogeneous_image(P, X) -> np.ndarray:
    """``P X``, (N, 3), of points ``X``: Euclidean (N, 3) (``w = 1``) or homogeneous (N, 4).

    A matrix product for fewer than :data:`COLUMNS_FROM_POINTS` points, else
    column by column (the two agree to rounding).
    """
    X = np.asarray(X, dtype=float)
    homogeneous = X.shape[1] == 4
    if len(X) < COLUMNS_FROM_POINTS:
        return X @ P.T if homogeneous else X @ P[:, :3].T + P[:, 3]
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    w = X[:, 3] if homogeneous else 1.0
    return np.column_stack([P[i, 0] * x + P[i, 1] * y + P[i, 2] * z + P[i, 3] * w for i in range(3)])


def project(P, X) -> np.ndarray:
    """Pixels ``(N, 2)`` of points ``X`` through the camera ``P`` (3, 4), ``(w u, w v, w) = P X`` (002 eq. (2)).

    ``X`` is Euclidean (N, 3) or homogeneous (N, 4); a point with ``w = 0``
    (on the camera's focal plane) gives infinite or NaN pixels, silently.
    """
    x = homogeneous_image(P, X)
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[:, :2] / x[:, 2:]


def apply_homography(H: np.ndarray | None, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(u', v')`` with ``(w u', w v', w) = H (u, v, 1)`` (002 eq. (1)), for coordinate
    arrays ``u``, ``v`` of any one shape; ``None`` is the identity."""
    if H is None:
        return u, v
    w = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    return (H[0, 0] * u + H[0, 1] * v + H[0, 2]) / w, (H[1, 0] * u + H[1, 1] * v + H[1, 2]) / w


def translation(du: float, dv: float) -> np.ndarray:
    """The homography (3, 3) that adds ``(du, dv)`` to image points."""
    return np.array([[1.0, 0.0, du], [0.0, 1.0, dv], [0.0, 0.0, 1.0]])


def inside_image(uv: np.ndarray, size: tuple[int, int], margin: float = 0.0) -> np.ndarray:
    """``(N,)`` bool: ``uv`` within ``margin`` pixels of the image edges
    (``size`` = (width, height); the edges are at -0.5 and W - 0.5)."""
    w, h = size
    u, v = uv[:, 0], uv[:, 1]
    return (u >= margin - 0.5) & (u <= w - 0.5 - margin) & (v >= margin - 0.5) & (v <= h - 0.5 - margin)
