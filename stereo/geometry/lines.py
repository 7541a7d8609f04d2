"""Image lines: from end points or from many points, normalised, and distances.

A line ``(a, b, c)`` means ``a u + b v + c = 0``; it is *normalised* when
``a^2 + b^2 = 1`` (001 section 5), so that ``l . (u, v, 1)`` is the signed
perpendicular distance of eq. (1). Lines in three views are given by two end
points each: a ``(L, 2, 2)`` array of ``(u, v)``, or a ``(L, 2, 3)`` array of
homogeneous, possibly weighted end points such as :func:`line_from_points`
returns (001 appendix).
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError

#: Two end points closer than this fraction of their distance from the origin
#: (or than this many pixels, near the origin) define no line.
COINCIDENT_TOL = 1e-9


def as_segments(seg, name: str) -> np.ndarray:
    """End points as a finite ``(L, 2, 3)`` homogeneous array.

    ``seg`` is ``(L, 2, 2)`` of ``(u, v)`` end points (given weight 1) or
    ``(L, 2, 3)`` of homogeneous, possibly weighted points; ``None`` is no line.
    """
    if seg is None:
        return np.zeros((0, 2, 3))
    arr = np.asarray(seg, dtype=float)
    if arr.size == 0:
        return np.zeros((0, 2, 3))
    if arr.ndim != 3 or arr.shape[1] != 2 or arr.shape[2] not in (2, 3):
        raise InputError(f"{name}: expected (L, 2, 2) line end points or (L, 2, 3) homogeneous ones, "
                         f"got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(arr), axis=(1, 2))))
        raise InputError(f"{name}: {bad} of {len(arr)} lines have NaN or infinite end points")
    if arr.shape[2] == 2:
        arr = np.concatenate([arr, np.ones(arr.shape[:2] + (1,))], axis=2)
    return arr


def lines_through(ends: np.ndarray, name: str) -> np.ndarray:
    """Normalised lines ``(L, 3)`` through the two end points of ``(L, 2, 3)``.

    Raises :class:`DegenerateError` naming the lines whose end points coincide.
    """
    p = ends / np.linalg.norm(ends, axis=2, keepdims=True).clip(min=np.finfo(float).tiny)
    lines = np.cross(p[:, 0], p[:, 1])
    ab = np.hypot(lines[:, 0], lines[:, 1])
    bad = np.flatnonzero(~(ab > COINCIDENT_TOL))
    if len(bad):
        raise DegenerateError(
            f"{name}: lines {bad[:10].tolist()} have coincident end points (or both at infinity); "
            "each line needs two distinct end points"
        )
    return lines / ab[:, None]


def check_lines(lines, name: str) -> np.ndarray:
    """``lines`` as a finite float ``(L, 3)`` array of image lines ``(a, b, c)``.

    A line whose ``(a, b)`` is below :data:`COINCIDENT_TOL` of its norm (the
    line at infinity, or zero) is refused with :class:`DegenerateError`.
    """
    lines = np.asarray(lines, dtype=float)
    if lines.ndim != 2 or lines.shape[1] != 3:
        raise InputError(f"{name}: expected an (L, 3) array of homogeneous image lines, got shape {lines.shape}")
    if not np.all(np.isfinite(lines)):
        raise InputError(f"{name}: has NaN or infinite entries")
    bad = np.flatnonzero(~(np.hypot(lines[:, 0], lines[:, 1]) > COINCIDENT_TOL * np.linalg.norm(lines, axis=1)))
    if len(bad):
        raise DegenerateError(f"{name}: lines {bad[:10].tolist()} have a = b = 0 (the line at infinity, or zero), "
                              "which is not a line of the image")
    return lines


def normalize_lines(lines, name: str) -> np.ndarray:
    """``(L, 3)`` lines (:func:`check_lines`) scaled to ``a^2 + b^2 = 1``."""
    lines = check_lines(lines, name)
    return lines / np.hypot(lines[:, 0], lines[:, 1])[:, None]


def as_lines(lines, name: str) -> np.ndarray:
    """Normalised ``(L, 3)`` lines from ``(L, 3)`` lines or ``(L, 2, 2|3)`` end points."""
    arr = np.asarray(lines, dtype=float)
    if arr.ndim == 3:
        return lines_through(as_segments(arr, name), name)
    return normalize_lines(arr, name)


def point_line_distance(lines: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distances (eq. (1)) of homogeneous ``points`` (..., 3) from
    normalised ``lines`` (..., 3), broadcast; weighted points give weighted
    distances (001 appendix)."""
    return np.sum(lines * points, axis=-1)


def line_from_points(points, weights=None) -> np.ndarray:
    """Two weighted points standing for the least-squares line through many
    (001 appendix, eq. (22)).

    For every normalised line ``l``,
    ``sum_i w_i d(u_i, l)^2 = d0 + (p1 . l)^2 + (p2 . l)^2``, where ``d0`` does
    not depend on ``l``: the two points ``p1 = sqrt(r) v1`` and
    ``p2 = sqrt(s) v2`` carry all of the line's information, and ``p1 x p2``
    is the best-fit line. They are homogeneous and one of them may lie at
    infinity, so they are given as a ``(2, 3)`` array, one row per point, to be
    used as the end points of a line in :func:`~stereo.geometry.trifocal.trifocal_from_matches`.

    Parameters
    ----------
    points : (M, 2) array
        Points on the line, ``M >= 2`` of them distinct.
    weights : (M,) array, optional
        Non-negative weights (default 1).

    Returns
    -------
    (2, 3) array
        The weighted points ``sqrt(r) v1`` and ``sqrt(s) v2``.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InputError(f"points: expected an (M, 2) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError("points: has NaN or infinite coordinates")
    if len(pts) < 2:
        raise NotEnoughMatchesError(f"points: at least 2 points are needed to fit a line, got {len(pts)}")
    w = np.ones(len(pts)) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (len(pts),) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise InputError(f"weights: expected {len(pts)} finite non-negative weights, got shape {w.shape}")
    if not np.sum(w) > 0:
        raise DegenerateError("weights: all weights are zero; no line can be fitted")
    x = np.hstack([pts, np.ones((len(pts), 1))])
    E = (x * w[:, None]).T @ x
    # The minimum root of det(E - d J) = 0, J = diag(1, 1, 0), is the smallest
    # eigenvalue of the weighted scatter about the weighted centroid: a
    # translation changes neither the determinant nor J (it keeps (a, b) of
    # every line), and for centred points E - d J is block diagonal.
    centred = pts - (w @ pts) / np.sum(w)
    scatter = (centred * w[:, None]).T @ centred
    evals = np.linalg.eigvalsh(scatter)
    if not evals[1] > COINCIDENT_TOL**2 * max(1.0, float(np.abs(pts).max())) ** 2 * np.sum(w):
        raise DegenerateError("points: all (weighted) points coincide; no line can be fitted")
    d0 = evals[0]
    vals, vecs = np.linalg.eigh(E - d0 * np.diag([1.0, 1.0, 0.0]))
    vals = vals.clip(min=0.0)
    return np.stack([np.sqrt(vals[2]) * vecs[:, 2], np.sqrt(vals[1]) * vecs[:, 1]])
