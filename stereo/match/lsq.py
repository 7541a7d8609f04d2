"""Least-squares refinement of the finest parallax field along the epipolar lines.

Owns :func:`refine_along_lines`: the field of every pixel moved, a few
Gauss-Newton steps at a time, to where the first image and the second,
sampled along the field itself, agree in the least-squares sense over a
Gaussian neighbourhood (Lucas and Kanade's registration, 1981, in one
dimension along the lines; photogrammetry's least-squares matching, Gruen
1985, with the shape of each window given by the field rather than by an
affine model). 002 matches by correlation at the grid points and is silent
on this.

Why. A correlation window is shifted as a whole: where the parallax bends
within it (steep slopes seen obliquely) its pixels lie off their matches and
the peak wanders, and windows warped along a field measure that field's own
error back into the match (:func:`stereo.match.dense._second_pass`). Here
each pixel's sample follows its own parallax, so the field that comes out is
the one whose own samples agree, to the aggregation's scale.

The choices, each decided against synthetic truth (the mountains of
``scripts/bench_corpus.py --mountains`` and its corpus):

* The second image is sampled along the field first and normalised (local
  mean and deviation over a Gaussian of :data:`NORM_SIGMA` px) on the first
  image's grid, as the first is: normalised in its own frame, its windows
  cover other ground where the views' scales differ, and the scenes with a
  scale ratio of 1.5 measured worse than before the refinement.
* The field is smoothed (:data:`SMOOTH_SIGMA` px, over the pixels refined)
  after every step: the steps alone leave the field's fine-scale noise, which
  their Gaussian sums hardly see, and started from the true field they
  drifted from it step after step.
* It starts from the matcher's field as it is, not smoothed, so that steps
  stay steps; each step moves a pixel by at most :data:`MAX_STEP_PX` and a
  pixel that ends more than :data:`MAX_CHANGE_PX` from where it started
  keeps its match (no surface to follow there).
"""

from __future__ import annotations

import cv2
import numpy as np

from stereo.match.epipolar import along_lines, epipolar_lines
from stereo.match.slanted import smoothed_field

ITERATIONS = 6
NORM_SIGMA = 3.0
SMOOTH_SIGMA = 0.7
MAX_STEP_PX = 0.5
MAX_CHANGE_PX = 1.0
_VARIANCE_FLOOR = 1e-12
_WEAK = 1e-3  # a Gaussian sum of g^2 below this: no texture along the line, no step


def _normalised(image: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """``image`` less its local mean over a Gaussian of ``sigma`` px, and its
    local standard deviation there (both float32 (h, w))."""
    mean = cv2.GaussianBlur(image, (0, 0), sigma)
    spread = np.sqrt(np.maximum(cv2.GaussianBlur(image * image, (0, 0), sigma) - mean * mean, _VARIANCE_FLOOR))
    return image - mean, spread


def refine_along_lines(image1: np.ndarray, mask1: np.ndarray, image2: np.ndarray, mask2: np.ndarray,
                       H: np.ndarray | None, d: np.ndarray, t: np.ndarray, refine: np.ndarray, sigma: float
                       ) -> np.ndarray:
    """The parallax field ``t`` (h, w) of ``image1`` (the first image's
    finest level) refined at the pixels ``refine`` (bool (h, w)), as the
    module says: each step samples ``image2`` (``mask2`` its valid pixels)
    at ``H (x + t d)`` and at ``t +- 0.5`` (the derivative along the line,
    through ``H`` as :func:`stereo.match.epipolar.search_level` sees it;
    ``H`` None: the identity), normalises both images on the first's grid,
    and moves ``t`` by ``G * (g r) / G * (g^2)`` (``g`` the derivative, ``r``
    the residual, ``G`` a Gaussian of ``sigma`` px over the refined pixels
    whose samples lie in both masks). Pixels outside ``refine`` keep their
    parallax and take no part in the sums."""
    h, w = t.shape
    u, v = np.arange(w, dtype=np.float32)[None, :], np.arange(h, dtype=np.float32)[:, None]
    base, step = epipolar_lines(H, u, v, d[..., 0], d[..., 1])
    reference, spread1 = _normalised(image1.astype(np.float32), NORM_SIGMA)
    reference /= spread1
    target = image2.astype(np.float32)
    target_mask = (np.asarray(mask2) > 0).astype(np.uint8)
    inside1 = np.asarray(mask1) > 0
    start = t.astype(np.float32)
    f = start.copy()

    def sampled(positions: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        return cv2.remap(target, *positions, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    for _ in range(ITERATIONS):
        here = along_lines(base, step, f)
        seen = cv2.remap(target_mask, *here, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
        centred, spread2 = _normalised(sampled(here), NORM_SIGMA)
        ahead, behind = along_lines(base, step, f + np.float32(0.5)), along_lines(base, step, f - np.float32(0.5))
        g = (sampled(ahead) - sampled(behind)) / spread2
        weight = (refine & seen & inside1).astype(np.float32)
        r = reference - centred / spread2
        num = cv2.GaussianBlur(weight * g * r, (0, 0), sigma)
        den = cv2.GaussianBlur(weight * g * g, (0, 0), sigma)
        move = np.clip(num / np.maximum(den, _WEAK), -MAX_STEP_PX, MAX_STEP_PX)
        f = np.where(refine & (den > _WEAK), f + move, f).astype(np.float32)
        f = np.where(refine, smoothed_field(f, refine, SMOOTH_SIGMA), f).astype(np.float32)
    keep = refine & (np.abs(f - start) < MAX_CHANGE_PX)
    return np.where(keep, f, start).astype(np.float32)
