"""Six-point and four-line invariants (000 sections 5, 6) and the metric of eq. (34), against synthetic truth."""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.fundamental import fundamental_from_matches
from stereo.geometry.invariants import (
    cross_ratio,
    four_line_cross_ratios,
    four_line_degeneracy,
    four_line_invariant,
    four_line_invariant_from_cross_ratios,
    four_line_invariants,
    invariant_distance,
    points_from_two_views,
    six_point_cross_ratio,
    six_point_invariant,
    six_point_invariants,
)
from stereo.geometry.lines3d import meet_line_plane, plane_through


def homogeneous(X):
    return np.hstack([X, np.ones((len(X), 1))])


def random_collineation(rng):
    """A random 4x4 collineation with condition number below 100."""
    while True:
        H = rng.normal(size=(4, 4))
        if np.linalg.cond(H) < 100:
            return H


def collineate(rng, X, H):
    """``H x`` for each row, each rescaled by a random non-zero factor (signs included)."""
    return (X @ H.T) * rng.uniform(0.3, 3.0, (len(X), 1)) * rng.choice([-1.0, 1.0], (len(X), 1))


def lines_through(X, pairs):
    """(L, 2, 4) lines through pairs of rows of homogeneous ``X``."""
    return np.array([[X[a], X[b]] for a, b in pairs])


def paper_configuration(alpha, beta):
    """The four lines of 000 section 6.8: a_i on x = y = 0, b_i on z = t = 0."""
    a = [(0, 0, alpha, 1), (0, 0, 0, 1), (0, 0, 1, 1), (0, 0, 1, 0)]
    b = [(beta, 1, 0, 0), (0, 1, 0, 0), (1, 1, 0, 0), (1, 0, 0, 0)]
    return np.array([[a[i], b[i]] for i in range(4)], dtype=float)


# --- eq. (34) -------------------------------------------------------------------------------------


def test_distance_values_and_sign_and_scale_invariance():
    v = np.array([1.0, -2.0, 0.5, 3.0])
    w = np.array([0.5, 1.0, 2.0, 0.0])
    cos = abs(v @ w) / (np.linalg.norm(v) * np.linalg.norm(w))
    assert invariant_distance(v, w) == pytest.approx(np.sqrt(1 - cos), rel=1e-12)
    assert invariant_distance(v, -7.0 * v) == pytest.approx(0.0, abs=1e-15)
    assert invariant_distance([1.0, 0.0], [0.0, 1.0]) == pytest.approx(1.0, rel=1e-15)


def test_distance_keeps_precision_near_zero():
    # Two vectors at angle 1e-10: d = sqrt(1 - cos(1e-10)) = 1e-10 / sqrt(2). The
    # printed form of eq. (34) gives 0 here (cos rounds to 1).
    v = np.array([1.0, 0.0, 0.0])
    w = np.array([np.cos(1e-10), np.sin(1e-10), 0.0])
    assert invariant_distance(v, w) == pytest.approx(1e-10 / np.sqrt(2.0), rel=1e-6)
    assert np.sqrt(1 - abs(v @ w)) == 0.0


def test_distance_broadcasts_to_a_table_and_rejects_zero_vectors():
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(5, 3)), rng.normal(size=(4, 3))
    table = invariant_distance(A[:, None, :], B[None, :, :])
    assert table.shape == (5, 4)
    assert table[2, 3] == pytest.approx(float(invariant_distance(A[2], B[3])), rel=1e-14)
    assert np.all((table >= 0) & (table <= 1))
    with pytest.raises(InputError, match="zero vector"):
        invariant_distance(np.zeros(3), B[0])
    with pytest.raises(InputError, match="same length"):
        invariant_distance(A[0], np.ones(4))


# --- six points ------------------------------------------------------------------------------------


def test_six_point_invariant_is_the_sixth_point_in_the_frame_of_the_first_five(scene_factory):
    X = homogeneous(scene_factory(n=6, seed=1).X)
    A = X[:4].T
    c = np.linalg.solve(A, X[4])
    H = np.linalg.inv(A * c)  # H x_i ~ e_i, H x5 = (1, 1, 1, 1)
    assert np.allclose(H @ X[4], 1.0)
    expected = H @ X[5]
    v = six_point_invariant(X)
    assert invariant_distance(v, expected) < 1e-12
    assert np.linalg.norm(v) == pytest.approx(1.0)
    assert v[np.argmax(np.abs(v))] > 0


def test_six_point_invariant_is_invariant_under_collineations(scene_factory):
    rng = np.random.default_rng(2)
    X = homogeneous(scene_factory(n=6, seed=2).X)
    v = six_point_invariant(X)
    for _ in range(5):
        assert invariant_distance(v, six_point_invariant(collineate(rng, X, random_collineation(rng)))) < 1e-9


def test_six_point_invariant_differs_between_configurations(scene_factory):
    X = homogeneous(scene_factory(n=12, seed=3).X)
    invs = six_point_invariants(X, np.array([[0, 1, 2, 3, 4, 5], [6, 7, 8, 9, 10, 11], [0, 1, 2, 3, 4, 6]]))
    d = invariant_distance(invs[:, None], invs[None, :])
    assert np.all(d[~np.eye(3, dtype=bool)] > 0.01)


def test_batched_six_point_invariants_match_single_calls_and_utm_input(scene_factory):
    # 924 subsets of 12 points: the blunder check of stereo check-gcps.
    X = scene_factory(n=12, seed=4, offset=(500000.0, 4100000.0, 300.0)).X
    subsets = np.array(list(combinations(range(12), 6)))
    batched = six_point_invariants(X, subsets)
    assert batched.shape == (924, 4)
    for s in (0, 100, 923):
        assert invariant_distance(batched[s], six_point_invariant(X[subsets[s]])) < 1e-9
    local = homogeneous(X - X.mean(axis=0))
    assert np.max(invariant_distance(batched, six_point_invariants(local, subsets))) < 1e-9


def test_six_point_invariant_from_two_views_equals_truth(scene_factory):
    sc = scene_factory(n=30, views=2, seed=5)
    Q = fundamental_from_matches(sc.uv[0], sc.uv[1])
    Xr = points_from_two_views(Q, sc.uv[0], sc.uv[1])
    assert Xr.shape == (30, 4)
    Xt = homogeneous(sc.X)
    subsets = np.array([[0, 1, 2, 3, 4, 5], [10, 3, 17, 22, 8, 29], [29, 28, 27, 26, 25, 24]])
    assert np.max(invariant_distance(six_point_invariants(Xr, subsets), six_point_invariants(Xt, subsets))) < 1e-7


@pytest.mark.parametrize("base", [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
def test_plane_cross_ratio_agrees_with_the_coordinates(scene_factory, base):
    # 000 section 5: the cross ratio of the planes through x_i x_j is another
    # formulation of the invariant; in the frame of the first five it is v[k] / v[l].
    rng = np.random.default_rng(6)
    X = homogeneous(scene_factory(n=6, seed=6).X)
    v = six_point_invariant(X)
    k, l_ = sorted({0, 1, 2, 3} - set(base))
    cr = six_point_cross_ratio(X, base)
    assert cr == pytest.approx(v[k] / v[l_], rel=1e-9)
    # Any line skew to the base line gives the same value, and so does any frame.
    assert six_point_cross_ratio(X, base, line=rng.normal(size=(2, 4))) == pytest.approx(cr, rel=1e-9)
    assert six_point_cross_ratio(collineate(rng, X, random_collineation(rng)), base) == pytest.approx(cr, rel=1e-9)


def test_cross_ratio_convention_of_section_6_8():
    alpha = 0.37
    p = np.array([[alpha, 1.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0]])
    assert cross_ratio(p) == pytest.approx(alpha)
    assert cross_ratio(p * np.array([[2.0], [-1.0], [0.5], [3.0]])) == pytest.approx(alpha)


def test_six_points_with_four_coplanar_in_the_frame_are_degenerate(scene_factory):
    X = homogeneous(scene_factory(n=6, seed=7).X)
    X[3] = 0.3 * X[0] + 0.5 * X[1] + 0.2 * X[2]  # x4 in the plane of x1, x2, x3
    with pytest.raises(DegenerateError, match=r"points \[0, 1, 2, 3\] are coplanar"):
        six_point_invariant(X)
    out = six_point_invariants(np.vstack([X, X[5] + 1.0]), np.array([[0, 1, 2, 3, 4, 5], [0, 1, 2, 4, 5, 6]]),
                               on_degenerate="nan")
    assert np.all(np.isnan(out[0])) and np.all(np.isfinite(out[1]))


def test_six_point_bad_input():
    rng = np.random.default_rng(8)
    with pytest.raises(NotEnoughMatchesError, match="at least 6"):
        six_point_invariant(rng.normal(size=(5, 4)))
    with pytest.raises(InputError, match="repeats"):
        six_point_invariants(rng.normal(size=(8, 4)), [[0, 1, 2, 3, 4, 4]])
    with pytest.raises(InputError, match="rows of X"):
        six_point_invariants(rng.normal(size=(8, 4)), [[0, 1, 2, 3, 4, 8]])
    with pytest.raises(DegenerateError, match="one plane"):
        six_point_invariant(np.column_stack([rng.normal(size=(6, 2)), np.zeros(6), np.ones(6)]))
    with pytest.raises(DegenerateError, match="collinear"):
        X = rng.normal(size=(6, 4))
        X[4] = 2.0 * X[0] - X[1]
        six_point_cross_ratio(X, (0, 1))


# --- four lines ------------------------------------------------------------------------------------


def test_four_line_invariant_is_invariant_under_collineations_and_choice_of_points():
    rng = np.random.default_rng(10)
    L = rng.normal(size=(4, 2, 4))
    v = four_line_invariant(L)
    for _ in range(5):
        H = random_collineation(rng)
        D = rng.normal(size=(4, 2, 2))  # other points on the same lines (000 section 6.2)
        L2 = np.einsum("lab,lbj->laj", D, L) @ H.T
        assert invariant_distance(v, four_line_invariant(L2)) < 1e-9


def test_four_line_invariant_differs_between_configurations():
    rng = np.random.default_rng(11)
    invs = np.array([four_line_invariant(rng.normal(size=(4, 2, 4))) for _ in range(4)])
    d = invariant_distance(invs[:, None], invs[None, :])
    assert np.all(d[~np.eye(4, dtype=bool)] > 0.01)


def test_eq_19_follows_eq_13_order_not_the_printed_one():
    # 000 eq. (19) prints (ab, 1, 1 + ab - a - b); the determinants of eq. (9) on
    # the paper's own configuration give (ab, 1 + ab - a - b, 1) in eq. (13)'s order.
    alpha, beta = 0.37, -1.9
    L = paper_configuration(alpha, beta)
    v = four_line_invariant(L)
    corrected = np.array([alpha * beta, 1 + alpha * beta - alpha - beta, 1.0])
    printed = np.array([alpha * beta, 1.0, 1 + alpha * beta - alpha - beta])
    assert invariant_distance(v, corrected) < 1e-12
    assert invariant_distance(v, printed) > 0.1
    assert np.sort(four_line_cross_ratios(L)) == pytest.approx(np.sort([alpha, beta]), rel=1e-9)


@pytest.mark.parametrize("seed", range(8))
def test_geometric_and_algebraic_invariants_satisfy_eq_19(seed):
    L = np.random.default_rng(100 + seed).normal(size=(4, 2, 4))
    ab = four_line_cross_ratios(L)
    assert invariant_distance(four_line_invariant(L), four_line_invariant_from_cross_ratios(*ab)) < 1e-9


def test_complex_transversals_give_conjugate_cross_ratios_satisfying_eq_19():
    found = 0
    for seed in range(40):
        L = np.random.default_rng(seed).normal(size=(4, 2, 4))
        ab = four_line_cross_ratios(L)
        if np.iscomplexobj(ab):
            found += 1
            assert ab[1] == pytest.approx(np.conj(ab[0]), rel=1e-9)
            assert invariant_distance(four_line_invariant(L), four_line_invariant_from_cross_ratios(*ab)) < 1e-9
    assert found >= 3


def test_degenerate_line_sets_are_named(scene_factory):
    X = homogeneous(scene_factory(n=12, seed=12).X)
    plane = [X[0], X[1], X[2]]
    pts_in_plane = [0.2 * plane[0] + 0.3 * plane[1] + 0.5 * plane[2], -0.4 * plane[0] + plane[1] + 0.4 * plane[2]]
    coplanar = np.array([[plane[0], plane[1]], [plane[1], plane[2]], pts_in_plane, [X[5], X[6]]])
    assert four_line_degeneracy(coplanar) == "lines 0, 1 and 2 lie in one plane"
    concurrent = lines_through(X, [(7, 3), (7, 4), (7, 5), (8, 9)])
    assert four_line_degeneracy(concurrent) == "lines 0, 1 and 2 pass through one point"
    # A line meeting lines 0, 1, 2: through p on line 0 and the point r where
    # line 1 meets the plane of p and line 2 (so it lies in that plane and meets line 2).
    L = lines_through(X, [(0, 1), (2, 3), (4, 5)])
    p = 0.3 * X[0] + 0.7 * X[1]
    r = meet_line_plane(np.array([X[2], X[3]]), plane_through(np.array([X[4], X[5], p])))
    meets_all = np.vstack([L, [[p, r]]])
    assert four_line_degeneracy(meets_all) == "line 3 meets the other three"
    for bad in (coplanar, concurrent, meets_all):
        with pytest.raises(DegenerateError, match="000 section 6.3"):
            four_line_invariant(bad)
    assert four_line_degeneracy(lines_through(X, [(0, 1), (2, 3), (4, 5), (6, 7)])) is None


def test_one_line_meeting_two_others_is_not_degenerate(scene_factory):
    # 000 section 6.3: two components vanish, the invariant is (0, 0, 1) up to order.
    X = homogeneous(scene_factory(n=10, seed=13).X)
    L = lines_through(X, [(0, 1), (2, 3), (4, 5), (0, 2)])  # line 3 meets lines 0 and 1
    v = four_line_invariant(L)
    assert np.sort(np.abs(v)) == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)


def test_batched_four_line_invariants_judge_in_the_frame_of_all_lines(scene_factory):
    X = homogeneous(scene_factory(n=16, seed=14).X)
    L = lines_through(X, [(0, 1), (2, 3), (4, 5), (6, 7), (8, 9), (10, 11), (12, 13), (0, 14)])
    subsets = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 2, 7]])  # line 7 meets line 0 only: fine
    out = four_line_invariants(L, subsets)
    for k, s in enumerate(subsets):
        assert invariant_distance(out[k], four_line_invariant(L[s])) < 1e-9
    # A skew quadrilateral (0 and 1 each meet 5 and 6): two components vanish, not degenerate.
    L[5], L[6] = [X[1], X[3]], [X[0], X[2]]
    assert four_line_degeneracy(L, subset=[0, 5, 1, 6]) is None
    L[5] = [X[0], X[3]]  # now 0, 5, 6 pass through x0
    assert four_line_degeneracy(L, subset=[0, 5, 6, 2]) == "lines 0, 5 and 6 pass through one point"
    assert np.all(np.isnan(four_line_invariants(L, [[0, 5, 6, 2]], on_degenerate="nan")))
    with pytest.raises(DegenerateError, match=r"subset 0 \[0, 5, 6, 2\], lines 0, 5 and 6 pass through one point"):
        four_line_invariants(L, [[0, 5, 6, 2]])


def test_four_line_bad_input():
    rng = np.random.default_rng(15)
    with pytest.raises(InputError, match=r"\(n, 2, 4\)"):
        four_line_invariant(rng.normal(size=(4, 4)))
    with pytest.raises(InputError, match="expected 4 lines"):
        four_line_invariant(rng.normal(size=(3, 2, 4)))
    with pytest.raises(NotEnoughMatchesError, match="at least 4 lines"):
        four_line_invariants(rng.normal(size=(3, 2, 4)), [[0, 1, 2, 0]])
    L = rng.normal(size=(4, 2, 4))
    L[2, 1] = 3.0 * L[2, 0]
    with pytest.raises(DegenerateError, match="two points of line 2 coincide"):
        four_line_invariant(L)
    with pytest.raises(InputError, match="conjugate"):
        four_line_invariant_from_cross_ratios(1 + 1j, 2 + 1j)
