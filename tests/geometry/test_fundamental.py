"""Tests of Q: the linear 8-point (002 eq. (9), 000 eq. (4)), the 7-point
solver (000 section 3), the robust estimator, the affine Q (Hartley and
Zisserman, algorithm 14.1) and the epipoles, against synthetic projective
and affine cameras."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry import project
from stereo.geometry.fundamental import (
    _cubic_roots,
    _EpipolarScorer,
    epipolar_matrix,
    epipoles,
    fundamental_affine_from_matches,
    fundamental_from_matches,
    fundamental_from_matches_near,
    fundamental_from_matches_7pt,
    fundamental_from_matches_robust,
)
from stereo.geometry.normalize import apply_transform, skew
from stereo.geometry.residuals import epipolar_distance, onto_epipolar_lines
from tests.truth import true_fundamental


def same_up_to_scale(A, B):
    """Frobenius distance of ``A`` and ``B`` each scaled to unit norm, best sign."""
    A = A / np.linalg.norm(A)
    B = B / np.linalg.norm(B)
    return min(np.linalg.norm(A - B), np.linalg.norm(A + B))


def rms(values):
    return float(np.sqrt(np.mean(np.square(values))))


def split_scene(scene_factory, n_fit, n_check, noise, seed, **kwargs):
    """Noisy matches to fit on and held-back exact matches to judge by, same cameras."""
    scene = scene_factory(n=n_fit + n_check, noise=noise, seed=seed, **kwargs)
    fit = (scene.noisy[0][:n_fit], scene.noisy[1][:n_fit])
    check = (scene.uv[0][n_fit:], scene.uv[1][n_fit:])
    return scene, fit, check


def with_outliers(uv2, fraction, seed):
    """``uv2`` with a random ``fraction`` replaced by uniform points over its extent."""
    rng = np.random.default_rng(seed)
    out = rng.random(len(uv2)) < fraction
    corrupted = uv2.copy()
    corrupted[out] = rng.uniform(uv2.min(axis=0), uv2.max(axis=0), (int(out.sum()), 2))
    return corrupted, out


# --- fundamental_from_matches ---------------------------------------------------------------------


@pytest.mark.parametrize("n", [8, 9, 50])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linear_exact(scene_factory, n, seed):
    scene = scene_factory(n=n, seed=seed)
    Q = fundamental_from_matches(scene.uv[0], scene.uv[1])
    assert same_up_to_scale(Q, true_fundamental(*scene.P)) < 1e-9
    assert np.linalg.norm(Q) == pytest.approx(1.0, abs=1e-14)
    assert np.linalg.svd(Q, compute_uv=False)[2] < 1e-14


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_linear_noisy_held_back_rms(scene_factory, seed):
    _, fit, check = split_scene(scene_factory, 100, 200, noise=0.5, seed=seed)
    Q = fundamental_from_matches(*fit)
    assert rms(epipolar_distance(Q, *check)) < 1.0


def test_linear_agrees_with_opencv_8point(scene_factory):
    _, fit, check = split_scene(scene_factory, 200, 200, noise=0.5, seed=4)
    Q = fundamental_from_matches(*fit)
    F_cv, _ = cv2.findFundamentalMat(fit[0], fit[1], cv2.FM_8POINT)
    ours, theirs = rms(epipolar_distance(Q, *check)), rms(epipolar_distance(F_cv, *check))
    assert ours < 1.0
    assert ours == pytest.approx(theirs, rel=0.05)


def test_linear_equal_singular_values_calibrated_cameras():
    # 002 section 2.2: with identity internal parameters Q is an essential matrix
    # [t]_x R with two equal singular values; the flag enforces that.
    rng = np.random.default_rng(5)
    X = rng.uniform([-1, -1, 4], [1, 1, 6], (40, 3))
    angle = 0.2
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([-1.0, 0.1, 0.2])
    uv1 = X[:, :2] / X[:, 2:]
    Xc = X @ R.T + t
    uv2 = Xc[:, :2] / Xc[:, 2:]
    E = skew(t) @ R
    exact = fundamental_from_matches(uv1, uv2, equal_singular_values=True)
    assert same_up_to_scale(exact, E) < 1e-9
    noisy = fundamental_from_matches(uv1 + rng.normal(0, 1e-3, uv1.shape), uv2, equal_singular_values=True)
    s = np.linalg.svd(noisy, compute_uv=False)
    assert s[0] == pytest.approx(s[1], rel=1e-12)
    assert s[2] < 1e-14
    assert same_up_to_scale(noisy, E) < 0.05


def test_linear_planar_scene_is_degenerate(scene_factory):
    scene = scene_factory(n=30, seed=6, relief=0.0)
    with pytest.raises(DegenerateError, match="plane"):
        fundamental_from_matches(scene.uv[0], scene.uv[1])


def test_linear_noisy_planar_scene_is_degenerate(scene_factory):
    scene = scene_factory(n=300, noise=0.5, seed=7, relief=0.0)
    with pytest.raises(DegenerateError, match="single out"):
        fundamental_from_matches(scene.noisy[0], scene.noisy[1])


# --- fundamental_from_matches_near -------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_near_follows_matches_that_determine_q(scene_factory, seed):
    """With relief, pulled towards a ``Q0`` a little off (fitted to a few
    noisier matches, a pixel or more from the true lines), the fit lands
    where the plain one does: within the noise of the true lines."""
    scene, fit, check = split_scene(scene_factory, 300, 200, noise=0.3, seed=seed)
    rough = scene.uv[0][:12] + np.random.default_rng(seed).normal(0, 2.0, (12, 2))
    Q0 = fundamental_from_matches(rough, scene.uv[1][:12])
    assert rms(epipolar_distance(Q0, *check)) > 1.0
    plain = fundamental_from_matches(*fit)
    near = fundamental_from_matches_near(*fit, Q0, 100.0)
    assert rms(epipolar_distance(near, *check)) < 1.1 * rms(epipolar_distance(plain, *check))
    assert np.linalg.svd(near, compute_uv=False)[2] < 1e-12


def test_near_keeps_q0_where_a_plane_leaves_q_free(scene_factory):
    """On a planar scene every ``[e]_x H`` fits, whatever the epipole ``e``: the
    plain fit refuses, this one keeps ``Q0``'s epipole (within a few pixels of
    the 1000-px image) and fits the matches."""
    scene = scene_factory(n=300, noise=0.05, seed=7, relief=0.0)
    H, _ = cv2.findHomography(scene.uv[0], scene.uv[1])
    e = np.array([500.0, 300.0, 1.0])
    near = fundamental_from_matches_near(scene.noisy[0], scene.noisy[1], skew(e) @ H, 100.0)
    e2 = epipoles(near)[1]
    assert np.linalg.norm(e2[:2] / e2[2] - e[:2]) < 10.0
    assert rms(epipolar_distance(near, *scene.uv)) < 0.1


def test_near_refuses_a_weight_that_is_not_positive(scene_factory):
    scene = scene_factory(n=20, seed=1)
    with pytest.raises(InputError, match="weight"):
        fundamental_from_matches_near(scene.uv[0], scene.uv[1], np.eye(3), 0.0)


@pytest.mark.parametrize(
    ("uv1", "uv2", "error", "message"),
    [
        (np.ones((7, 2)), np.ones((7, 2)), NotEnoughMatchesError, "at least 8 correspondences are needed, got 7"),
        (np.ones((9, 2)), np.ones((8, 2)), InputError, "same number of points"),
        (np.ones((9,)), np.ones((9,)), InputError, r"expected an \(N, 2\) array"),
        (np.full((9, 2), np.inf), np.ones((9, 2)), InputError, "uv1: 9 of 9 points have NaN or infinite"),
        (np.full((9, 2), 3.0), np.arange(18.0).reshape(9, 2) ** 2, DegenerateError, "coincide"),
    ],
)
def test_linear_bad_input(uv1, uv2, error, message):
    with pytest.raises(error, match=message):
        fundamental_from_matches(uv1, uv2)


def test_linear_collinear_points(scene_factory):
    scene = scene_factory(n=20, seed=8)
    uv1 = np.column_stack([scene.uv[0][:, 0], 0.3 * scene.uv[0][:, 0] + 40.0])
    with pytest.raises(DegenerateError, match="uv1: all 20 points are collinear"):
        fundamental_from_matches(uv1, scene.uv[1])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    angles=st.tuples(st.floats(-np.pi, np.pi), st.floats(-np.pi, np.pi)),
    scales=st.tuples(st.floats(0.05, 20.0), st.floats(0.05, 20.0)),
    shifts=st.tuples(*[st.floats(-5e3, 5e3)] * 4),
    mirror=st.booleans(),
)
def test_linear_covariant_under_similarities(scene_factory, angles, scales, shifts, mirror):
    # Moving image coordinates by similarities T1, T2 gives Q' ~ T2^-T Q T1^-1:
    # the normalised algorithm is invariant to the choice of image frames.
    scene = scene_factory(n=30, noise=0.5, seed=9)
    T = []
    for k in range(2):
        c, s = np.cos(angles[k]), np.sin(angles[k])
        R = np.array([[c, -s], [s, c]]) @ (np.diag([1.0, -1.0]) if mirror and k == 1 else np.eye(2))
        Tk = np.eye(3)
        Tk[:2, :2] = scales[k] * R
        Tk[:2, 2] = shifts[2 * k : 2 * k + 2]
        T.append(Tk)
    Q = fundamental_from_matches(*scene.noisy)
    Q_moved = fundamental_from_matches(apply_transform(T[0], scene.noisy[0]), apply_transform(T[1], scene.noisy[1]))
    expected = np.linalg.inv(T[1]).T @ Q @ np.linalg.inv(T[0])
    assert same_up_to_scale(Q_moved, expected) < 1e-7


# --- fundamental_from_matches_7pt ------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(8))
def test_seven_point_contains_truth(scene_factory, seed):
    scene = scene_factory(n=7, seed=seed)
    solutions = fundamental_from_matches_7pt(scene.uv[0], scene.uv[1])
    assert len(solutions) in (1, 3)
    assert min(same_up_to_scale(Q, true_fundamental(*scene.P)) for Q in solutions) < 1e-8
    for Q in solutions:
        assert np.linalg.norm(Q) == pytest.approx(1.0, abs=1e-14)
        assert abs(np.linalg.det(Q)) < 1e-12
        assert np.abs(epipolar_distance(Q, scene.uv[0], scene.uv[1])).max() < 1e-6


def test_seven_point_finds_one_and_three_solutions(scene_factory):
    counts = {len(fundamental_from_matches_7pt(*scene_factory(n=7, seed=seed).uv)) for seed in range(30)}
    assert counts == {1, 3}


def test_cubic_root_at_infinity_is_kept():
    # det(F1 - F2) = 0: the leading coefficient of det(l F1 + (1 - l) F2)
    # vanishes and F1 - F2 itself is a solution, besides the quadratic's roots.
    rng = np.random.default_rng(10)
    D = rng.normal(size=(3, 2)) @ rng.normal(size=(2, 3))
    F2 = rng.normal(size=(3, 3))
    members = _cubic_roots(F2 + D, F2)
    assert any(same_up_to_scale(M, D) < 1e-12 for M in members)
    assert len(members) in (1, 3)
    for M in members:
        assert abs(np.linalg.det(M / np.linalg.norm(M))) < 1e-12


def test_seven_point_bad_input(scene_factory):
    scene = scene_factory(n=8, seed=11)
    with pytest.raises(InputError, match="exactly 7 correspondences, got 8"):
        fundamental_from_matches_7pt(scene.uv[0], scene.uv[1])
    with pytest.raises(NotEnoughMatchesError, match="at least 7"):
        fundamental_from_matches_7pt(scene.uv[0][:6], scene.uv[1][:6])
    planar = scene_factory(n=7, seed=11, relief=0.0)
    with pytest.raises(DegenerateError):
        fundamental_from_matches_7pt(planar.uv[0], planar.uv[1])


# --- fundamental_from_matches_robust ---------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_robust_with_40_percent_outliers(scene_factory, seed):
    scene, (uv1, uv2), check = split_scene(scene_factory, 1000, 300, noise=0.5, seed=seed)
    uv2, outlier = with_outliers(uv2, 0.4, seed)
    Q, mask = fundamental_from_matches_robust(uv1, uv2, threshold_px=2.0, seed=seed)
    assert rms(epipolar_distance(Q, *check)) < 1.0
    assert same_up_to_scale(Q, true_fundamental(*scene.P)) < 0.05
    true_in = ~outlier
    assert np.count_nonzero(mask & true_in) / np.count_nonzero(true_in) > 0.95
    assert np.count_nonzero(mask & true_in) / np.count_nonzero(mask) > 0.95
    assert np.array_equal(mask, epipolar_distance(Q, uv1, uv2) <= 2.0)
    assert np.linalg.svd(Q, compute_uv=False)[2] < 1e-14


@pytest.mark.parametrize("seed", [1, 2, 5])
def test_robust_where_a_plane_dominates(scene_factory, seed):
    # Gentle terrain: most matches lie near one plane, a few hundred off it
    # carry the epipolar geometry. LO-MSAC alone settles on a Q of the plane's
    # family that keeps the plane's matches and loses those off it (the corpus
    # scene h104 of scripts/bench_corpus.py: 454 of 503 true matches kept, Q
    # 2 px RMS wrong over the overlap); alone it failed these seeds (0.20-0.31 px).
    scene = scene_factory(n=1300, seed=seed, relief=30.0)
    X = scene.X.copy()
    X[:1000, 2] = 0.5 * scene.X[:1000, 2] / 30.0  # within 0.5 m of the plane z = 0
    rng = np.random.default_rng(seed)
    uv1, uv2 = (project(P, X) + rng.normal(0.0, 0.3, (len(X), 2)) for P in scene.P)
    fit = slice(0, 1200)
    Q, mask = fundamental_from_matches_robust(uv1[fit], uv2[fit], threshold_px=1.0, seed=seed)
    check = (project(scene.P[0], X[1200:]), project(scene.P[1], X[1200:]))
    assert rms(epipolar_distance(Q, *check)) < 0.15
    assert np.count_nonzero(mask[1000:]) / 200 > 0.95


def test_robust_is_deterministic(scene_factory):
    _, (uv1, uv2), _ = split_scene(scene_factory, 400, 0, noise=0.5, seed=12)
    uv2, _ = with_outliers(uv2, 0.3, 12)
    Q_a, mask_a = fundamental_from_matches_robust(uv1, uv2, threshold_px=2.0, seed=3)
    Q_b, mask_b = fundamental_from_matches_robust(uv1, uv2, threshold_px=2.0, seed=3)
    assert np.array_equal(Q_a, Q_b)
    assert np.array_equal(mask_a, mask_b)


def test_robust_on_many_matches(scene_factory):
    _, (uv1, uv2), check = split_scene(scene_factory, 50_000, 200, noise=0.5, seed=13)
    uv2, outlier = with_outliers(uv2, 0.3, 13)
    Q, mask = fundamental_from_matches_robust(uv1, uv2, threshold_px=2.0)
    assert rms(epipolar_distance(Q, *check)) < 0.2
    assert np.count_nonzero(mask & ~outlier) / np.count_nonzero(~outlier) > 0.98


def test_robust_without_structure_finds_too_few_inliers():
    rng = np.random.default_rng(14)
    uv1, uv2 = rng.uniform(0, 1000, (2, 200, 2))
    with pytest.raises(NotEnoughMatchesError, match="at least 8 inliers"):
        fundamental_from_matches_robust(uv1, uv2, threshold_px=1e-4, max_iters=200)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"threshold_px": 0.0}, InputError, "threshold_px: must be positive"),
        ({"confidence": 1.0}, InputError, r"confidence: must be in \(0, 1\)"),
        ({"max_iters": 0}, InputError, "max_iters: must be at least 1"),
    ],
)
def test_robust_bad_parameters(scene_factory, kwargs, error, message):
    scene = scene_factory(n=20, seed=15)
    with pytest.raises(error, match=message):
        fundamental_from_matches_robust(scene.uv[0], scene.uv[1], **kwargs)


def test_robust_too_few_matches(scene_factory):
    scene = scene_factory(n=7, seed=16)
    with pytest.raises(NotEnoughMatchesError, match="at least 8 correspondences are needed, got 7"):
        fundamental_from_matches_robust(scene.uv[0], scene.uv[1])


def test_scorer_matches_epipolar_distance(scene_factory):
    scene = scene_factory(n=5000, noise=2.0, seed=17)
    uv1, uv2 = scene.noisy
    Q = true_fundamental(*scene.P)
    scorer = _EpipolarScorer(uv1, uv2)
    d = epipolar_distance(Q, uv1, uv2)
    # Equal up to rounding in the algebraic residual (summation order).
    assert np.abs(np.sqrt(scorer.sq_distance(Q)) - d).max() < 1e-9
    t2 = 4.0
    assert scorer.msac(Q, t2) == pytest.approx(np.minimum(d**2, t2).sum(), rel=1e-12)
    # The bail-out abandons a hypothesis far worse than the best so far.
    assert scorer.msac(Q, t2, best=0.01 * scorer.msac(Q, t2)) == np.inf


# --- epipoles -------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_epipoles_are_images_of_camera_centres(scene_factory, seed):
    scene = scene_factory(n=30, seed=seed)
    P1, P2 = scene.P
    Q = fundamental_from_matches(scene.uv[0], scene.uv[1])
    e1, e2 = epipoles(Q)
    assert np.linalg.norm(Q @ e1) < 1e-12
    assert np.linalg.norm(Q.T @ e2) < 1e-12
    C1, C2 = (np.linalg.svd(P)[2][-1] for P in (P1, P2))
    assert same_up_to_scale(np.outer(e1, 1), np.outer(P1 @ C2, 1)) < 1e-8
    assert same_up_to_scale(np.outer(e2, 1), np.outer(P2 @ C1, 1)) < 1e-8
    assert np.linalg.norm(e1) == pytest.approx(1.0) and e1[2] >= 0 and e2[2] >= 0


def test_epipoles_bad_q():
    with pytest.raises(InputError, match="rank 2"):
        epipoles(np.diag([3.0, 2.0, 1.0]))
    with pytest.raises(DegenerateError, match="rank below 2"):
        epipoles(np.outer([1.0, 0.0, 2.0], [0.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="3x3"):
        epipoles(np.eye(2))


def test_epipolar_matrix_row_is_000_eq_4():
    # 000 eq. (4) as printed has eight entries; the full row has v' sixth.
    x1, x2 = np.array([[2.0, 3.0]]), np.array([[5.0, 7.0]])
    assert np.array_equal(epipolar_matrix(x1, x2)[0], [10.0, 15.0, 5.0, 14.0, 21.0, 7.0, 2.0, 3.0, 1.0])
    Q = np.arange(9.0).reshape(3, 3)
    assert epipolar_matrix(x1, x2)[0] @ Q.ravel() == pytest.approx(np.array([5.0, 7.0, 1.0]) @ Q @ [2.0, 3.0, 1.0])


def test_onto_epipolar_lines_gives_the_nearest_point_of_each_line(scene_factory):
    scene = scene_factory(n=50, seed=3)
    Q = true_fundamental(*scene.P)
    moved = scene.uv[1] + np.random.default_rng(0).normal(0, 2.0, scene.uv[1].shape)
    on = onto_epipolar_lines(Q, scene.uv[0], moved)
    line = np.column_stack([scene.uv[0], np.ones(50)]) @ Q.T
    line /= np.hypot(line[:, 0], line[:, 1])[:, None]
    np.testing.assert_allclose(np.einsum("ij,ij->i", np.column_stack([on, np.ones(50)]), line), 0, atol=1e-9)
    step = on - moved  # along the line's normal, as long as the distance to the line
    np.testing.assert_allclose(step[:, 0] * line[:, 1] - step[:, 1] * line[:, 0], 0, atol=1e-9)
    distance = np.abs(np.einsum("ij,ij->i", np.column_stack([moved, np.ones(50)]), line))
    np.testing.assert_allclose(np.hypot(*step.T), distance, rtol=1e-9)


# --- fundamental_affine_from_matches --------------------------------------------------------------


def affine_scene(n, seed, noise=0.0):
    """Matches of points in a 100 m box with 30 m of relief seen by two affine
    cameras (rotated, scaled, sheared views from far away), images about 1000
    px across: exact ``uv1``, ``uv2`` and ``uv2`` with ``noise`` px."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-50, -50, 0], [50, 50, 30], (n, 3))
    cams = []
    for _ in range(2):
        A = rng.normal(0, 1, (2, 3)) + np.array([[8, 0, 0], [0, 8, 0]])
        A[:, 2] = rng.uniform(-4, 4, 2)  # the relief moves points by up to 120 px
        cams.append(np.vstack([np.column_stack([A, rng.uniform(300, 700, 2)]), [0, 0, 0, 1]]))
    Xh = np.column_stack([X, np.ones(n)])
    uv = [(Xh @ P.T)[:, :2] for P in cams]
    return uv[0], uv[1], uv[1] + rng.normal(0, noise, uv[1].shape), cams


def affine_truth(P1, P2):
    """``Q = [e2]_x P2 P1^+`` with ``e2 = P2 C1``, ``C1`` the first camera's centre (at infinity)."""
    C1 = np.linalg.svd(P1)[2][-1]
    Q = skew(P2 @ C1) @ P2 @ np.linalg.pinv(P1)
    return Q / np.linalg.norm(Q)


@pytest.mark.parametrize("n", [4, 5, 50])
@pytest.mark.parametrize("seed", [0, 1])
def test_affine_exact_from_affine_cameras(n, seed):
    uv1, uv2, _, (P1, P2) = affine_scene(n + 200, seed)
    Q = fundamental_affine_from_matches(uv1[:n], uv2[:n])
    assert same_up_to_scale(Q, affine_truth(P1, P2)) < 1e-8
    assert np.max(epipolar_distance(Q, uv1[n:], uv2[n:])) < 1e-6
    assert Q[0, 0] == Q[0, 1] == Q[1, 0] == Q[1, 1] == 0.0
    e1, e2 = epipoles(Q)
    assert abs(e1[2]) < 1e-12 and abs(e2[2]) < 1e-12  # parallel lines: both epipoles at infinity


def test_affine_noisy_held_back_rms():
    """0.5 px of noise on 100 matches: the lines of 200 held-back exact
    matches err by a small part of a pixel."""
    uv1, uv2, noisy, _ = affine_scene(300, 3, noise=0.5)
    Q = fundamental_affine_from_matches(uv1[:100], noisy[:100])
    assert rms(epipolar_distance(Q, uv1[100:], uv2[100:])) < 0.15


def test_affine_without_parallax_is_degenerate():
    """Matches related by one affine map (a plane, or no relief) leave the
    lines' direction free."""
    rng = np.random.default_rng(5)
    uv1 = rng.uniform(0, 1000, (20, 2))
    uv2 = uv1 @ np.array([[0.9, 0.2], [-0.1, 1.1]]).T + [30.0, -12.0]
    with pytest.raises(DegenerateError, match="direction of affine epipolar lines"):
        fundamental_affine_from_matches(uv1, uv2)


def test_affine_needs_four_matches():
    uv1, uv2, _, _ = affine_scene(3, 0)
    with pytest.raises(NotEnoughMatchesError):
        fundamental_affine_from_matches(uv1, uv2)
