"""Point transfer to a third image by intersecting epipolar lines (000 section 3).

Owns the construction of Barrett et al. as 000 section 3 states it: a point
seen at ``u`` in the first image and ``u'`` in the second is seen in the third
at the intersection of its two epipolar lines there,
``u'' = Q13 u x Q23 u'``.
"""

from __future__ import annotations

import numpy as np

from stereo.geometry.checks import as_matrix, as_point_pairs
from stereo.geometry.normalize import to_homogeneous

# Relative sizes below which the intersection is undefined to working precision.
_PARALLEL_TOL = 1e-12


def transfer_epipolar(Q13, Q23, uv1, uv2) -> np.ndarray:
    """Points of the third image matching ``uv1[j] <-> uv2[j]`` (000 section 3).

    ``u'' = Q13 u x Q23 u'``: ``Q13 u`` and ``Q23 u'`` are the epipolar lines
    of ``u`` and ``u'`` in the third image (000 Proposition 3.1), and their
    cross product is their intersection.

    The construction fails where the two lines are (nearly) the same line:
    for space points on or near the trifocal plane (the plane through the three
    camera centres) both lines are the trace of that plane in the third image,
    and a small error in either moves the intersection far along it. Points
    whose lines coincide to working precision (``|l1 x l2| <= 1e-12 |l1| |l2|``)
    or meet at infinity to working precision (``|w| <= 1e-12 |l1 x l2|``, ``w``
    the homogeneous coordinate of the intersection: parallel lines in the
    image) get NaN rather than a meaningless point. Near these cases the result
    is finite but inaccurate; the trifocal tensor (001) does not have this flaw.

    Parameters
    ----------
    Q13 : (3, 3) array
        Fundamental matrix of the first and third images, ``u''^T Q13 u = 0``.
    Q23 : (3, 3) array
        Fundamental matrix of the second and third images, ``u''^T Q23 u' = 0``.
    uv1, uv2 : (N, 2) arrays
        Matched points of the first and second images.

    Returns
    -------
    uv3 : (N, 2) array
        Points of the third image; NaN rows where the lines are parallel.

    Raises
    ------
    InputError
        Bad shapes, NaN or infinite entries.
    DegenerateError
        ``Q13`` or ``Q23`` is the zero matrix.
    """
    Q13 = as_matrix(Q13, (3, 3), "Q13")
    Q23 = as_matrix(Q23, (3, 3), "Q23")
    uv1, uv2 = as_point_pairs(uv1, uv2, 0)
    l1 = to_homogeneous(uv1) @ Q13.T  # (N, 3) epipolar lines of uv1 in the third image
    l2 = to_homogeneous(uv2) @ Q23.T  # (N, 3) epipolar lines of uv2 in the third image
    x = np.cross(l1, l2)
    size = np.linalg.norm(x, axis=1)
    defined = (size > _PARALLEL_TOL * np.linalg.norm(l1, axis=1) * np.linalg.norm(l2, axis=1)) & (
        np.abs(x[:, 2]) > _PARALLEL_TOL * size
    )
    w = np.where(defined, x[:, 2], 1.0)
    return np.where(defined[:, None], x[:, :2] / w[:, None], np.nan)
