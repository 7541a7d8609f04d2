"""The locus of the match of a point given seven matches (000 section 3, Theorem 3.3).

Seven matches leave a pencil ``Q(l) = F2 + l (F1 - F2)`` of matrices with
``u'^T Q u = 0`` on them; ``det Q(l) = 0`` is a cubic with three roots, real or
one real and a complex conjugate pair (complex roots are what
:func:`stereo.geometry.fundamental.fundamental_from_matches_7pt` drops). A further point
``u`` of the first image can match any ``u'`` with
``prod_i u'^T Q_i u = 0``: three real lines ``Q_i u``, or one real line and two
complex conjugate lines. This module owns that construction and the complex
members of the pencil.

Theorem 3.3 calls the real point of the two complex lines "a single isolated
point". It is not isolated: every line ``Q(l) u`` of the pencil passes through
the one point ``(F2 u) x ((F1 - F2) u)`` (the match that would add no
equation to the seven), so the three real lines are concurrent there, and in
the complex case the complex lines' only real point lies on the real line. The
locus is then just the real line. ``tests/geometry/test_locus.py`` checks
both statements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo.errors import DegenerateError, InputError
from stereo.geometry.checks import as_point_pairs
from stereo.geometry.fundamental import epipolar_matrix, rank_deficient_members
from stereo.geometry.homography import RANK_TOL, require_not_collinear
from stereo.geometry.normalize import normalize_points


@dataclass(frozen=True)
class MatchLocus:
    """Where the match of a point can lie, given seven matches (000 Theorem 3.3).

    Attributes
    ----------
    lines : (k, 3) array
        The real lines ``Q_i u`` of the second image (``k`` = 3, or 1 when two
        roots are complex), scaled so that ``a^2 + b^2 = 1``
        (``lines @ (u', v', 1)`` is a distance in px).
    apex : (3,) array
        The common point of all the lines of the pencil, homogeneous (last
        coordinate 1 unless at infinity): where the three lines meet, or, in
        the complex case, the one real point of the complex lines (on the real
        line too).
    fundamentals : list of (3, 3) arrays
        The real ``Q_i`` (unit Frobenius norm), one per line.
    """

    lines: np.ndarray
    apex: np.ndarray
    fundamentals: list[np.ndarray]


def _unit_line(l: np.ndarray) -> np.ndarray:
    n = np.hypot(l[0], l[1])
    if n == 0:
        raise DegenerateError("the locus line is undefined: the point is an epipole of a solution Q")
    return l / n


def match_locus(uv1, uv2, u) -> MatchLocus:
    """The locus of the match of ``u`` given exactly seven matches (000 section 3, Theorem 3.3).

    The seven matches, normalised in each image, give the 7x9 system of 000
    eq. (2) (rows eq. (4)); its null space is a pencil of ``Q``, and the real
    roots of the cubic ``det Q = 0`` (:func:`rank_deficient_members`) give the
    lines ``Q_i u`` of the locus ``u'^T Q_0 u * u'^T Q_1 u * u'^T Q_2 u = 0``.

    Parameters
    ----------
    uv1, uv2 : (7, 2) arrays
        Seven matches, ``u2^T Q u1 = 0``.
    u : (2,) array
        A further point of the first image.

    Returns
    -------
    MatchLocus

    Raises
    ------
    NotEnoughMatchesError
        Fewer than 7 matches.
    InputError
        Not exactly 7 matches, bad shapes or entries.
    DegenerateError
        Collinear points, a system of rank below 7, or ``u`` at an epipole of
        a solution.
    """
    a, b = as_point_pairs(uv1, uv2, 7)
    if len(a) != 7:
        raise InputError(f"uv1, uv2: the locus of Theorem 3.3 takes exactly 7 matches, got {len(a)}")
    u = np.asarray(u, dtype=float)
    if u.shape != (2,) or not np.all(np.isfinite(u)):
        raise InputError(f"u: expected a finite point (u, v) of shape (2,), got {u.shape}")
    x1n, T1 = normalize_points(a)
    x2n, T2 = normalize_points(b)
    require_not_collinear(x1n, "uv1")
    require_not_collinear(x2n, "uv2")
    _, s, vt = np.linalg.svd(epipolar_matrix(x1n, x2n), full_matrices=True)
    if s[6] <= RANK_TOL * s[0]:
        raise DegenerateError(
            "uv1, uv2: the 7 matches do not leave a one-parameter family of Q (the system has rank below 7); "
            "points may be coplanar in space or nearly coincident"
        )
    F1, F2 = vt[-2].reshape(3, 3), vt[-1].reshape(3, 3)
    real, _ = rank_deficient_members(F1, F2)
    uh = np.array([u[0], u[1], 1.0])
    fundamentals = []
    for Qn in real:
        Q = T2.T @ Qn @ T1
        fundamentals.append(Q / np.linalg.norm(Q))
    lines = np.array([_unit_line(Q @ uh) for Q in fundamentals])
    apex = np.cross(T2.T @ F2 @ T1 @ uh, T2.T @ (F1 - F2) @ T1 @ uh)
    if not np.linalg.norm(apex) > 0:
        raise DegenerateError(
            "u: every matrix of the pencil gives the same line for this point; its locus is undefined"
        )
    apex = apex / apex[2] if abs(apex[2]) > 1e-12 * np.linalg.norm(apex) else apex / np.linalg.norm(apex)
    return MatchLocus(lines=lines, apex=apex, fundamentals=fundamentals)
