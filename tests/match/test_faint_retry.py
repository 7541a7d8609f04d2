"""The faint pixels' retries with wider windows (stereo.match.epipolar.faint_windows): which windows are faint, and
a cast shadow, dark and with its fine detail under the noise, matched where the default windows leave it."""

from __future__ import annotations

import cv2
import numpy as np

import stereo.match.epipolar as epipolar
from stereo.config import Config
from stereo.match.epipolar import faint_windows
from stereo.match.pipeline import match_pair

from .synthetic import texture

DISPARITY = 6.0  # the ground's mean disparity; a hill adds up to 4 px (a plane would leave Q undetermined)


def test_faint_windows_are_the_low_contrast_ones():
    rng = np.random.default_rng(0)
    image = rng.normal(0.5, 0.1, (120, 120)).astype(np.float32)
    image[40:80, 40:80] = 0.5 + 0.2 * (image[40:80, 40:80] - 0.5)  # a fifth of the contrast
    textured = np.ones(image.shape, bool)
    textured[:, :10] = False
    faint = faint_windows(image, 11, textured)
    assert faint[50:70, 50:70].all()
    assert not faint[:, 10:35].any() and not faint[:, 85:].any()
    assert not faint[:, :10].any()
    assert not faint_windows(image, 11, np.zeros(image.shape, bool)).any()


def shadow_pair(size=200, radius=45.0):
    """A rectified pair of a hill (disparity DISPARITY px and up to 4 px more) with a disc of cast shadow on the
    ground: dark, its texture's coarse variation kept at 0.25 of its contrast, its fine detail at 0.05, under the
    sensor noise of both images. Returns the images, the disparity (the second image's pixel ``x`` matches ``x +
    disparity(x)``), tie points and the shadow's pixels in the first image."""
    rng = np.random.default_rng(7)
    ground = texture(size + 64, 1).astype(np.float32)
    coarse = cv2.GaussianBlur(ground, (0, 0), 4.0)
    yy, xx = np.mgrid[0 : size + 64, 0 : size + 64].astype(np.float32)
    shadow = (xx - size / 2) ** 2 + (yy - size / 2) ** 2 < radius**2
    ground = np.where(shadow, 0.15 + 0.25 * (coarse - ground.mean()) + 0.05 * (ground - coarse), ground)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    hill = ((x - 0.3 * size) / (0.25 * size)) ** 2 + ((y - 0.6 * size) / (0.3 * size)) ** 2
    disparity = DISPARITY + 4.0 * np.exp(-hill)
    noise = [rng.normal(0, 0.004, (size, size)).astype(np.float32) for _ in range(2)]
    image1 = ground[:size, :size] + noise[0]
    image2 = cv2.remap(ground, x + disparity, y, cv2.INTER_CUBIC) + noise[1]
    to8 = lambda a: np.round(np.clip(a, 0, 1) * 200 + 20).astype(np.float32)  # noqa: E731
    tie1 = np.array([[20.0, 20.0], [180.0, 25.0], [25.0, 175.0], [175.0, 180.0], [30.0, 100.0], [60.0, 120.0]])
    tie2 = tie1 - disparity[tie1[:, 1].astype(int), tie1[:, 0].astype(int), None] * [1.0, 0.0]
    return to8(image1), to8(image2), disparity, tie1, tie2, shadow[:size, :size]


def test_a_cast_shadow_is_matched_with_wider_windows(monkeypatch):
    """Measured: the default windows and their retries match 57 % of the shadow's grid points, 44 % right (within
    1 px); with the faint pixels' wider retries 73 %, 53 % right. The shadow keeps little but its coarse variation,
    so more than half of what the wide windows add is right, not all; outside it nothing changes."""
    image1, image2, disparity, tie1, tie2, shadow = shadow_pair()
    grid = np.zeros(shadow.shape, bool)
    grid[1::2, 1::2] = True
    n_shadow = np.count_nonzero(shadow & grid)
    figures, outside = [], []
    for contrast in (0.0, epipolar.FAINT_CONTRAST):
        monkeypatch.setattr(epipolar, "FAINT_CONTRAST", contrast)
        result = match_pair(image1, image2, tie1, tie2, Config())
        cols, rows = result.uv1[:, 0].astype(int), result.uv1[:, 1].astype(int)
        err = np.abs(result.uv1[:, 0] - result.uv2[:, 0] - disparity[rows, cols])
        inside = shadow[rows, cols]
        figures.append((np.count_nonzero(inside) / n_shadow, np.count_nonzero(inside & (err <= 1.0)) / n_shadow))
        outside.append(np.count_nonzero(~inside))
    (matched_default, right_default), (matched_faint, right_faint) = figures
    assert right_faint > right_default + 0.05, figures
    assert (right_faint - right_default) / (matched_faint - matched_default) > 0.5, figures
    assert outside[1] == outside[0]
