"""Input checks shared by the geometry estimators.

Each check raises a :class:`~stereo.errors.StereoError` subclass whose message
says what was expected and what was given ("uv1: expected (N, 2) with N >= 8,
got (5, 2)"), so that no estimator returns a silent garbage matrix.
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError


# Points lie on one line when their spread across it is at most this share
# of their spread along it.
IN_LINE_RATIO = 1e-3


def in_line(uv: np.ndarray) -> bool:
    """Whether the points ``uv`` (N, 2) all lie on (or very near) one line, or coincide."""
    spread = np.linalg.svd(np.asarray(uv, float) - np.mean(uv, axis=0), compute_uv=False)
    return bool(len(spread) < 2 or spread[1] <= IN_LINE_RATIO * spread[0])


def as_points(uv, name: str, dim: int = 2, min_count: int = 0) -> np.ndarray:
    """``uv`` as a finite float ``(N, dim)`` array with ``N >= min_count``."""
    arr = np.asarray(uv, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise InputError(f"{name}: expected an (N, {dim}) array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(arr), axis=1)))
        raise InputError(f"{name}: {bad} of {len(arr)} points have NaN or infinite coordinates")
    if len(arr) < min_count:
        raise NotEnoughMatchesError(f"{name}: at least {min_count} points are needed, got {len(arr)}")
    return arr


def as_point_pairs(uv1, uv2, min_count: int, names=("uv1", "uv2")) -> tuple[np.ndarray, np.ndarray]:
    """Two matched ``(N, 2)`` arrays of equal length ``N >= min_count``."""
    a = as_points(uv1, names[0])
    b = as_points(uv2, names[1])
    if len(a) != len(b):
        raise InputError(f"{names[0]} and {names[1]}: expected the same number of points, got {len(a)} and {len(b)}")
    if len(a) < min_count:
        raise NotEnoughMatchesError(f"{names[0]}, {names[1]}: at least {min_count} correspondences are needed, "
                                    f"got {len(a)}")
    return a, b


def as_matrix(m, shape: tuple[int, int], name: str) -> np.ndarray:
    """``m`` as a finite float array of exactly ``shape``."""
    arr = np.asarray(m, dtype=float)
    if arr.shape != shape:
        raise InputError(f"{name}: expected a {shape[0]}x{shape[1]} matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: has NaN or infinite entries")
    if not np.any(arr):
        raise DegenerateError(f"{name}: is the zero matrix")
    return arr


def null_vector(A: np.ndarray, what: str, rank_needed: int, tol: float = 1e-10) -> np.ndarray:
    """Unit ``x`` minimising ``||A x||`` (the last right singular vector).

    ``A`` must have rank at least ``rank_needed`` (judged by the ratio of the
    ``rank_needed``-th singular value to the largest, on a normalised system);
    otherwise the solution is not unique and :class:`DegenerateError` names
    ``what``.
    """
    _, s, vt = np.linalg.svd(A, full_matrices=A.shape[0] < A.shape[1])
    if len(s) < rank_needed or s[rank_needed - 1] <= tol * s[0]:
        raise DegenerateError(
            f"{what}: the configuration is degenerate (the linear system has rank below {rank_needed}; "
            "points may be collinear, coplanar or coincident)"
        )
    return vt[-1]
