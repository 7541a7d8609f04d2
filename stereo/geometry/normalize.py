"""Homogeneous coordinates and the similarity normalisation of point sets.

Every estimator of the package conditions its linear system by moving the
centroid of its points to the origin and scaling their mean distance from it to
``sqrt(2)`` (image points) or ``sqrt(3)`` (world points), then undoes the
transform on the answer. Without it, a DLT in pixel units, and above all in UTM
units (x ~ 5e5, y ~ 4e6), loses most of its digits.
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError


def to_homogeneous(points: np.ndarray) -> np.ndarray:
    """``(N, d)`` -> ``(N, d + 1)`` with a trailing column of ones."""
    points = np.asarray(points, dtype=float)
    return np.hstack([points, np.ones((len(points), 1))])


def from_homogeneous(points: np.ndarray) -> np.ndarray:
    """``(N, d + 1)`` -> ``(N, d)``, dividing by the last coordinate."""
    points = np.asarray(points, dtype=float)
    return points[:, :-1] / points[:, -1:]


def normalizing_transform(points: np.ndarray) -> np.ndarray:
    """The ``(d + 1)x(d + 1)`` similarity taking ``(N, d)`` points to centroid 0,
    mean distance ``sqrt(d)``.

    Raises :class:`DegenerateError` when all points coincide.
    """
    points = np.asarray(points, dtype=float)
    d = points.shape[1]
    centroid = points.mean(axis=0)
    mean_dist = np.mean(np.linalg.norm(points - centroid, axis=1))
    if not mean_dist > 1e-12 * max(1.0, float(np.abs(centroid).max())):
        raise DegenerateError("all points coincide: their spread is zero, nothing can be estimated")
    scale = np.sqrt(d) / mean_dist
    T = np.eye(d + 1)
    T[:d, :d] *= scale
    T[:d, d] = -scale * centroid
    return T


def apply_transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``(d + 1)x(d + 1)`` projective transform to ``(N, d)`` points."""
    return from_homogeneous(to_homogeneous(points) @ T.T)


def normalize_points(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(points_normalised, T)`` with ``points_normalised = T(points)``."""
    T = normalizing_transform(points)
    return apply_transform(T, points), T


def skew(t: np.ndarray) -> np.ndarray:
    """The matrix ``[t]_x`` of 002 eq. (12): ``skew(t) @ a == cross(t, a)``."""
    tx, ty, tz = np.asarray(t, dtype=float)
    return np.array([[0.0, -tz, ty], [tz, 0.0, -tx], [-ty, tx, 0.0]])
