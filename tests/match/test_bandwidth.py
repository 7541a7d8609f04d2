"""The first image's blur to the second's resolution, against views rendered at known scales."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo.match import bandwidth
from stereo.match.bandwidth import (
    blur_shape,
    blurred,
    first_image_blur,
    gaussian_kernel,
    gradient_ratio,
    local_jacobian,
    pair_blur,
)
from stereo.match.epipolar import search_level, warp_to_first
from stereo.robust import nmad

from .synthetic import texture

GROUND = 768  # ground cells a side; a view of factor f has GROUND // f pixels a side


def _rotation(degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _view(ground: np.ndarray, factor: int, shift: float, seed: int) -> np.ndarray:
    """The ground shifted by ``shift`` cells along u, seen by pixels of
    ``factor`` x ``factor`` cells (each the mean of its cells) behind a lens
    of 0.5 px, with 0.3 % noise: a camera, not a point sampler."""
    v, u = np.mgrid[0:GROUND, 0:GROUND].astype(np.float32)
    moved = cv2.remap(ground, u + np.float32(shift), v, cv2.INTER_CUBIC)
    side = GROUND // factor
    image = cv2.GaussianBlur(cv2.resize(moved, (side, side), interpolation=cv2.INTER_AREA), (0, 0), 0.5)
    return image + np.random.default_rng(seed).normal(0, 0.003, image.shape).astype(np.float32)


def _views(factor2: int, shift: float = 0.7):
    """The first image (pixels of 2 ground cells) and a second of pixels of
    ``factor2`` cells, its ground shifted by ``shift`` cells; the map ``M``
    from the first's pixels to the second's, and the true parallax along u
    (first-image px) the searches should find from ``M``: pixel ``j`` of a
    view of factor ``f`` is centred on cell ``f j + (f - 1) / 2``."""
    ground = texture(GROUND + 16, seed=5)
    first, second = _view(ground, 2, 0.0, 1), _view(ground, factor2, shift, 2)
    a = 2.0 / factor2
    b = (0.5 - (factor2 - 1) / 2.0) / factor2
    M = np.array([[a, 0.0, b], [0.0, a, b], [0.0, 0.0, 1.0]])
    return first, second, M, -shift / 2.0


def test_blur_shape_follows_the_directions_where_the_first_image_is_finer():
    # The second image half as fine along a direction at 30 degrees, twice as fine across it.
    R = _rotation(30.0)
    J = R @ np.diag([0.5, 2.0]) @ _rotation(-75.0)
    shape = blur_shape(J)
    along = _rotation(75.0)[:, 0]  # the direction of the first image that J shrinks to half
    assert np.allclose(shape, 3.0 * np.outer(along, along), atol=1e-12)
    # Coarser everywhere (any rotation): no blur.
    assert np.allclose(blur_shape(2.0 * _rotation(40.0)), 0.0)


def test_local_jacobian_of_a_homography_is_its_derivative():
    M = np.array([[0.9, 0.2, 10.0], [-0.1, 1.1, -5.0], [2e-4, -1e-4, 1.0]])
    u, v, e = 120.0, 80.0, 1e-4

    def at(x, y):
        p = M @ [x, y, 1.0]
        return p[:2] / p[2]

    numeric = np.column_stack([(at(u + e, v) - at(u - e, v)) / (2 * e), (at(u, v + e) - at(u, v - e)) / (2 * e)])
    assert np.allclose(local_jacobian(M, u, v), numeric, atol=1e-7)


def test_kernel_has_the_covariance_asked():
    along = _rotation(20.0)[:, 0]
    covariance = 1.5 * np.outer(along, along) + 0.3 * np.eye(2)
    kernel = gaussian_kernel(covariance)
    assert kernel.sum() == pytest.approx(1.0, abs=1e-6)
    half = kernel.shape[0] // 2
    v, u = np.mgrid[-half : half + 1, -half : half + 1]
    moments = np.array([[np.sum(kernel * u * u), np.sum(kernel * u * v)],
                        [np.sum(kernel * u * v), np.sum(kernel * v * v)]])
    assert np.allclose(moments, covariance + bandwidth.ACROSS_VARIANCE * np.eye(2), atol=0.02)
    assert gaussian_kernel(0.01 * np.eye(2)) is None


def test_blur_leaves_no_data_out():
    image = np.full((40, 40), 0.6, np.float32)
    mask = np.ones((40, 40), bool)
    mask[:, 25:] = False
    image[~mask] = -3.0  # what normalisation gives a no-data pixel
    out = blurred(image, mask, gaussian_kernel(np.diag([4.0, 1.0])))
    assert np.allclose(out[mask], 0.6, atol=1e-5)
    assert np.all(out[~mask] == -3.0)


@pytest.mark.parametrize("factor2", [3, 4])
def test_the_measured_blur_gives_the_first_image_the_seconds_resolution(factor2):
    """Blurred by the measured covariance, the first image is as smooth as
    the second on its grid (what the measurement equalises), by a blur near
    what the cameras' footprints predict: pixels of f cells behind a lens of
    half a pixel are Gaussians of about sqrt(f^2 / 12 + f^2 / 4) = 0.58 f
    cells, so c = 0.58 (the module's docstring) up to the texture's share of
    noise."""
    first, second, M, _ = _views(factor2)
    warped, warped_mask = warp_to_first(second, np.ones(second.shape, bool), M, first.shape)
    mask = warped_mask > 0
    J = local_jacobian(M, 0.0, 0.0)
    covariance = first_image_blur(first, np.ones(first.shape, bool), warped, mask, J)
    c = np.sqrt(np.trace(covariance) / np.trace(blur_shape(J)))
    assert 0.45 < c < 0.9
    smoother = blurred(first, np.ones(first.shape, bool), gaussian_kernel(covariance))
    assert gradient_ratio(smoother, mask) == pytest.approx(gradient_ratio(warped, mask), rel=0.02)
    # The first image at the second's resolution already: nothing to blur.
    same, _, M_same, _ = _views(2)
    warped_same, mask_same = warp_to_first(same, np.ones(same.shape, bool), M_same, same.shape)
    assert np.allclose(pair_blur(same, np.ones(same.shape, bool), same, np.ones(same.shape, bool), np.eye(3)), 0.0)
    assert np.allclose(first_image_blur(same, np.ones(same.shape, bool), warped_same, mask_same > 0, np.eye(2)), 0.0)


def test_the_blurred_first_image_locates_the_parallax_better():
    """Against a second image of pixels twice as large, the searches'
    parabola finds the true parallax clearly closer from the blurred first
    image than from the sharp one."""
    first, second, M, truth = _views(4)
    d = np.zeros(first.shape + (2,), np.float32)
    d[..., 0] = 1.0
    t0 = np.zeros(first.shape, np.float32)
    inner = np.zeros(first.shape, bool)
    inner[20:-20, 20:-20] = True

    def error(reference):
        t, _, interior, valid, *_ = search_level(reference, second, np.ones(second.shape, np.float32), M, d, t0, 2,
                                                 11, 0.0)
        keep = inner & interior & valid
        return nmad(t[keep] - truth)

    ones = np.ones(first.shape, bool)
    sharp = error(first)
    matched = error(blurred(first, ones, gaussian_kernel(pair_blur(first, ones, second, np.ones(second.shape, bool),
                                                                   M))))
    assert matched < 0.8 * sharp
