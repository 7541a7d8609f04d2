"""transfer_epipolar: u'' = Q13 u x Q23 u' (000 section 3)."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError
from stereo.geometry.residuals import epipolar_distance
from stereo.geometry.transfer import transfer_epipolar
from tests.truth import true_fundamental

UTM = (4e5, 7e6, 300.0)



@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), UTM])
@pytest.mark.parametrize("seed", [0, 1])
def test_exact_three_views(scene_factory, offset, seed):
    scene = scene_factory(n=100, views=3, seed=seed, offset=offset)
    P1, P2, P3 = scene.P
    uv3 = transfer_epipolar(true_fundamental(P1, P3), true_fundamental(P2, P3), scene.uv[0], scene.uv[1])
    assert uv3.shape == (100, 2)
    assert np.abs(uv3 - scene.uv[2]).max() < 1e-6


def test_noisy_transfer_lies_on_both_epipolar_lines(scene_factory):
    scene = scene_factory(n=100, views=3, seed=2, noise=0.5)
    P1, P2, P3 = scene.P
    Q13, Q23 = true_fundamental(P1, P3), true_fundamental(P2, P3)
    uv3 = transfer_epipolar(Q13, Q23, scene.noisy[0], scene.noisy[1])
    assert epipolar_distance(Q13, scene.noisy[0], uv3).max() < 1e-6
    assert epipolar_distance(Q23, scene.noisy[1], uv3).max() < 1e-6
    err = np.linalg.norm(uv3 - scene.uv[2], axis=1)
    assert np.median(err) < 2.0  # pixels: the input noise, amplified by the lines' angle
    assert np.median(err) > 0.05


def test_coincident_lines_give_nan():
    """Points on the trifocal plane: both epipolar lines are the same line."""
    Q = np.array([[0.0, 1.0, -2.0], [-1.0, 0.0, 3.0], [2.0, -3.0, 0.0]])
    uv = np.array([[10.0, 20.0], [5.0, -4.0]])
    assert np.all(np.isnan(transfer_epipolar(Q, Q, uv, uv)))


def test_parallel_lines_give_nan():
    """Q u = (1, 0, -u): the vertical line u'' = u, so lines from different u are parallel."""
    Q = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    Q_other = np.array([[0.0, 1.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])  # Q u' = (1 + v', 0, -u')
    uv1 = np.array([[10.0, 20.0], [30.0, 7.0]])
    uv2 = np.array([[40.0, 0.0], [12.0, 3.0]])
    out = transfer_epipolar(Q, Q, uv1, uv2)
    assert np.all(np.isnan(out))
    out = transfer_epipolar(Q, Q_other, uv1, uv2)  # still parallel (both vertical)
    assert np.all(np.isnan(out))


def test_mixed_defined_and_undefined():
    Q13 = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])  # vertical line u'' = u
    Q23 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # horizontal line v'' = v'
    uv1 = np.array([[10.0, 20.0], [30.0, 7.0]])
    uv2 = np.array([[40.0, 5.0], [12.0, 3.0]])
    np.testing.assert_allclose(transfer_epipolar(Q13, Q23, uv1, uv2), [[10.0, 5.0], [30.0, 3.0]], atol=1e-12)
    out = transfer_epipolar(Q13, Q13, uv1, uv2)
    assert np.all(np.isnan(out))


def test_bad_inputs(scene_factory):
    scene = scene_factory(n=10, views=3, seed=3)
    Q13, Q23 = true_fundamental(scene.P[0], scene.P[2]), true_fundamental(scene.P[1], scene.P[2])
    uv1, uv2 = scene.uv[0], scene.uv[1]
    bad = uv1.copy()
    bad[0, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        transfer_epipolar(Q13, Q23, bad, uv2)
    with pytest.raises(InputError, match="same number"):
        transfer_epipolar(Q13, Q23, uv1, uv2[:5])
    with pytest.raises(InputError, match="3x3"):
        transfer_epipolar(Q13[:2], Q23, uv1, uv2)
    with pytest.raises(InputError, match="NaN or infinite"):
        transfer_epipolar(Q13, np.full((3, 3), np.inf), uv1, uv2)
    with pytest.raises(DegenerateError, match="zero"):
        transfer_epipolar(np.zeros((3, 3)), Q23, uv1, uv2)
