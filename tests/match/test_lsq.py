"""The least-squares refinement along the lines (stereo.match.lsq) against a known, bending parallax field."""

import cv2
import numpy as np

from stereo.match.lsq import MAX_CHANGE_PX, refine_along_lines
from stereo.robust import nmad

from .synthetic import texture


def _bending_pair(size: int = 160):
    """A first image that is the second (a real texture) sampled at ``x +
    t(x)`` along the rows, under another gain and offset, with ``t`` a field
    that bends within a window (up to 0.6 px per px), and its ``t``."""
    image2 = texture(size + 32, 4)[:size, :size + 32].astype(np.float32)
    v, u = np.mgrid[0:size, 0:size].astype(np.float32)
    t = (6.0 + 4.0 * np.sin(2 * np.pi * u / 40.0) * np.cos(2 * np.pi * v / 50.0)).astype(np.float32)
    image1 = 1.3 * cv2.remap(image2, u + t, v, cv2.INTER_CUBIC) + 0.1
    d = np.zeros((size, size, 2), np.float32)
    d[..., 0] = 1.0
    return image1.astype(np.float32), image2, d, t


def test_the_refinement_finds_a_bending_field_a_window_misses():
    """From the field a 9 x 9 window's match approximates (the true field's
    box mean) plus noise, the refined field errs a fraction of what it
    started with, away from the image's edges."""
    image1, image2, d, t = _bending_pair()
    rng = np.random.default_rng(0)
    start = cv2.blur(t, (9, 9)) + rng.normal(0.0, 0.1, t.shape).astype(np.float32)
    refine = np.ones(t.shape, bool)
    ones1, ones2 = np.ones(image1.shape, bool), np.ones(image2.shape, bool)
    refined = refine_along_lines(image1, ones1, image2, ones2, None, d, start, refine, 2.0)
    inner = (slice(16, -16), slice(16, -16))
    before = np.abs(start - t)[inner]
    after = np.abs(refined - t)[inner]
    assert np.median(after) < 0.2 * np.median(before)
    assert np.median(after) < 0.04
    assert nmad((refined - t)[inner]) < 0.06


def test_pixels_not_refined_and_lost_pixels_keep_their_parallax():
    """Pixels outside ``refine`` keep their parallax to the bit; a block
    started 3 px off the surface (no surface to follow from there) keeps its
    start rather than moving more than MAX_CHANGE_PX."""
    image1, image2, d, t = _bending_pair()
    start = t.copy()
    start[60:90, 60:90] += 3.0
    refine = np.ones(t.shape, bool)
    refine[:, :40] = False
    ones1, ones2 = np.ones(image1.shape, bool), np.ones(image2.shape, bool)
    refined = refine_along_lines(image1, ones1, image2, ones2, None, d, start, refine, 2.0)
    np.testing.assert_array_equal(refined[:, :40], start[:, :40])
    assert np.all(np.abs(refined - start) < MAX_CHANGE_PX)
    assert np.median(np.abs(refined[110:140, 60:140] - t[110:140, 60:140])) < 0.08
