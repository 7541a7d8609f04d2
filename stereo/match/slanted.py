"""Sub-pixel parallax near parallax steps from slanted, same-surface windows.

Where the parallax jumps within a window (walls, roof edges, the ground
beside them), the semi-global second choice finds the right whole candidate
but measures the fraction from small census windows, which locate it
poorly, and a square correlation window straddles surfaces the pixel is not
on. On ``urban`` the matches there err by 0.38 px (NMAD, along the lines)
against 0.10 px elsewhere, and they carry the whole of its height error
(``scripts/error_budget.py``). This stage, which 002 does not have (its
windows are square and flat), measures the fraction again at the grid points
within half a window of a step (:func:`step_zone`) once the dense search is
done:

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

Measured on the way (height NMAD, ``scripts/bench_run.py``): the plane, not
each pixel's own parallax, places the samples, since following the noisy
parallaxes themselves made ``urban`` worse than no second measurement (0.95
against 0.93 m, when flat windows gave 0.85); without the score threshold
the Pleiades pair lost what ``urban`` gained (0.38 against 0.36 m): where
the views differ in more than gain and offset, the census choice is kept.
"""

from __future__ import annotations

import cv2
import numpy as np

from stereo.match.correlate import parabola_offset, window_offsets
from stereo.match.epipolar import along_lines, epipolar_lines

SUPPORT_PX = 1.0
MIN_SCORE = 0.9
MIN_SUPPORT = 0.25
# A step: adjacent accepted pixels whose parallaxes differ by more than this.
# Zones by the parallax's range (those of the second choice) also take in
# smooth slopes, 55 % of the Pleiades pair's grid points against 13 % within
# half a window of a step, with the same heights (0.36 m; urban 0.69 m,
# hills 0.19 m either way).
STEP_PX = 0.75

_CHUNK = 4096  # grid points per block: cv2.remap takes maps of fewer than 32767 rows


def step_zone(t: np.ndarray, valid: np.ndarray, window: int) -> np.ndarray:
    """The ``valid`` pixels within half a ``window`` of a parallax step of
    ``t`` (more than :data:`STEP_PX` between two valid 4-neighbours)."""
    t = t.astype(np.float32, copy=False)
    step = np.zeros(t.shape, np.uint8)
    across = (np.abs(np.diff(t, axis=1)) > STEP_PX) & valid[:, 1:] & valid[:, :-1]
    down = (np.abs(np.diff(t, axis=0)) > STEP_PX) & valid[1:, :] & valid[:-1, :]
    step[:, 1:] |= across  # both pixels of a step, so that the zone is symmetric
    step[:, :-1] |= across
    step[1:, :] |= down
    step[:-1, :] |= down
    return valid & (cv2.dilate(step, np.ones((window, window), np.uint8)) > 0)


def _plane_fit(weight: np.ndarray, values: np.ndarray, design: np.ndarray, moments: np.ndarray) -> np.ndarray:
    """The planes ``c0 + c1 du + c2 dv`` (at the window's offsets, ``design``
    (P, 3), whose products ``moments`` (P, 6) are ``1, du, dv, du^2, du dv,
    dv^2``) fitted to ``values`` (N, P) by least squares weighted by
    ``weight`` (N, P): (N, P) values of each plane over its window."""
    m = weight @ moments  # the sums of the normal equations, one matrix product
    normal = m[:, [[0, 1, 2], [1, 3, 4], [2, 4, 5]]] + 1e-3 * np.eye(3, dtype=np.float32)
    rhs = (weight * values) @ design
    coef = np.linalg.solve(normal, rhs[..., None])[..., 0]
    return coef @ design.T


def _row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("np,np->n", a, b)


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
    du, dv = window_offsets(window // 2).astype(np.intp).T
    design = np.column_stack([np.ones_like(du), du, dv]).astype(np.float32)
    moments = np.column_stack([design, du * du, du * dv, dv * dv]).astype(np.float32)
    centre = len(du) // 2
    # Flat planes read by flat indices: np.take is several times faster than
    # indexing with pairs of (N, P) row and column arrays.
    t_flat, valid_flat, ref_flat = t.ravel(), valid.ravel(), reference.ravel()
    d_u, d_v = np.ascontiguousarray(d[..., 0]).ravel(), np.ascontiguousarray(d[..., 1]).ravel()
    out = t[rows, cols].astype(np.float32)
    for start in range(0, len(rows), _CHUNK):
        r0, c0 = rows[start : start + _CHUNK, None], cols[start : start + _CHUNK, None]
        r, c = r0 + dv, c0 + du
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        r, c = np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)
        flat = r * w + c
        candidates = inside & valid_flat.take(flat)
        tq = t_flat.take(flat)
        support = candidates & (np.abs(tq - tq[:, centre : centre + 1]) <= SUPPORT_PX)
        for _ in range(2):
            plane = _plane_fit(support.astype(np.float32), tq, design, moments)
            support = candidates & (np.abs(tq - plane) <= SUPPORT_PX)
        weight = support.astype(np.float32)
        count = weight.sum(axis=1)
        n = np.maximum(count, 1.0)
        a = ref_flat.take(flat)
        wa = weight * a
        mean_a = wa.sum(axis=1) / n
        var_a = _row_dot(wa, a) / n - mean_a**2
        base, step = epipolar_lines(H, c.astype(np.float32), r.astype(np.float32), d_u.take(flat), d_v.take(flat))
        scores, stays = [], count >= MIN_SUPPORT * len(du)
        for shift in (-1.0, 0.0, 1.0):
            x, y = along_lines(base, step, plane + np.float32(shift))
            b = cv2.remap(target, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            m = cv2.remap(target_mask, x, y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            stays &= _row_dot(weight, m) >= count
            wb = weight * b
            mean_b = wb.sum(axis=1) / n
            var_b = _row_dot(wb, b) / n - mean_b**2
            cov = _row_dot(wa, b) / n - mean_a * mean_b
            scores.append(cov / np.sqrt(np.maximum(var_a * var_b, 1e-12)))
        left, middle, right = scores
        ok = stays & (middle >= left) & (middle >= right) & (middle >= MIN_SCORE)
        refined = plane[:, centre] + parabola_offset(left, middle, right)
        out[start : start + _CHUNK] = np.where(ok, refined, out[start : start + _CHUNK])
    return out
