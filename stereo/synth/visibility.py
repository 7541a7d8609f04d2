"""Which ground points a camera truly sees, and how much two views overlap.

Owns :func:`visible` (a point is seen when it projects inside the image and
the ray cast back through its projection first hits the terrain at the
point) and :func:`overlap_fraction` (the fraction of one image's terrain
pixels whose ground point the other view sees). The evaluator uses the same
test on the truth DEM.
"""

from __future__ import annotations

import numpy as np

from stereo.geometry.projection import inside_image, project
from stereo.synth.raycast import RayCaster


def visible(caster: RayCaster, P, size: tuple[int, int], X, tolerance: float, margin: float = 0.0) -> np.ndarray:
    """``(N,)`` bool: the points ``X`` ``(N, 3)`` that camera ``P`` (image of
    ``size`` = (width, height)) sees: they project inside the image (with
    ``margin`` pixels to spare) and the first hit of the ray through their
    projection is within ``tolerance`` metres of them."""
    X = np.asarray(X, dtype=float)
    seen = np.zeros(len(X), dtype=bool)
    finite = np.all(np.isfinite(X), axis=1)
    uv = np.full((len(X), 2), np.nan)
    uv[finite] = project(P, X[finite])
    candidates = np.nonzero(finite & inside_image(np.nan_to_num(uv, nan=-1e9), size, margin))[0]
    if candidates.size:
        hits = caster.cast_pixels(P, uv[candidates])
        seen[candidates] = np.linalg.norm(hits - X[candidates], axis=1) <= tolerance
    return seen


def pixel_lattice(size: tuple[int, int], step: int) -> np.ndarray:
    """Integer pixel centres every ``step`` pixels, ``(N, 2)``."""
    u, v = np.meshgrid(np.arange(step // 2, size[0], step), np.arange(step // 2, size[1], step))
    return np.column_stack([u.ravel(), v.ravel()]).astype(float)


def overlap_fraction(caster: RayCaster, P_a, P_b, size: tuple[int, int], tolerance: float, step: int = 4) -> float:
    """Fraction of image ``a``'s terrain pixels (on a lattice of ``step``)
    whose ground point camera ``b`` also sees."""
    hits = caster.cast_pixels(P_a, pixel_lattice(size, step))
    terrain = np.all(np.isfinite(hits), axis=1)
    if not terrain.any():
        return 0.0
    return float(visible(caster, P_b, size, hits[terrain], tolerance).mean())
