"""The census transform and its Hamming cost, for small windows at discontinuities.

The census transform (Zabih and Woodfill 1994, "Non-parametric local
transforms for computing visual correspondence") codes each pixel by one bit
per neighbour in its window: whether the neighbour is darker than the centre.
Two windows are compared by the Hamming distance of their codes. This module
owns that transform and cost, the alternative to ``1 - NCC`` for the second
choice at parallax discontinuities (:mod:`stereo.match.sgm`).

Why it is offered there: in NCC each pixel counts by its squared contrast, so
the one high-contrast edge of a nearer surface can carry a whole window that
straddles it, and the surface spreads over its background ("fattening"). In
the census each neighbour counts by one bit, whatever its contrast, so the
far side of the edge keeps its share of the window. Hirschmueller and
Scharstein (2009, "Evaluation of stereo matching costs on images with
radiometric differences") found it the most robust of the costs they
compared. Here, against ``1 - NCC`` of the same windows, it lowers the
share of large errors on Middlebury's motorcycle (``scripts/bench_match.py``)
and the height NMAD of ``urban`` and of the Pleiades pair
(``scripts/bench_run.py``); the smooth ``hills`` lose a little. The figures
of the default are in BENCHMARKS.md.
"""

from __future__ import annotations

import cv2
import numpy as np

# Neighbours sampled per axis: at most 7 x 7 - 1 = 48 bits per code; larger
# windows are sampled sparsely over their whole extent.
MAX_SAMPLES = 7


def census_offsets(size: int) -> np.ndarray:
    """Integer offsets (one per axis, symmetric, with 0) of the neighbours
    of a ``size`` x ``size`` window (``size`` odd): every pixel up to 7 px,
    7 evenly spread ones beyond."""
    r = size // 2
    return np.unique(np.rint(np.linspace(-r, r, min(size, MAX_SAMPLES))).astype(int))


def census(image: np.ndarray, size: int) -> np.ndarray:
    """The census codes of ``image`` as (bytes, h, w) uint8 planes: bit ``j``
    (bit ``j % 8`` of plane ``j // 8``) is set where neighbour ``j`` of the
    ``size`` x ``size`` window (:func:`census_offsets`, row-major, the
    centre left out) is darker than the centre; edges are reflected.

    Byte planes rather than one integer per pixel, because OpenCV's
    comparisons and bitwise operations on them are several times faster
    than numpy's on 64-bit codes."""
    offsets = census_offsets(size)
    r = int(offsets[-1])
    h, w = image.shape
    padded = cv2.copyMakeBorder(image, r, r, r, r, cv2.BORDER_REFLECT)
    bits = len(offsets) ** 2 - 1
    codes = np.zeros(((bits + 7) // 8, h, w), np.uint8)
    bit = 0
    for dv in offsets:
        for du in offsets:
            if du == 0 and dv == 0:
                continue
            darker = cv2.compare(padded[r + dv : r + dv + h, r + du : r + du + w], image, cv2.CMP_LT)
            plane = codes[bit // 8]
            cv2.bitwise_or(plane, 1 << (bit % 8), dst=plane, mask=darker)
            bit += 1
    return codes


def hamming_cost(codes: np.ndarray, target: np.ndarray, target_mask: np.ndarray, size: int,
                 out: np.ndarray | None = None) -> np.ndarray:
    """The census cost of every window of the reference (``codes``, from
    :func:`census`) against ``target`` sampled on the same grid: the Hamming
    distance over the number of bits, in [0, 1]; 1 where the window reaches
    outside ``target_mask`` (0/1, uint8 or float). Written into ``out`` (float32) if given."""
    bits = len(census_offsets(size)) ** 2 - 1
    # The set bits of all byte planes in one call each (numpy's popcount), then their sum: at most 48 bits.
    differ = np.bitwise_xor(codes, census(target, size))
    distance = np.bitwise_count(differ, out=differ).sum(axis=0, dtype=np.uint8)
    cost = np.divide(distance, np.float32(bits), out=out, dtype=np.float32)
    mask = target_mask if target_mask.dtype == np.uint8 else target_mask.astype(np.float32)
    outside = cv2.erode(mask, np.ones((size, size), np.uint8), borderType=cv2.BORDER_REFLECT) <= 0.5
    np.copyto(cost, np.float32(1.0), where=outside)
    return cost
