"""Rotation- and scale-invariant feature matches for the sparse stage.

Owns the sparse stage's second way in (issue 16): where correlation of the
interest points through the tie points' ``M_I`` cannot bootstrap (too few
matches, or a ``Q`` that puts the tie points far from their lines), SIFT
keypoints (OpenCV's, whose descriptors do not care about the rotation and
scale between the views) are matched by Lowe's ratio test and a mutual check.
The matches come back in level-0 pixels; whoever uses them fits ``Q``
robustly and checks it against the tie points (:mod:`stereo.match.pipeline`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# SIFT runs on the finest pyramid level of at most this many pixels: its
# cost grows with the pixels, and a level of this size still yields far more
# matches than Q needs (a large image is never searched whole); each image
# chooses its own level, since SIFT does not need the two at one scale.
FEATURE_MAX_PIXELS = 1_500_000

# Keypoints kept per image (the strongest), which bounds the matching's
# quadratic cost.
MAX_KEYPOINTS = 8000

# Lowe's ratio test: the best descriptor distance below this share of the
# second best.
SIFT_RATIO = 0.8

# OpenCV's SIFT finds keypoints on the image upsampled twice (by a resize
# whose pixel centres sit at 2 u + 0.5) and halves their positions, which
# leaves them a quarter pixel right of and below the project's pixel centres
# at every octave: measured by the test that matches an image with itself
# turned by 180 degrees (tests/match/test_sparse.py).
SIFT_OFFSET_PX = 0.25

# Keypoints this close (px of the level searched) to no data are left out:
# their descriptors would see the border, which differs between the views.
BORDER_PX = 8


@dataclass(frozen=True)
class FeatureMatches:
    """SIFT matches ``uv1``, ``uv2`` (N, 2) in level-0 pixels, their ratio
    ``ratio`` (N,) (best over second-best distance; smaller is surer), and
    the pyramid level each image was searched at."""

    uv1: np.ndarray
    uv2: np.ndarray
    ratio: np.ndarray
    levels: tuple[int, int]


def feature_level(pyramid: list[np.ndarray], max_pixels: int = FEATURE_MAX_PIXELS) -> int:
    """The finest level of ``pyramid`` with at most ``max_pixels`` pixels (the coarsest if none has)."""
    for level, image in enumerate(pyramid):
        if image.size <= max_pixels:
            return level
    return len(pyramid) - 1


def _as_uint8(image: np.ndarray) -> np.ndarray:
    """A normalised image (about [0, 1], :func:`~stereo.match.pyramid.normalize_radiometry`) as 8 bits."""
    return np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)


def _keypoints(image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoint positions (K, 2) and descriptors (K, 128) inside ``mask``."""
    inner = cv2.erode(mask.astype(np.uint8), np.ones((2 * BORDER_PX + 1, 2 * BORDER_PX + 1), np.uint8))
    sift = cv2.SIFT_create(nfeatures=MAX_KEYPOINTS)
    keypoints, descriptors = sift.detectAndCompute(_as_uint8(image), inner)
    if descriptors is None or len(keypoints) == 0:
        return np.empty((0, 2)), np.empty((0, 128), np.float32)
    return np.array([k.pt for k in keypoints], float) - SIFT_OFFSET_PX, descriptors


def _ratio_matches(d1: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indices into ``d1`` and ``d2`` of the matches that pass the ratio test
    both ways and are each other's best, with their forward ratios."""
    if len(d1) < 2 or len(d2) < 2:
        return np.empty(0, int), np.empty(0, int), np.empty(0)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(d1, d2, k=2)
    backward = matcher.knnMatch(d2, d1, k=1)
    best = np.array([[m[0].trainIdx, m[0].distance, m[1].distance] for m in forward if len(m) == 2])
    if len(best) == 0:
        return np.empty(0, int), np.empty(0, int), np.empty(0)
    query = np.array([m[0].queryIdx for m in forward if len(m) == 2])
    train = best[:, 0].astype(int)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = best[:, 1] / best[:, 2]
    back = np.array([m[0].trainIdx for m in backward])
    keep = (ratio < SIFT_RATIO) & (back[train] == query)
    return query[keep], train[keep], ratio[keep]


def feature_matches(pyr1: list[np.ndarray], masks1: list[np.ndarray], pyr2: list[np.ndarray],
                    masks2: list[np.ndarray], max_pixels: int = FEATURE_MAX_PIXELS) -> FeatureMatches:
    """SIFT matches between two normalised pyramids (with their valid masks),
    each image searched at :func:`feature_level`; positions in level-0 pixels
    (002's pyramid convention: level ``l``'s pixel ``i`` is level 0's ``2**l i``)."""
    l1, l2 = feature_level(pyr1, max_pixels), feature_level(pyr2, max_pixels)
    p1, d1 = _keypoints(pyr1[l1], masks1[l1])
    p2, d2 = _keypoints(pyr2[l2], masks2[l2])
    i1, i2, ratio = _ratio_matches(d1, d2)
    return FeatureMatches(p1[i1] * 2.0**l1, p2[i2] * 2.0**l2, ratio, (l1, l2))
