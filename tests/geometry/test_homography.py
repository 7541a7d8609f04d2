"""Tests of M_I: the DLT of 002 eq. (8), the constraint matrix of eq. (11) and
the Q-compatible M_I of 002 section 2.3, against synthetic cameras."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.fundamental import fundamental_from_matches
from stereo.geometry.homography import (
    constraint_matrix,
    dlt_matrix,
    homography_from_matches_compatible,
    homography_from_matches,
)
from stereo.geometry.normalize import apply_transform, normalize_points
from tests.truth import true_fundamental

PLANE_Z = 7.0



def plane_homography(P1, P2, z0):
    """Homography of the plane ``z = z0`` from the first image to the second (002 eq. (6))."""
    H1 = np.column_stack([P1[:, 0], P1[:, 1], z0 * P1[:, 2] + P1[:, 3]])
    H2 = np.column_stack([P2[:, 0], P2[:, 1], z0 * P2[:, 2] + P2[:, 3]])
    return H2 @ np.linalg.inv(H1)


def same_up_to_scale(A, B):
    """Frobenius distance of ``A`` and ``B`` each scaled to unit norm, best sign."""
    A = A / np.linalg.norm(A)
    B = B / np.linalg.norm(B)
    return min(np.linalg.norm(A - B), np.linalg.norm(A + B))


def skew_defect(M, Q):
    """``||sym(M^T Q)|| / (||M|| ||Q||)``: zero when ``M^T Q`` is skew-symmetric."""
    S = M.T @ Q
    return np.linalg.norm(S + S.T) / 2.0 / (np.linalg.norm(M) * np.linalg.norm(Q))


def planar_scene(scene_factory, n=60, noise=0.0, seed=0):
    return scene_factory(n=n, noise=noise, seed=seed, relief=0.0, offset=(0.0, 0.0, PLANE_Z))


# --- homography_from_matches -------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dlt_exact_for_planar_scene(scene_factory, seed):
    scene = planar_scene(scene_factory, seed=seed)
    M = homography_from_matches(scene.uv[0], scene.uv[1])
    H = plane_homography(*scene.P, PLANE_Z)
    assert same_up_to_scale(M, H) < 1e-9
    assert M[2, 2] == pytest.approx(1.0, abs=1e-15)
    assert np.abs(apply_transform(M, scene.uv[0]) - scene.uv[1]).max() < 1e-7


def test_dlt_second_row_uses_v_prime(scene_factory):
    # 002 eq. (8) as printed has u'_i in its second row. The corrected system
    # (v'_i) holds exactly for the true homography; the printed one, solved the
    # same way, gives a matrix that does not map the points at all.
    scene = planar_scene(scene_factory, n=12)
    x1, T1 = normalize_points(scene.uv[0])
    x2, T2 = normalize_points(scene.uv[1])
    A = dlt_matrix(x1, x2)
    Hn = T2 @ plane_homography(*scene.P, PLANE_Z) @ np.linalg.inv(T1)
    assert np.abs(A @ Hn.ravel()).max() < 1e-12 * np.linalg.norm(Hn)
    printed = A.copy()
    printed[12:, 6:] = -x2[:, :1] * np.column_stack([x1, np.ones(12)])
    M_printed = np.linalg.solve(T2, np.linalg.svd(printed)[2][-1].reshape(3, 3) @ T1)
    assert np.abs(apply_transform(M_printed, scene.uv[0]) - scene.uv[1]).max() > 10.0


def test_dlt_minimal_four_points(scene_factory):
    scene = planar_scene(scene_factory, n=4, seed=3)
    M = homography_from_matches(scene.uv[0], scene.uv[1])
    assert same_up_to_scale(M, plane_homography(*scene.P, PLANE_Z)) < 1e-9


def test_dlt_agrees_with_opencv_on_noisy_data(scene_factory):
    scene = planar_scene(scene_factory, n=100, noise=0.5, seed=4)
    M = homography_from_matches(scene.noisy[0], scene.noisy[1])
    M_cv, _ = cv2.findHomography(scene.noisy[0], scene.noisy[1], 0)
    ours, theirs = apply_transform(M, scene.uv[0]), apply_transform(M_cv, scene.uv[0])
    assert np.sqrt(np.mean(np.sum((ours - theirs) ** 2, axis=1))) < 0.1
    # Both within the noise of the truth.
    for est in (ours, theirs):
        assert np.sqrt(np.mean(np.sum((est - scene.uv[1]) ** 2, axis=1))) < 0.5


def test_dlt_is_invariant_to_swapping_images(scene_factory):
    scene = planar_scene(scene_factory, n=30, seed=5)
    forward = homography_from_matches(scene.uv[0], scene.uv[1])
    backward = homography_from_matches(scene.uv[1], scene.uv[0])
    assert same_up_to_scale(forward @ backward, np.eye(3)) < 1e-9


def test_dlt_three_of_four_collinear():
    uv1 = np.array([[0.0, 0.0], [100.0, 100.0], [200.0, 200.0], [0.0, 300.0]])
    uv2 = uv1 + [5.0, -3.0]
    with pytest.raises(DegenerateError, match="collinear"):
        homography_from_matches(uv1, uv2)


def test_dlt_all_but_one_collinear_of_many():
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 500, 9)
    uv1 = np.vstack([np.column_stack([t, 2 * t + 10]), [[40.0, 400.0]]])
    uv2 = uv1 * 1.1 + 20.0
    with pytest.raises(DegenerateError, match="9 of 10"):
        homography_from_matches(uv1, uv2)


def test_dlt_all_collinear_in_second_image():
    rng = np.random.default_rng(1)
    uv1 = rng.uniform(0, 1000, (12, 2))
    uv2 = np.column_stack([uv1[:, 0], 0.5 * uv1[:, 0] + 3.0])
    with pytest.raises(DegenerateError, match="uv2: all 12 points are collinear"):
        homography_from_matches(uv1, uv2)


def test_dlt_coincident_points():
    uv = np.full((6, 2), 250.0)
    with pytest.raises(DegenerateError, match="coincide"):
        homography_from_matches(uv, uv + 1.0)


@pytest.mark.parametrize(
    ("uv1", "uv2", "error", "message"),
    [
        (np.zeros((3, 2)), np.zeros((3, 2)), NotEnoughMatchesError, "at least 4 correspondences"),
        (np.ones((5, 2)), np.ones((6, 2)), InputError, "same number of points"),
        (np.ones((5, 3)), np.ones((5, 3)), InputError, r"expected an \(N, 2\) array"),
        (np.array([[0, 0], [1, 0], [0, 1], [np.nan, 1]]), np.eye(4, 2), InputError, "NaN"),
    ],
)
def test_dlt_bad_input(uv1, uv2, error, message):
    with pytest.raises(error, match=message):
        homography_from_matches(uv1, uv2)


# --- constraint_matrix ----------------------------------------------------------------------


def normalised_fundamental(scene):
    """The true ``Q`` in the normalised frames of the scene's points, ``T2^-T Q T1^-1``."""
    _, T1 = normalize_points(scene.uv[0])
    _, T2 = normalize_points(scene.uv[1])
    Qn = np.linalg.inv(T2).T @ true_fundamental(*scene.P) @ np.linalg.inv(T1)
    return Qn / np.linalg.norm(Qn), T1, T2


@pytest.mark.parametrize("seed", [6, 7])
def test_constraint_matrix_has_rank_5(scene_factory, seed):
    Qn, _, _ = normalised_fundamental(scene_factory(n=30, seed=seed))
    s = np.linalg.svd(constraint_matrix(Qn), compute_uv=False)
    assert s[4] > 1e-2 * s[0]
    assert s[5] < 1e-14 * s[0]


def test_constraint_matrix_is_the_symmetric_part_of_mt_q():
    # B vec(M) lists (M^T Q)_ij + (M^T Q)_ji for ij = 11, 22, 33, 12, 13, 23 (002 eq. (11)).
    rng = np.random.default_rng(7)
    M, Q = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    S = M.T @ Q + Q.T @ M
    expected = np.array([S[0, 0] / 2, S[1, 1] / 2, S[2, 2] / 2, S[0, 1], S[0, 2], S[1, 2]])
    assert np.allclose(constraint_matrix(Q) @ M.ravel(), expected, rtol=1e-12, atol=1e-12)


def test_plane_homography_satisfies_the_constraints(scene_factory):
    scene = scene_factory(n=10, seed=8)
    H = plane_homography(*scene.P, PLANE_Z)
    B = constraint_matrix(true_fundamental(*scene.P))
    assert np.abs(B @ (H.ravel() / np.linalg.norm(H))).max() < 1e-12


# --- homography_from_matches_compatible ------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compatible_is_skew_and_maps_onto_epipolar_lines(scene_factory, seed):
    scene = scene_factory(n=80, noise=0.5, seed=seed)
    Q = fundamental_from_matches(scene.noisy[0], scene.noisy[1])
    M = homography_from_matches_compatible(scene.noisy[0], scene.noisy[1], Q)
    assert skew_defect(M, Q) < 1e-12
    # M u on Q u for every u, also far from the matches: distance in pixels.
    u = np.column_stack([np.random.default_rng(seed).uniform(-2000, 3000, (500, 2)), np.ones(500)])
    lines = u @ Q.T
    mapped = u @ M.T
    dist = np.abs(np.sum(lines * mapped, axis=1)) / mapped[:, 2] / np.hypot(lines[:, 0], lines[:, 1])
    assert np.abs(dist).max() < 1e-8


def test_compatible_skew_survives_denormalisation(scene_factory):
    # M^T Q = T1^T (Mn^T Qn) T1 with Qn = T2^-T Q T1^-1 and Mn = T2 M T1^-1:
    # skew in the normalised frames and in pixels alike.
    scene = scene_factory(n=50, noise=0.5, seed=9)
    uv1, uv2 = scene.noisy
    Q = fundamental_from_matches(uv1, uv2)
    M = homography_from_matches_compatible(uv1, uv2, Q)
    _, T1 = normalize_points(uv1)
    _, T2 = normalize_points(uv2)
    Qn = np.linalg.inv(T2).T @ Q @ np.linalg.inv(T1)
    Mn = T2 @ M @ np.linalg.inv(T1)
    assert skew_defect(Mn, Qn) < 1e-12
    assert np.allclose(T1.T @ (Mn.T @ Qn) @ T1, M.T @ Q, rtol=1e-9, atol=1e-12 * np.linalg.norm(M.T @ Q))


@pytest.mark.parametrize("seed", [0, 1])
def test_compatible_recovers_plane_homography(scene_factory, seed):
    # Q from a scene with relief; M_I from matches on the plane z = PLANE_Z seen
    # by the same cameras: exactly that plane's homography.
    scene = scene_factory(n=40, seed=seed)
    Q = fundamental_from_matches(scene.uv[0], scene.uv[1])
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-50, 50, (30, 2)), np.full(30, PLANE_Z), np.ones(30)])
    uv1, uv2 = ((X @ P.T)[:, :2] / (X @ P.T)[:, 2:] for P in scene.P)
    M = homography_from_matches_compatible(uv1, uv2, Q)
    assert same_up_to_scale(M, plane_homography(*scene.P, PLANE_Z)) < 1e-9


@pytest.mark.parametrize("seed", [10, 11])
def test_compatible_costs_little_fit(scene_factory, seed):
    # Minimising ||A x|| over the constrained subspace can only raise the
    # algebraic cost of the unconstrained DLT, but the transfer error stays
    # that of the best plane (the scene's parallax), within 20 %.
    scene = scene_factory(n=60, noise=0.5, seed=seed)
    uv1, uv2 = scene.noisy
    M_free = homography_from_matches(uv1, uv2)
    M_con = homography_from_matches_compatible(uv1, uv2, fundamental_from_matches(uv1, uv2))
    x1, T1 = normalize_points(uv1)
    x2, T2 = normalize_points(uv2)
    A = dlt_matrix(x1, x2)

    def algebraic(M):
        Mn = T2 @ M @ np.linalg.inv(T1)
        return np.linalg.norm(A @ Mn.ravel()) / np.linalg.norm(Mn)

    assert algebraic(M_con) >= algebraic(M_free) * (1 - 1e-12)
    err_free = np.linalg.norm(apply_transform(M_free, uv1) - uv2, axis=1)
    err_con = np.linalg.norm(apply_transform(M_con, uv1) - uv2, axis=1)
    assert np.sqrt(np.mean(err_con**2)) < 1.2 * np.sqrt(np.mean(err_free**2))


def test_compatible_rejects_bad_q(scene_factory):
    scene = scene_factory(n=20, seed=11)
    uv1, uv2 = scene.uv
    _, T1, T2 = normalised_fundamental(scene)
    with pytest.raises(InputError, match="rank 2"):
        homography_from_matches_compatible(uv1, uv2, T2.T @ np.diag([3.0, 2.0, 1.0]) @ T1)
    with pytest.raises(DegenerateError, match="rank below 2"):
        homography_from_matches_compatible(uv1, uv2, np.outer([1.0, 2.0, 3.0], [0.5, -1.0, 2.0]))
    with pytest.raises(DegenerateError, match="zero matrix"):
        homography_from_matches_compatible(uv1, uv2, np.zeros((3, 3)))
    with pytest.raises(InputError, match="3x3"):
        homography_from_matches_compatible(uv1, uv2, np.eye(4))
    with pytest.raises(NotEnoughMatchesError, match="at least 4"):
        homography_from_matches_compatible(uv1[:3], uv2[:3], true_fundamental(*scene.P))
