"""Sub-pixel parallax in the discontinuity zones from slanted, same-surface windows.

Where the parallax jumps or slopes steeply within a window (the zones of
:func:`stereo.match.sgm.discontinuity_zone`: walls, roof edges, the ground
beside them), the semi-global second choice finds the right whole candidate
but measures the fraction from small census windows, which locate it poorly,
and a square correlation window straddles surfaces the pixel is not on. On
``urban`` the matches there err by 0.38 px (NMAD, along the lines) against
0.10 px elsewhere, and they carry the whole of its height error
(``scripts/error_budget.py``). This stage, which 002 does not have (its
windows are square and flat), measures the fraction again at the zones' grid
points once the dense search is done:

1. the window's support is the pixels whose parallax lies within
   :data:`SUPPORT_PX` of a plane fitted to the window's parallaxes by least
   squares over the support, twice over, the first support being the pixels
   within :data:`SUPPORT_PX` of the centre's own parallax;
2. the support is sampled in the second image along that plane (a slanted
   window, which follows a roof's pitch or a wall's face) shifted by -1, 0
   and +1 px along the epipolar lines;
3. the vertex of the parabola through the three NCCs of the support becomes
   the parallax, where the middle shift scores highest, at least
   :data:`MIN_SCORE`, the support covers at least :data:`MIN_SUPPORT` of the
   window and stays inside the second image.

The plane, not each pixel's own parallax, places the samples: following the
noisy parallaxes themselves made ``urban`` worse (0.95 against 0.93 m). The
score threshold keeps the census choice where the views differ in more than
gain and offset, as under the Pleiades pair's trees, where NCC is the weaker
measure.
"""

from __future__ import annotations

import cv2
import numpy as np

from stereo.match.correlate import parabola_offset

SUPPORT_PX = 1.0
MIN_SCORE = 0.9
MIN_SUPPORT = 0.25

_CHUNK = 4096  # grid points per block: cv2.remap takes maps of fewer than 32767 rows


def _offsets(window: int) -> tuple[np.ndarray, np.ndarray]:
    half = window // 2
    dv, du = np.mgrid[-half : half + 1, -half : half + 1]
    return du.ravel(), dv.ravel()


def _plane_fit(weight: np.ndarray, values: np.ndarray, design: np.ndarray) -> np.ndarray:
    """The planes ``c0 + c1 du + c2 dv`` (at the window's offsets, ``design``
    (P, 3)) fitted to ``values`` (N, P) by least squares weighted by
    ``weight`` (N, P): (N, P) values of each plane over its window."""
    normal = np.einsum("np,pi,pj->nij", weight, design, design) + 1e-3 * np.eye(3, dtype=np.float32)
    rhs = (weight * values) @ design
    coef = np.linalg.solve(normal, rhs[..., None])[..., 0]
    return coef @ design.T


def _sample(target: np.ndarray, mask: np.ndarray, H: np.ndarray, pu: np.ndarray, pv: np.ndarray):
    """``target`` (bilinear) and ``mask`` (nearest) at ``H (pu, pv)``."""
    w = H[2, 0] * pu + H[2, 1] * pv + H[2, 2]
    x = ((H[0, 0] * pu + H[0, 1] * pv + H[0, 2]) / w).astype(np.float32)
    y = ((H[1, 0] * pu + H[1, 1] * pv + H[1, 2]) / w).astype(np.float32)
    b = cv2.remap(target, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = cv2.remap(mask, x, y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return b, m


def slanted_parallax(
    reference: np.ndarray, valid: np.ndarray, target: np.ndarray, target_mask: np.ndarray, H: np.ndarray,
    d: np.ndarray, t: np.ndarray, rows: np.ndarray, cols: np.ndarray, window: int,
) -> np.ndarray:
    """The parallax at the pixels ``rows``, ``cols`` of the field ``t``
    measured again with slanted, same-surface windows of ``window`` px (the
    module's steps); ``t``'s own value where the measurement is not accepted.

    ``reference`` is the first image's level 0, ``valid`` its accepted
    pixels (the support's candidates), ``target`` and ``target_mask`` the
    second image's (float32 mask), ``H`` maps the warped frame to it and
    ``d`` is the direction field, as in :func:`stereo.match.epipolar.search_level`.
    """
    h, w = t.shape
    du, dv = _offsets(window)
    design = np.column_stack([np.ones_like(du), du, dv]).astype(np.float32)
    centre = len(du) // 2
    out = t[rows, cols].astype(np.float32)
    for start in range(0, len(rows), _CHUNK):
        r0, c0 = rows[start : start + _CHUNK, None], cols[start : start + _CHUNK, None]
        r, c = r0 + dv, c0 + du
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        r, c = np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)
        candidates = inside & valid[r, c]
        tq = t[r, c]
        support = candidates & (np.abs(tq - tq[:, centre : centre + 1]) <= SUPPORT_PX)
        for _ in range(2):
            plane = _plane_fit(support.astype(np.float32), tq, design)
            support = candidates & (np.abs(tq - plane) <= SUPPORT_PX)
        weight = support.astype(np.float32)
        count = np.maximum(weight.sum(axis=1), 1.0)
        a = reference[r, c]
        mean_a = (weight * a).sum(axis=1) / count
        var_a = (weight * a * a).sum(axis=1) / count - mean_a**2
        qu, qv = c.astype(np.float32), r.astype(np.float32)
        step_u, step_v = d[r, c, 0], d[r, c, 1]
        scores, stays = [], support.sum(axis=1) >= MIN_SUPPORT * len(du)
        for shift in (-1.0, 0.0, 1.0):
            s = plane + np.float32(shift)
            b, m = _sample(target, target_mask, H, qu + s * step_u, qv + s * step_v)
            stays &= ~(support & (m == 0)).any(axis=1)
            mean_b = (weight * b).sum(axis=1) / count
            var_b = (weight * b * b).sum(axis=1) / count - mean_b**2
            cov = (weight * a * b).sum(axis=1) / count - mean_a * mean_b
            scores.append(cov / np.sqrt(np.maximum(var_a * var_b, 1e-12)))
        left, middle, right = scores
        ok = stays & (middle >= left) & (middle >= right) & (middle >= MIN_SCORE)
        refined = plane[:, centre] + parabola_offset(left, middle, right)
        block = out[start : start + _CHUNK]
        out[start : start + _CHUNK] = np.where(ok, refined, block)
    return out
