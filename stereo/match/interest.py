"""Interest points of the first image (002 section 2, as in STEREOSYS).

The Shi-Tomasi operator (the smaller eigenvalue of the windowed structure
tensor, like Foerstner's roundness-weighted measure it favours corners over
edges) with non-maximum suppression, spread evenly over the image by keeping
at most ``per_cell`` of the strongest points in each square cell.
"""

from __future__ import annotations

import cv2
import numpy as np


def interest_points(
    image: np.ndarray,
    cell: int,
    per_cell: int,
    mask: np.ndarray | None = None,
    border: int = 0,
    block: int = 5,
    rel_threshold: float = 0.02,
) -> np.ndarray:
    """``(N, 2)`` interest points ``(u, v)`` of ``image``, strongest first in
    each cell.

    A point must be a local maximum of the response over 5x5 pixels, at least
    ``rel_threshold`` of the 99th percentile of the response (so blank areas
    give none), inside ``mask`` (eroded by ``border``) and ``border`` pixels
    from the image edge.
    """
    image = np.asarray(image, dtype=np.float32)
    response = cv2.cornerMinEigenVal(image, block, ksize=3)
    peak = cv2.dilate(response, np.ones((5, 5), np.uint8))
    keep = (response >= peak) & (response > rel_threshold * max(np.percentile(response, 99), 1e-12))
    inner = np.zeros_like(keep)
    b = max(border, block // 2 + 1)
    inner[b:-b, b:-b] = True
    keep &= inner
    if mask is not None:
        keep &= cv2.erode(mask.astype(np.uint8), np.ones((2 * b + 1, 2 * b + 1), np.uint8)).astype(bool)
    v, u = np.nonzero(keep)
    if len(u) == 0:
        return np.empty((0, 2))
    strength = response[v, u]
    cells = (v // cell) * (image.shape[1] // cell + 1) + u // cell
    order = np.lexsort((-strength, cells))
    cells_sorted = cells[order]
    first = np.r_[0, np.flatnonzero(np.diff(cells_sorted)) + 1]
    rank = np.arange(len(order)) - np.repeat(first, np.diff(np.r_[first, len(order)]))
    chosen = order[rank < per_cell]
    return np.column_stack([u[chosen], v[chosen]]).astype(float)
