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
scanline step one vectorised operation over the paths of all four directions.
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


def _path_sums(directions: list[tuple[np.ndarray, np.ndarray, np.ndarray]], p1: float, p2: float) -> None:
    """Add the path costs ``L_r`` of every direction to its output: each of
    ``directions`` is ``(cost, shift, out)``, ``cost`` (steps, K, paths) the
    costs in the order of the steps, ``shift`` (steps - 1, paths) the
    rounded change of the prediction from one step to the next, by which the
    previous step's labels are aligned before they are compared, and ``out``
    (steps, K, paths) where ``L_r`` is added.

    All directions run in one recursion over their paths side by side, the
    longest first (the paths still running are then a prefix), so that each
    step is one set of array operations over the paths of all four
    directions instead of one set per direction, a quarter of the calls."""
    directions = sorted(directions, key=lambda d: -d[0].shape[0])
    K = directions[0][0].shape[1]
    widths = [cost.shape[2] for cost, _, _ in directions]
    starts = np.concatenate([[0], np.cumsum(widths)])
    steps = max(len(cost) for cost, _, _ in directions)
    # Paths still running at each step: a prefix, since the longest come first.
    running = [int(starts[sum(len(cost) > c for cost, _, _ in directions)]) for c in range(steps)]
    # The few paths whose prediction moves at a step (it is smooth), in the
    # order of the steps, and by how much.
    shifts = [sh for _, sh, _ in directions]
    found = [np.nonzero(sh) for sh in shifts]  # (steps, paths) of each direction
    moved_step = np.concatenate([step for step, _ in found])
    order = np.argsort(moved_step, kind="stable")
    moved_path = np.concatenate([path + a for (_, path), a in zip(found, starts[:-1], strict=True)])[order]
    moved_shift = np.concatenate([sh[st, path] for sh, (st, path) in zip(shifts, found, strict=True)])[order]
    bounds = np.searchsorted(moved_step[order], np.arange(steps))
    labels = np.arange(K)[:, None]
    p1, p2 = np.float32(p1), np.float32(p2)
    # The previous step's L between two rows of +inf, so that min(L(k - 1),
    # L(k + 1)) is one operation, one-sided at the ends of the range.
    prev = np.full((K + 2, int(starts[-1])), np.inf, np.float32)
    cur_all = prev.copy()
    neighbour_all = np.empty((K, int(starts[-1])), np.float32)
    for (cost, _, out), a, b in zip(directions, starts[:-1], starts[1:], strict=True):
        prev[1:-1, a:b] = cost[0]
        out[0] += prev[1:-1, a:b]
    for c in range(1, steps):
        n = running[c]
        last = prev[1:-1, :n]
        floor = last.min(axis=0)
        moved = moved_path[bounds[c - 1] : bounds[c]]
        if moved.size:
            idx = labels + moved_shift[bounds[c - 1] : bounds[c]]
            inside = (idx >= 0) & (idx < K)
            last[:, moved] = np.where(inside, last[np.minimum(np.maximum(idx, 0), K - 1), moved], _UNREACHABLE)
        neighbour = np.minimum(prev[:-2, :n], prev[2:, :n], out=neighbour_all[:, :n])
        neighbour += p1
        cur = cur_all[1:-1, :n]
        np.minimum(neighbour, last, out=cur)
        np.minimum(cur, floor + p2, out=cur)
        for (cost, _, out), a, b in zip(directions, starts[:-1], starts[1:], strict=True):
            if b <= n:
                cur[:, a:b] += cost[c]
        cur -= floor
        for (cost, _, out), a, b in zip(directions, starts[:-1], starts[1:], strict=True):
            if b <= n:
                out[c] += cur[:, a:b]
        prev, cur_all = cur_all, prev


def aggregate(costs: np.ndarray | list[np.ndarray], t0: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """``S = sum_r L_r`` over four paths (along rows and columns, both ways)
    of the cost planes ``costs`` (K planes (h, w), plane ``k`` the cost of
    candidate ``t0 + k - r``; a (K, h, w) array or a list), as an (h, K, w)
    array. ``p1``, ``p2``: the penalties of eq. 13, in units of the cost."""
    # The steps along the columns read the planes in place (a view, strided
    # over the labels), those along the rows a transposed copy: one cost
    # volume more than the planes, as many as summing one way after the other.
    planes = np.asarray(costs)
    down = planes.transpose(1, 0, 2)  # (h, K, w): steps = rows
    along = np.stack([cv2.transpose(c) for c in planes], axis=1)  # (w, K, h): steps = columns
    h, K, w = down.shape
    shift_down = np.rint(np.diff(t0, axis=0)).astype(np.int32)
    shift_along = np.rint(np.diff(cv2.transpose(t0), axis=0)).astype(np.int32)
    # Each pixel's two sums of a kind start from 0 and get its two paths in
    # either order, so that both, then S, are the same to the last bit as
    # summing one whole direction after the other.
    S = np.zeros((h, K, w), np.float32)
    S_along = np.zeros((w, K, h), np.float32)
    _path_sums([(down, shift_down, S), (down[::-1], -shift_down[::-1], S[::-1]),
                (along, shift_along, S_along), (along[::-1], -shift_along[::-1], S_along[::-1])], p1, p2)
    for k in range(K):
        S[:, k, :] += cv2.transpose(np.ascontiguousarray(S_along[:, k, :]))
    return S
