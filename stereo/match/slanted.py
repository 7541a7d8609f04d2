"""Sub-pixel parallax from windows that follow the surface: slanted,
same-surface windows near parallax steps, windows along the smoothed field
elsewhere (:func:`shaped_measure`).

Where the parallax jumps within a window (walls, roof edges, the ground
beside them), the semi-global second choice finds the right whole candidate
but measures the fraction from small census windows, which locate it
poorly, and a square correlation window straddles surfaces the pixel is not
on. On ``urban``, without this stage, the matches there erred several times
more than elsewhere and carried most of its height error (as
``scripts/error_budget.py`` splits it). This stage, which 002 does not have (its
windows are square and flat), measures the fraction again at the grid points
near a step (:func:`step_zone`) once the dense search is done:

1. the window's support is the pixels on the centre's surface. Beside a
   step, two planes are fitted to the parallaxes of a wider window
   (:data:`SURFACE_MARGIN` px more on each side), starting flat at its
   highest and its lowest values (of the field's 3 x 3 median): each pixel
   goes to the nearer plane, and to neither when farther than
   :data:`SURFACE_PX` from it, then both are fitted again. The
   centre takes the plane nearer its own parallax, and the support is the
   window's pixels within :data:`SURFACE_PX` of it. Elsewhere (no two planes
   more than :data:`TWO_SURFACES_PX` apart at the centre), the support is the
   pixels within :data:`SUPPORT_PX` of one plane, fitted by least squares over
   the support twice over, the first support being the pixels within
   :data:`SUPPORT_PX` of the centre's own parallax;
2. the support is sampled in the second image along that plane (a slanted
   window, which follows a roof's pitch or a wall's face) shifted by -1, 0
   and +1 px along the epipolar lines;
3. the vertex of the parabola through the three NCCs of the support becomes
   the parallax, where the middle shift scores highest, at least
   :data:`MIN_SCORE`, the support covers at least :data:`MIN_SUPPORT` of the
   window and stays inside the second image;
4. where that came from two planes, the second image's own field is
   measured the same way at the match and the two are averaged
   (:func:`with_backward`), as the rest of the field is at level 0.

Why two planes from the wider window: the census choice leaves a step
blurred over a few pixels on either side (too low on the upper side, too
high on the lower side), and a plane
through the pixels near the centre's own value follows that ramp. The ramp's
pixels lie far from both planes, which the plateaus beyond it fix; their
midpoint is where the blurred step crosses, so each pixel of the ramp goes
to its own side. Two planes lower ``urban``'s height NMAD clearly and leave
the smooth pairs as they were (``scripts/bench_run.py``; the motorcycle's
errors in ``scripts/bench_match.py``).

The plane, not each pixel's own parallax, places the samples: the noisy
parallaxes themselves are worse than no second measurement on ``urban``.
The score threshold keeps the census choice where the views differ in more
than gain and offset, which the Pleiades pair needs. Both are chosen on
``scripts/bench_run.py``'s pairs; its figures are in BENCHMARKS.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stereo.match.correlate import parabola_offset, window_offsets
from stereo.match.epipolar import along_lines, both_ways, epipolar_lines

SUPPORT_PX = 1.0
MIN_SCORE = 0.9
MIN_SUPPORT = 0.25
# The two surfaces beside a step: fitted over a window this much wider on
# each side, to the pixels within SURFACE_PX of a plane; two when they
# differ by more than TWO_SURFACES_PX at the centre, each over at least
# MIN_SURFACE_PIXELS. A wider window helps urban's roofs and, past a point,
# costs the smooth hills; the margin is chosen on scripts/bench_run.py's pairs
# (figures in BENCHMARKS.md).
SURFACE_MARGIN = 8
SURFACE_STRIDE = 2  # every other pixel of that window: the same planes in a third of the time
SURFACE_PX = 0.5
TWO_SURFACES_PX = 1.0
MIN_SURFACE_PIXELS = 10
# A step: adjacent accepted pixels whose parallaxes differ by more than this.
# Zones by the parallax's range (those of the second choice) also take in
# smooth slopes, several times as many of the Pleiades pair's grid points as
# the zones near a step, for the same heights on scripts/bench_run.py's pairs.
STEP_PX = 0.75
# The zone reaches at least this far from a step (px), past half a window:
# the census blur does, on urban's roof edges. Narrower zones leave part of
# the blur and wider ones gain nothing on urban (scripts/bench_run.py;
# figures in BENCHMARKS.md).
STEP_REACH_PX = 6

# The second image's slanted measurement joins the first's (their mean) where
# the two agree within this (px), as the left-right check lets both_ways.
BACK_AGREE_PX = 1.0

_CHUNK = 4096  # grid points per block: cv2.remap takes maps of fewer than 32767 rows


@dataclass(frozen=True)
class Slanted:
    """:func:`slanted_measure` at N grid points: the parallax ``t`` (N,)
    (the field's own value where the measurement is not accepted), whether
    an accepted measurement came from two planes ``two_planes`` (N,), and
    the slope (N, 2) of the centre's plane, d t / d (u, v)."""

    t: np.ndarray
    two_planes: np.ndarray
    slope: np.ndarray


def step_zone(t: np.ndarray, valid: np.ndarray, window: int) -> np.ndarray:
    """The ``valid`` pixels within half a ``window``, and at least
    :data:`STEP_REACH_PX`, of a parallax step of ``t`` (more than
    :data:`STEP_PX` between two valid 4-neighbours)."""
    t = t.astype(np.float32, copy=False)
    step = np.zeros(t.shape, np.uint8)
    across = (np.abs(np.diff(t, axis=1)) > STEP_PX) & valid[:, 1:] & valid[:, :-1]
    down = (np.abs(np.diff(t, axis=0)) > STEP_PX) & valid[1:, :] & valid[:-1, :]
    step[:, 1:] |= across  # both pixels of a step, so that the zone is symmetric
    step[:, :-1] |= across
    step[1:, :] |= down
    step[:-1, :] |= down
    side = max(window, 2 * STEP_REACH_PX + 1)
    return valid & (cv2.dilate(step, np.ones((side, side), np.uint8)) > 0)


def _two_planes(tq: np.ndarray, candidates: np.ndarray, smooth: np.ndarray, design: np.ndarray, moments: np.ndarray):
    """Two planes through the parallaxes ``tq`` (N, P) of the ``candidates``,
    started flat at the highest and the lowest of their values ``smooth``
    (N, P), a 3 x 3 median of the field, so that single wild values do not
    seed a surface of their own: each candidate is assigned to
    the nearer plane (within :data:`SUPPORT_PX` at first, then
    :data:`SURFACE_PX`) and both are fitted again, three times. Returns the
    planes' coefficients (N, 3) and the number of pixels on each (N,)."""
    upper = np.repeat(np.max(np.where(candidates, smooth, -np.inf), axis=1, keepdims=True), tq.shape[1], axis=1)
    lower = np.repeat(np.min(np.where(candidates, smooth, np.inf), axis=1, keepdims=True), tq.shape[1], axis=1)
    for tolerance in (SUPPORT_PX, SURFACE_PX, SURFACE_PX):
        off_upper, off_lower = np.abs(tq - upper), np.abs(tq - lower)
        on_upper = candidates & (off_upper < off_lower) & (off_upper <= tolerance)
        on_lower = candidates & (off_lower <= off_upper) & (off_lower <= tolerance)
        upper_coef = _plane_fit(on_upper.astype(np.float32), tq, design, moments)
        lower_coef = _plane_fit(on_lower.astype(np.float32), tq, design, moments)
        upper, lower = upper_coef @ design.T, lower_coef @ design.T
    return upper_coef, lower_coef, on_upper.sum(axis=1), on_lower.sum(axis=1)


def _one_plane(tq: np.ndarray, candidates: np.ndarray, centre: int, design: np.ndarray, moments: np.ndarray):
    """The plane through the ``candidates`` of ``tq`` (N, P) within
    :data:`SUPPORT_PX` of it, fitted twice over from those within
    :data:`SUPPORT_PX` of the ``centre``'s value: its values (N, P) and the
    support (N, P)."""
    support = candidates & (np.abs(tq - tq[:, centre : centre + 1]) <= SUPPORT_PX)
    for _ in range(2):
        plane = _plane_fit(support.astype(np.float32), tq, design, moments) @ design.T
        support = candidates & (np.abs(tq - plane) <= SUPPORT_PX)
    return plane, support


def _plane_fit(weight: np.ndarray, values: np.ndarray, design: np.ndarray, moments: np.ndarray) -> np.ndarray:
    """The planes ``c0 + c1 du + c2 dv`` (at the window's offsets, ``design``
    (P, 3), whose products ``moments`` (P, 6) are ``1, du, dv, du^2, du dv,
    dv^2``) fitted to ``values`` (N, P) by least squares weighted by
    ``weight`` (N, P): their coefficients (N, 3)."""
    m = weight @ moments  # the sums of the normal equations, one matrix product
    normal = m[:, [[0, 1, 2], [1, 3, 4], [2, 4, 5]]] + 1e-3 * np.eye(3, dtype=np.float32)
    rhs = (weight * values) @ design
    return np.linalg.solve(normal, rhs[..., None])[..., 0]


def _offsets(half: int, stride: int = 1):
    """A square window's offsets ``du``, ``dv`` (P,) every ``stride`` px out
    to ``half``, its design (P, 3) and moments (P, 6) for :func:`_plane_fit`."""
    du, dv = (stride * window_offsets(half // stride)).astype(np.intp).T
    design = np.column_stack([np.ones_like(du), du, dv]).astype(np.float32)
    return du, dv, design, np.column_stack([design, du * du, du * dv, dv * dv]).astype(np.float32)


def _gather(rows: np.ndarray, cols: np.ndarray, du: np.ndarray, dv: np.ndarray, shape: tuple[int, int]):
    """Flat indices (N, P) of the window pixels around ``rows``, ``cols``
    (clipped to the field) and whether each lies inside it."""
    h, w = shape
    r, c = rows[:, None] + dv, cols[:, None] + du
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    return np.clip(r, 0, h - 1) * w + np.clip(c, 0, w - 1), inside


def _row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("np,np->n", a, b)


def shifted_ncc(a: np.ndarray, target: np.ndarray, target_mask: np.ndarray, lines, plane: np.ndarray,
                support: np.ndarray, shifts: tuple[float, ...] = (-1.0, 0.0, 1.0)
                ) -> tuple[list[np.ndarray], np.ndarray]:
    """The NCCs (N,) over ``support`` (N, P) of the windows' values ``a``
    (N, P) with ``target`` sampled along ``plane`` (N, P) on the epipolar
    ``lines`` (:func:`epipolar_lines` of the windows' pixels) shifted by
    each of ``shifts`` (px; -1, 0 and +1 by default), and whether the
    support stays inside ``target_mask`` at every shift. N must stay under
    cv2.remap's 32767 rows."""
    base, step = lines
    weight = support.astype(np.float32)
    count = weight.sum(axis=1)
    n = np.maximum(count, 1.0)
    wa = weight * a
    mean_a = wa.sum(axis=1) / n
    var_a = _row_dot(wa, a) / n - mean_a**2
    scores, stays = [], np.ones(len(a), bool)
    for shift in shifts:
        x, y = along_lines(base, step, plane + np.float32(shift))
        b = cv2.remap(target, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        m = cv2.remap(target_mask, x, y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        stays &= _row_dot(weight, m) >= count
        wb = weight * b
        mean_b = wb.sum(axis=1) / n
        var_b = _row_dot(wb, b) / n - mean_b**2
        cov = _row_dot(wa, b) / n - mean_a * mean_b
        scores.append(cov / np.sqrt(np.maximum(var_a * var_b, 1e-12)))
    return scores, stays


def _measure(a: np.ndarray, target: np.ndarray, target_mask: np.ndarray, lines, plane: np.ndarray,
             support: np.ndarray, centre: int):
    """The parallax at the window's ``centre`` from :func:`shifted_ncc`: the
    parabola's vertex and whether it is accepted (the module's step 3)."""
    (left, middle, right), stays = shifted_ncc(a, target, target_mask, lines, plane, support)
    ok = stays & (support.sum(axis=1) >= MIN_SUPPORT * a.shape[1])
    ok &= (middle >= left) & (middle >= right) & (middle >= MIN_SCORE)
    return plane[:, centre] + parabola_offset(left, middle, right), ok


def slanted_parallax(
    reference: np.ndarray, valid: np.ndarray, target: np.ndarray, target_mask: np.ndarray, H: np.ndarray,
    d: np.ndarray, t: np.ndarray, rows: np.ndarray, cols: np.ndarray, window: int,
) -> np.ndarray:
    """The parallax (N,) of :func:`slanted_measure`."""
    return slanted_measure(reference, valid, target, target_mask, H, d, t, rows, cols, window).t


def slanted_measure(
    reference: np.ndarray, valid: np.ndarray, target: np.ndarray, target_mask: np.ndarray, H: np.ndarray,
    d: np.ndarray, t: np.ndarray, rows: np.ndarray, cols: np.ndarray, window: int,
) -> Slanted:
    """The parallax at the pixels ``rows``, ``cols`` of the field ``t``
    measured again with slanted, same-surface windows of ``window`` px (the
    module's steps); ``t``'s own value where the measurement is not accepted.

    ``reference`` is the first image's level 0, ``valid`` its accepted
    pixels (the support's candidates), ``target`` and ``target_mask`` the
    second image's (float32 mask), ``H`` maps the warped frame to it and
    ``d`` is the direction field, as in :func:`stereo.match.epipolar.search_level`.
    """
    h, w = t.shape
    du, dv, design, moments = _offsets(window // 2)
    wide = _offsets(window // 2 + SURFACE_MARGIN, SURFACE_STRIDE)
    centre = len(du) // 2
    # Flat planes read by flat indices: np.take is several times faster than
    # indexing with pairs of (N, P) row and column arrays.
    t_flat, valid_flat, ref_flat = t.ravel(), valid.ravel(), reference.ravel()
    smooth_flat = cv2.medianBlur(t.astype(np.float32), 3).ravel()
    d_u, d_v = np.ascontiguousarray(d[..., 0]).ravel(), np.ascontiguousarray(d[..., 1]).ravel()
    out = t[rows, cols].astype(np.float32)
    two_planes = np.zeros(len(rows), bool)
    slope = np.zeros((len(rows), 2), np.float32)
    for start in range(0, len(rows), _CHUNK):
        chunk = slice(start, start + _CHUNK)
        flat_wide, inside_wide = _gather(rows[chunk], cols[chunk], wide[0], wide[1], (h, w))
        upper, lower, n_upper, n_lower = _two_planes(t_flat.take(flat_wide), inside_wide & valid_flat.take(flat_wide),
                                                     smooth_flat.take(flat_wide), wide[2], wide[3])
        flat, inside = _gather(rows[chunk], cols[chunk], du, dv, (h, w))
        candidates = inside & valid_flat.take(flat)
        tq = t_flat.take(flat)
        # The plane coefficients' first term is the value at the centre.
        own = tq[:, centre]
        coef = np.where((np.abs(own - upper[:, 0]) < np.abs(own - lower[:, 0]))[:, None], upper, lower)
        plane = coef @ design.T
        support = candidates & (np.abs(tq - plane) <= SURFACE_PX)
        single = (upper[:, 0] - lower[:, 0] <= TWO_SURFACES_PX) | (n_upper < MIN_SURFACE_PIXELS) \
            | (n_lower < MIN_SURFACE_PIXELS)
        one = np.flatnonzero(single)
        plane[one], support[one] = _one_plane(tq[one], candidates[one], centre, design, moments)
        r, c = np.divmod(flat, w)
        lines = epipolar_lines(H, c.astype(np.float32), r.astype(np.float32), d_u.take(flat), d_v.take(flat))
        a = ref_flat.take(flat)
        refined, ok = _measure(a, target, target_mask, lines, plane, support, centre)
        out[chunk] = np.where(ok, refined, out[chunk])
        two_planes[chunk] = ok & ~single
        slope[chunk] = coef[:, 1:]
    return Slanted(out, two_planes, slope)


def smoothed_field(t: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """``t`` smoothed by a Gaussian of ``sigma`` px over its ``valid``
    pixels (a normalised convolution); ``t`` itself where no valid pixel is
    near."""
    num = cv2.GaussianBlur(np.where(valid, t, 0.0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma)
    near = den > 1e-3
    return np.where(near, num / np.where(near, den, 1.0), t).astype(np.float32)


def bending(t: np.ndarray, valid: np.ndarray, sigma: float, window: int) -> np.ndarray:
    """How far the field ``t``, smoothed by a Gaussian of ``sigma`` px over
    its ``valid`` pixels (:func:`smoothed_field`), departs from a plane over
    each ``window`` x ``window`` square (:func:`plane_departure`)."""
    return plane_departure(smoothed_field(t, valid, sigma), window)


def plane_departure(field: np.ndarray, window: int) -> np.ndarray:
    """How far ``field`` departs from a plane over each ``window`` x
    ``window`` square: the RMS (px, (h, w)) of its residuals from their
    least-squares plane there, from box means of the field, its square and
    its products with the pixel coordinates."""
    f = field.astype(np.float64)
    h, w = f.shape
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)

    def mean(a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, cv2.CV_64F, (window, window), borderType=cv2.BORDER_REFLECT)

    m = mean(f)
    along_cols = mean(f * cols) - m * cols
    along_rows = mean(f * rows) - m * rows
    spread = (window * window - 1) / 12.0  # the variance of a window's pixel coordinates
    residual = mean(f * f) - m * m - (along_cols**2 + along_rows**2) / spread
    return np.sqrt(np.maximum(residual, 0.0)).astype(np.float32)


def shaped_measure(reference: np.ndarray, valid: np.ndarray, target: np.ndarray, target_mask: np.ndarray,
                   H: np.ndarray | None, d: np.ndarray, t: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                   window: int, sigma: float, min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """The parallax at the pixels ``rows``, ``cols`` of the field ``t``
    measured again with windows of ``window`` px whose pixels are sampled in
    the second image along the field itself, smoothed by a Gaussian of
    ``sigma`` px over its ``valid`` pixels (:func:`smoothed_field`), shifted
    by -1, 0 and +1 px (:func:`shifted_ncc`): the parabola's vertex, where
    the middle shift scores highest, at least ``min_score`` and higher than
    the square window at the same centre's parallax (every pixel at it), and
    the window stays inside the second image; ``t``'s own value elsewhere.
    Returns those parallaxes (N,) and whether each took the shaped window's
    (N,). The images and ``H``, ``d`` are as for :func:`slanted_measure`.

    Away from steps the surface still bends within a window: over steep
    hills and mountains a square window's pixels lie up to a pixel or more
    off the centre's parallax, the NCC's peak flattens over that spread and
    its vertex wanders within it. With the pixels sampled where their own
    parallaxes put them, the measurement recovers part of what the window
    loses (``scripts/error_budget.py``'s ceiling of windows that know their
    shapes). A plane per window follows the bends less well than the
    smoothed field does, and the field unsmoothed carries its own noise
    into the shape; ``sigma`` trades the two. On flat or planar ground the
    shape is the field's noise alone and the shaped window measures worse
    than the square one (on the smooth ``hills``; shaped windows everywhere
    also made the real Pleiades triplet worse): the square window's score
    at the same parallax decides, since a shape that follows the ground
    makes the views agree better and one made of noise hardly does.
    """
    h, w = t.shape
    du, dv, _, _ = _offsets(window // 2)
    centre = len(du) // 2
    shape_flat = smoothed_field(t, valid, sigma).ravel()
    ref_flat = reference.ravel()
    d_u, d_v = np.ascontiguousarray(d[..., 0]).ravel(), np.ascontiguousarray(d[..., 1]).ravel()
    out = t[rows, cols].astype(np.float32)
    taken = np.zeros(len(rows), bool)
    for start in range(0, len(rows), _CHUNK):
        chunk = slice(start, start + _CHUNK)
        flat, inside = _gather(rows[chunk], cols[chunk], du, dv, (h, w))
        shape = shape_flat.take(flat)
        r, c = np.divmod(flat, w)
        lines = epipolar_lines(H, c.astype(np.float32), r.astype(np.float32), d_u.take(flat), d_v.take(flat))
        a = ref_flat.take(flat)
        (left, middle, right), stays = shifted_ncc(a, target, target_mask, lines, shape, inside)
        square = np.broadcast_to(shape[:, centre : centre + 1], shape.shape)
        (square_score,), _ = shifted_ncc(a, target, target_mask, lines, square, inside, (0.0,))
        ok = stays & (middle >= left) & (middle >= right) & (middle >= min_score) & (middle > square_score)
        out[chunk] = np.where(ok, shape[:, centre] + parabola_offset(left, middle, right), out[chunk])
        taken[chunk] = ok
    return out, taken


def with_backward(forward: Slanted, rows: np.ndarray, cols: np.ndarray, d: np.ndarray, warped: np.ndarray,
                  warped_mask: np.ndarray, reference: np.ndarray, reference_mask: np.ndarray, s: np.ndarray,
                  window: int) -> np.ndarray:
    """The first image's slanted parallaxes ``forward`` at ``rows``, ``cols``
    averaged with the second image's, as :func:`stereo.match.epipolar.both_ways`
    does for the rest of the field; where it measured with two planes.

    The second image's field ``s`` (on the first image's grid, ``warped``
    and ``warped_mask`` the second image there, ``reference`` and
    ``reference_mask`` the first image) is measured again by
    :func:`slanted_measure` at the pixel nearest each match ``w = u + t
    d(u)``, and carried to ``w`` along its plane's slope. Where that
    measurement has two planes too and ``-s(w)`` lies within
    :data:`BACK_AGREE_PX` of ``t``, the parallax is their mean.

    It lowers ``urban``'s height NMAD and leaves ``hills``, the Pleiades
    pair and the motorcycle as they are, since away from steps there are few
    two-plane points (``scripts/bench_run.py``, ``scripts/bench_match.py``;
    figures in BENCHMARKS.md). Measuring the second image's field at the
    four pixels around each match instead (and at one-plane points too)
    gains little for a much longer dense search on ``urban``.
    """
    h, w = s.shape
    pick = np.flatnonzero(forward.two_planes)
    t = forward.t.copy()
    if pick.size == 0:
        return t
    r, c = rows[pick], cols[pick]
    wu = c + t[pick] * d[r, c, 0]
    wv = r + t[pick] * d[r, c, 1]
    pr = np.clip(np.rint(wv).astype(np.intp), 0, h - 1)
    pc = np.clip(np.rint(wu).astype(np.intp), 0, w - 1)
    valid = np.isfinite(s) & (warped_mask > 0)
    back = slanted_measure(warped, valid, reference, reference_mask.astype(np.float32), None, d,
                           np.where(valid, s, 0.0).astype(np.float32), pr, pc, window)
    s_w = back.t + back.slope[:, 0] * (wu - pc) + back.slope[:, 1] * (wv - pr)
    agree = back.two_planes & (np.abs(t[pick] + s_w) < BACK_AGREE_PX)
    t[pick] = both_ways(t[pick], s_w, agree)
    return t
