"""cameras_from_fundamental: the realised pair gives back Q (000 Proposition 4.9)."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError
from stereo.geometry.cameras import (
    cameras_from_fundamental,
    cofactor_matrix,
    conditioning_frame,
    factor_fundamental,
)
from stereo.geometry.normalize import skew
from stereo.geometry.residuals import epipolar_distance
from tests.truth import true_fundamental

UTM = (4e5, 7e6, 300.0)



def unit(Q):
    """``Q`` scaled to unit Frobenius norm, its largest entry positive."""
    Q = Q / np.linalg.norm(Q)
    return Q * np.sign(Q.flat[np.argmax(np.abs(Q))])


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), UTM])
def test_realised_pair_gives_back_q(scene_factory, seed, offset):
    scene = scene_factory(n=50, seed=seed, offset=offset)
    Q = true_fundamental(*scene.P)
    P1, P2 = cameras_from_fundamental(Q)
    np.testing.assert_array_equal(P1, np.hstack([np.eye(3), np.zeros((3, 1))]))
    assert np.linalg.cond(P2[:, :3]) < 1e8  # a finite second centre
    Qr = true_fundamental(P1, P2)
    assert np.linalg.norm(unit(Qr) - unit(Q)) < 1e-12
    assert epipolar_distance(Qr, *scene.uv).max() < 1e-6


def test_rank3_estimate_is_replaced_by_closest_rank2(scene_factory):
    scene = scene_factory(n=20, seed=3)
    rng = np.random.default_rng(3)
    Q = unit(true_fundamental(*scene.P)) + 1e-3 * rng.normal(size=(3, 3))
    U, sv, Vt = np.linalg.svd(Q)
    assert sv[2] > 1e-5  # really rank 3
    closest = U @ np.diag([sv[0], sv[1], 0.0]) @ Vt
    Qr = true_fundamental(*cameras_from_fundamental(Q))
    assert np.linalg.norm(unit(Qr) - unit(closest)) < 1e-12


@pytest.mark.parametrize("seed", [0, 4])
def test_factorisation_q_equals_r_s(scene_factory, seed):
    Q = unit(true_fundamental(*scene_factory(n=10, seed=seed).P))
    r, s = np.linalg.svd(Q, compute_uv=False)[:2]
    R, S, t = factor_fundamental(Q)
    np.testing.assert_allclose(R @ S, Q / r, atol=1e-14)
    np.testing.assert_allclose(S, -S.T, atol=1e-15)
    np.testing.assert_allclose(S, skew(t), atol=1e-15)
    assert np.linalg.norm(Q @ t) < 1e-14
    # gamma between r and s keeps cond(R) at r / s, the best possible.
    assert np.linalg.cond(R) == pytest.approx(r / s, rel=1e-9)


def test_002_printed_p2_realises_swapped_singular_values(scene_factory):
    """002 section 2.4 prints P2 = (U diag(r, s, g) E V^T | U (0, 0, g)^T).

    Documented comparison: that camera pair has the fundamental matrix
    U diag(s, r, 0) V^T, not Q (misprint); 000 Proposition 4.9's pair has Q.
    """
    Q = unit(true_fundamental(*scene_factory(n=10, seed=5).P))
    U, sv, Vt = np.linalg.svd(Q)
    r, s = sv[0], sv[1]
    g = 0.5 * (r + s)
    E = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2_002 = np.hstack([U @ np.diag([r, s, g]) @ E @ Vt, (U @ [0.0, 0.0, g])[:, None]])
    Q_002 = true_fundamental(P1, P2_002)
    swapped = U @ np.diag([s, r, 0.0]) @ Vt
    assert np.linalg.norm(unit(Q_002) - unit(swapped)) < 1e-10
    assert np.linalg.norm(unit(Q_002) - unit(Q)) > 0.1
    assert np.linalg.norm(unit(true_fundamental(*cameras_from_fundamental(Q))) - unit(Q)) < 1e-12


def test_cofactor_matrix_is_det_times_inverse_transpose():
    A = np.random.default_rng(0).normal(size=(3, 3))
    np.testing.assert_allclose(cofactor_matrix(A), np.linalg.det(A) * np.linalg.inv(A).T, atol=1e-13)


def test_rank_deficient_q_is_degenerate():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([0.5, -1.0, 2.0])
    with pytest.raises(DegenerateError, match="rank below 2"):
        cameras_from_fundamental(np.outer(a, b))
    with pytest.raises(DegenerateError, match="zero"):
        cameras_from_fundamental(np.zeros((3, 3)))


@pytest.mark.parametrize(
    "Q",
    [np.full((3, 3), np.nan), np.eye(3)[:, :2], np.array([[1.0, 0, 0], [0, np.inf, 0], [0, 0, 0]])],
)
def test_bad_q_is_input_error(Q):
    with pytest.raises(InputError):
        cameras_from_fundamental(Q)


def test_conditioning_frame_whitens_cameras(scene_factory):
    cams = [P / np.linalg.norm(P, axis=1, keepdims=True) for P in scene_factory(n=5, seed=6).P]
    assert np.linalg.cond(np.vstack(cams)) > 100
    S = conditioning_frame(cams)
    stacked = np.vstack([P @ S for P in cams])
    np.testing.assert_allclose(stacked.T @ stacked, np.eye(4), atol=1e-9)


def test_conditioning_frame_rejects_common_centre(scene_factory):
    P = scene_factory(n=5, seed=7).P[0]
    K = np.diag([2.0, 1.5, 1.0])
    with pytest.raises(DegenerateError, match="common centre"):
        conditioning_frame([P, K @ P])
