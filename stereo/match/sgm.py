"""Semi-global aggregation of correlation costs where the parallax jumps.

A correlation window that straddles a discontinuity (a building's edge, an
occluding ridge, the rim of a wheel) is won by the more textured side, most
often the nearer surface, which then spreads over the farther one by up to
half a window ("fattening"). A smaller window fattens less but is noisy
alone. This module owns the regularisation that makes a small window usable
in those zones: the small windows' costs of the dense search's candidates
(``1 - NCC``, or the census cost of :mod:`stereo.match.census`) are summed
along four scanline paths (left, right, up, down) with the
semi-global recursion of Hirschmueller (2008, "Stereo processing by
semiglobal matching and mutual information", eq. 13)::

    L_r(p, k) = C(p, k) + min(L_r(p - r, k), L_r(p - r, k +- 1) + P1,
                              min_j L_r(p - r, j) + P2) - min_j L_r(p - r, j)

and ``S(p, k) = sum_r L_r(p, k)``, whose minimum over ``k`` is the match.

The candidates of the hierarchical search are relative: candidate ``k`` of
pixel ``p`` is the parallax ``t0(p) + k`` around the prediction ``t0`` from
the level above. Neighbours' labels are therefore aligned by the rounded
difference of their predictions before they are compared, so that ``P1`` and
``P2`` penalise changes of the parallax itself, not of the label.

The answer is taken only where the first one jumps
(:func:`discontinuity_zone`); the aggregation runs over the whole level, each
scanline step one vectorised operation over all the paths of that direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stereo.config import MatchingConfig

_UNREACHABLE = np.float32(1e4)


@dataclass(frozen=True)
class SemiGlobal:
    """The second choice at discontinuities (config ``matching.discontinuity_*``):
    correlation ``window`` (px), the ``jump_px`` that makes a zone, the
    penalties ``p1``, ``p2`` of eq. 13 in units of the cost, the level size
    (px) above which costs are aggregated on 2 x 2 bins (0: never), and the
    ``cost`` of a window: ``"census"`` (the normalised Hamming distance of
    census codes, in [0, 1]; :mod:`stereo.match.census`) or ``"ncc"``
    (``1 - NCC``, in [0, 2]); the side (px) of the slanted windows that
    measure the sub-pixel parallax near steps again
    (:mod:`stereo.match.slanted`; 0: not at all)."""

    window: int
    jump_px: float
    p1: float
    p2: float
    bin_above_px: int = 0
    cost: str = "census"
    refine_window: int = 0


def semi_global_settings(matching: MatchingConfig) -> SemiGlobal | None:
    """The second choice at discontinuities as ``matching`` configures it (None: off)."""
    m = matching
    if m.discontinuity_window == 0:
        return None
    return SemiGlobal(m.discontinuity_window, m.discontinuity_px, m.discontinuity_p1, m.discontinuity_p2,
                      m.discontinuity_bin_px, m.discontinuity_cost, m.discontinuity_refine_window)


def discontinuity_zone(t: np.ndarray, valid: np.ndarray, window: int, jump_px: float) -> np.ndarray:
    """Valid pixels within half a window of a parallax jump: where the valid
    values of ``t`` range over more than ``jump_px`` inside the ``window`` x
    ``window`` square (invalid pixels, outside the overlap, hold noise)."""
    kernel = np.ones((window, window), np.uint8)
    t = t.astype(np.float32)
    hi = cv2.dilate(np.where(valid, t, -np.inf).astype(np.float32), kernel)
    lo = cv2.erode(np.where(valid, t, np.inf).astype(np.float32), kernel)
    with np.errstate(over="ignore", invalid="ignore"):
        return valid & (hi - lo > jump_px)


def _accumulate(cost: np.ndarray, shift: np.ndarray, p1: float, p2: float, total: np.ndarray, first: bool) -> None:
    """Add the path costs ``L_r`` along the first axis of ``cost`` (steps, K,
    paths) to ``total`` (same shape), or write them there when ``first``.
    The layout is steps first, so that each step is one contiguous block;
    ``shift`` (steps - 1, paths) is the rounded change of the prediction from
    one step to the next, by which the previous step's labels are aligned
    before they are compared."""
    C, K, R = cost.shape
    labels = np.arange(K)[:, None]
    p1, p2 = np.float32(p1), np.float32(p2)
    prev = cost[0].copy()
    if first:
        total[0] = prev
    else:
        total[0] += prev
    scratch = np.empty((K, R), np.float32)
    neighbour = np.empty((K, R), np.float32)
    for c in range(1, C):
        floor = prev.min(axis=0)
        moved = np.flatnonzero(shift[c - 1])  # few paths: the prediction is smooth
        if moved.size:
            if first:
                prev = prev.copy()  # a view of total, which must keep it
            idx = labels + shift[c - 1, moved]
            inside = (idx >= 0) & (idx < K)
            prev[:, moved] = np.where(inside, prev[np.minimum(np.maximum(idx, 0), K - 1), moved], _UNREACHABLE)
        # min(L(k - 1), L(k + 1)) + P1, one-sided at the ends of the range
        neighbour[0] = prev[1]
        neighbour[-1] = prev[-2]
        np.minimum(prev[:-2], prev[2:], out=neighbour[1:-1])
        neighbour += p1
        cur = total[c] if first else scratch
        np.minimum(neighbour, prev, out=cur)
        np.minimum(cur, floor + p2, out=cur)
        cur += cost[c]
        cur -= floor
        if first:
            prev = cur
        else:
            total[c] += cur
            prev, scratch = cur, prev


def _both_ways(cost: np.ndarray, t0: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """``L_r`` summed over both directions of the paths along the first axis
    of ``cost`` (steps, K, paths), ``t0`` (steps, paths)."""
    shift = np.rint(np.diff(t0, axis=0)).astype(np.int64)
    total = np.empty_like(cost)
    _accumulate(cost, shift, p1, p2, total, first=True)
    _accumulate(cost[::-1], -shift[::-1], p1, p2, total[::-1], first=False)
    return total


def aggregate(costs: list[np.ndarray], t0: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """``S = sum_r L_r`` over four paths (along rows and columns, both ways)
    of the cost planes ``costs`` (K planes (h, w), plane ``k`` the cost of
    candidate ``t0 + k - r``), as an (h, K, w) array. ``p1``, ``p2``: the
    penalties of eq. 13, in units of the cost."""
    down = _both_ways(np.stack(costs, axis=1), t0, p1, p2)  # steps = rows
    along = _both_ways(np.stack([cv2.transpose(c) for c in costs], axis=1), cv2.transpose(t0), p1, p2)
    for k in range(len(costs)):
        down[:, k, :] += cv2.transpose(np.ascontiguousarray(along[:, k, :]))
    return down
