"""The dense epipolar search: its direction field, and its measurement across the lines against an exact shift."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo.match.epipolar import direction_field, offset_across

from .synthetic import texture


@pytest.mark.parametrize("across", [-0.35, 0.0, 0.2])
def test_offset_across_measures_a_sub_pixel_shift_across_the_lines(across):
    """Second image = first shifted 3 px along the (horizontal) lines and
    ``across`` px across them; searched at t = 3, every offset is ``across``."""
    ref = texture(160, 4)
    shift = np.float32([[1, 0, 3.0], [0, 1, across]])
    target = cv2.warpAffine(ref, shift, ref.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    d = direction_field(ref.shape, np.array([1.0, 0.0, 0.0]))  # lines along +u: n = (0, 1)
    t = np.full(ref.shape, 3.0, np.float32)
    p = offset_across(ref, target, np.ones_like(ref), np.eye(3), d, t, 11)
    inner = p[20:-20, 20:-20]
    assert abs(np.median(inner) - 0.85 * across) < 0.02  # the parabola's pull towards 0 (docstring)
    assert np.percentile(np.abs(inner - across), 90) < 0.12


@pytest.mark.parametrize("epipole", [(3000.0, -500.0, 1.0), (1.0, 0.2, 0.0), (-40.0, 30.0, 0.5)])
def test_direction_field_points_at_the_epipole(epipole):
    e = np.array(epipole)
    d = direction_field((60, 80), e)
    v, u = np.mgrid[0:60, 0:80].astype(float)
    towards = np.dstack([e[0] - e[2] * u, e[1] - e[2] * v])  # e - e_w u, the direction to e from u
    towards /= np.linalg.norm(towards, axis=2, keepdims=True)
    assert d.dtype == np.float32 and d.shape == (60, 80, 2)
    assert np.abs(d - towards).max() < 1e-6
