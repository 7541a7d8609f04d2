"""The first image brought down to the second's resolution before the finest correlation.

Where the views' scales differ (a scale ratio between the cameras, or
different obliquities), the finer image holds detail the coarser one lost in
its larger pixels. A window of the first image, when it is the finer, then
correlates with a blurred copy of itself: that detail takes part in the NCC
as noise, and the parabola's vertex wanders, the more where the relief bends
the windows. 002 matches at one resolution and is silent on this; the remedy
is the usual one of image registration: blur the finer image to the other's
resolution.

The blur's shape comes from the geometry, its size from the images. With
``J`` the derivative of ``M_I`` (first image to second) and ``J = U S V^T``,
a pixel of the second image covers ``V S^-2 V^T`` of the first (px^2): the
first image is blurred by a Gaussian of covariance ``c^2 V max(S^-2 - 1, 0)
V^T``, along the directions where it is the finer. How large a pixel's
footprint is, optics and all, depends on the cameras (``c`` of about 0.7 for
pixels that integrate over their area behind a lens of half a pixel, about
1 for the mip-mapped renderer of ``stereo synth``), so ``c`` is measured
(:func:`first_image_blur`): it is the one that gives the first image the
ratio of gradient energy to variance (:func:`gradient_ratio`) that the
second has on the first's grid, as the searches sample it. One blur for the
whole pair, measured on a central window, so that every tile is blurred
alike.

The second image is left as it is where it is the finer: blurring it the
same way made the scenes where it is the finer match worse, not better. Only
the finest level is blurred (:func:`stereo.match.dense.match_region`): the
coarser levels only predict, and blurring them too changed which peaks the
searches over the steepest mountains found. ``scripts/bench_corpus.py``
decided both.
"""

from __future__ import annotations

import cv2
import numpy as np

from stereo.geometry.projection import apply_homography, translation
from stereo.match.epipolar import warp_to_first

# The largest footprint scale c (the module's docstring) the measurement
# may choose, and the bisection's steps, to a few thousandths of it.
MAX_SCALE = 2.0
SCALE_STEPS = 10
# The central window of the first image that the scale is measured on (px a side).
SAMPLE_SIDE = 1024
# Blurs whose largest standard deviation is below this (px) are skipped:
# sampled on the pixel grid, such a kernel is the identity to 1e-3.
LEAST_BLUR_PX = 0.25
# The kernel reaches this many standard deviations (at least one pixel).
KERNEL_REACH = 3.0
# Added to a blur's covariance (px^2) so that a blur along one direction
# only is still a kernel on the pixel grid; its weight at the next pixel
# across is exp(-1 / (2 * 0.04)), nothing.
ACROSS_VARIANCE = 0.04


def local_jacobian(M: np.ndarray, u, v) -> np.ndarray:
    """The derivative (..., 2, 2) of the homography ``M`` at ``(u, v)``
    (scalars, or arrays of one shape ``...``)."""
    M = np.asarray(M, float)
    u, v = np.asarray(u, float), np.asarray(v, float)
    w = M[2, 0] * u + M[2, 1] * v + M[2, 2]
    image = np.stack(apply_homography(M, u, v), axis=-1)
    return (M[:2, :2] - image[..., :, None] * M[2, :2]) / w[..., None, None]


def blur_shape(J: np.ndarray) -> np.ndarray:
    """The covariance (2, 2), in (u, v) px^2, of the first image's blur for
    ``c = 1`` (the module's formula), for ``J`` the derivative of the map
    from the first image to the second; zero along the directions where the
    first is the coarser."""
    _, s, Vt = np.linalg.svd(np.asarray(J, float))
    return Vt.T @ np.diag(np.clip(1.0 / s**2 - 1.0, 0.0, None)) @ Vt


def gaussian_kernel(covariance: np.ndarray) -> np.ndarray | None:
    """A normalised, odd-sided kernel of the Gaussian of ``covariance``
    (2, 2) over (u, v) = (column, row); None when its largest standard
    deviation is below :data:`LEAST_BLUR_PX`."""
    covariance = np.asarray(covariance, float)
    largest = float(np.sqrt(np.linalg.eigvalsh(covariance).max()))
    if largest < LEAST_BLUR_PX:
        return None
    half = max(1, int(np.ceil(KERNEL_REACH * largest)))
    v, u = np.mgrid[-half : half + 1, -half : half + 1].astype(float)
    inverse = np.linalg.inv(covariance + ACROSS_VARIANCE * np.eye(2))
    kernel = np.exp(-0.5 * (inverse[0, 0] * u * u + 2.0 * inverse[0, 1] * u * v + inverse[1, 1] * v * v))
    return (kernel / kernel.sum()).astype(np.float32)


def blurred(image: np.ndarray, mask: np.ndarray, kernel: np.ndarray | None) -> np.ndarray:
    """``image`` (float32) convolved with ``kernel`` over its ``mask``'s
    pixels only (a normalised convolution, so that no-data pixels leave the
    grey values beside them alone); pixels outside ``mask`` keep their
    value. ``kernel`` None: ``image`` itself."""
    if kernel is None:
        return image
    weight = np.asarray(mask, dtype=np.float32)
    image = np.asarray(image, dtype=np.float32)
    num = cv2.filter2D(image * weight, cv2.CV_32F, kernel, borderType=cv2.BORDER_REFLECT)
    den = cv2.filter2D(weight, cv2.CV_32F, kernel, borderType=cv2.BORDER_REFLECT)
    inside = (weight > 0) & (den > 1e-6)
    return np.where(inside, num / np.where(inside, den, 1.0), image).astype(np.float32)


def gradient_ratio(image: np.ndarray, mask: np.ndarray) -> float:
    """The mean squared gradient of ``image`` over its variance (px^-2), on
    the ``mask``'s pixels whose 3 x 3 neighbourhood is in it too: how much
    of its variance lies at fine scales."""
    image = np.asarray(image, dtype=np.float32)
    inner = cv2.erode(np.asarray(mask, np.uint8), np.ones((3, 3), np.uint8)) > 0
    if np.count_nonzero(inner) < 2:
        return 0.0
    gu = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gv = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    variance = float(np.var(image[inner]))
    return float(np.mean((gu * gu + gv * gv)[inner])) / variance if variance > 0 else 0.0


def first_image_blur(image1: np.ndarray, mask1: np.ndarray, warped2: np.ndarray, warped_mask: np.ndarray,
                     J: np.ndarray) -> np.ndarray:
    """The covariance (2, 2) of the blur that brings ``image1`` to the
    resolution of ``warped2``, the second image sampled on its grid
    (:func:`stereo.match.epipolar.warp_to_first`), for ``J`` the derivative
    of the map from the first to the second: ``c^2`` times
    :func:`blur_shape`, with ``c`` (at most :data:`MAX_SCALE`) found by
    bisection so that both images have one :func:`gradient_ratio` over the
    pixels both masks keep. Zero where the first is nowhere the finer, or
    already the smoother."""
    shape = blur_shape(J)
    both = np.asarray(mask1, bool) & np.asarray(warped_mask, bool)
    goal = gradient_ratio(warped2, both)
    if not np.any(shape) or gradient_ratio(image1, both) <= goal:
        return np.zeros((2, 2))
    lo, hi = 0.0, MAX_SCALE
    for _ in range(SCALE_STEPS):
        c = 0.5 * (lo + hi)
        if gradient_ratio(blurred(image1, mask1, gaussian_kernel(c * c * shape)), both) > goal:
            lo = c
        else:
            hi = c
    c = 0.5 * (lo + hi)
    return c * c * shape


def central_window(shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """(col0, row0, col1, row1): the central window, at most
    :data:`SAMPLE_SIDE` px a side, of an image of ``shape`` (rows, columns)."""
    h, w = shape
    r0, c0 = max(0, (h - SAMPLE_SIDE) // 2), max(0, (w - SAMPLE_SIDE) // 2)
    return c0, r0, min(w, c0 + SAMPLE_SIDE), min(h, r0 + SAMPLE_SIDE)


def pair_blur(image1: np.ndarray, mask1: np.ndarray, image2: np.ndarray, mask2: np.ndarray, M: np.ndarray
              ) -> np.ndarray:
    """:func:`first_image_blur` measured on the :func:`central_window` of
    ``image1``, with ``image2`` and ``M`` the map from ``image1``'s pixels to
    ``image2``'s (either may be a window of its whole image)."""
    c0, r0, c1, r1 = central_window(image1.shape)
    warped, warped_mask = warp_to_first(image2, mask2, np.asarray(M, float) @ translation(c0, r0),
                                        (r1 - r0, c1 - c0))
    J = local_jacobian(M, (c0 + c1 - 1) / 2.0, (r0 + r1 - 1) / 2.0)
    return first_image_blur(image1[r0:r1, c0:c1], mask1[r0:r1, c0:c1], warped, warped_mask > 0, J)
