"""Lines in space (000 section 6): from two views (Lemma 6.11), quadric through three lines (Lemma 6.12),
transversals (Theorem 6.13)."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError
from stereo.geometry.cameras import cameras_from_fundamental
from stereo.geometry.fundamental import fundamental_from_matches
from stereo.geometry.invariants import four_line_invariants, invariant_distance
from stereo.geometry.lines3d import (
    line_determinant,
    lines_from_two_views,
    plane_through,
    quadric_through_lines,
    transversals,
)


def homogeneous(X):
    return np.hstack([X, np.ones((len(X), 1))])


def image_lines(P, A, B):
    """Image lines (L, 3) of the space lines through rows of A and B (homogeneous)."""
    return np.cross(A @ P.T, B @ P.T)


def distance_to_span(points, L):
    """Sine of the angle between each (unit) point and the 2-D span of its line, (L, k)."""
    basis = np.linalg.svd(L)[2][:, :2, :]  # (L, 2, 4)
    p = points / np.linalg.norm(points, axis=-1, keepdims=True)
    proj = np.einsum("lki,lai,laj->lkj", p, basis, basis)
    return np.linalg.norm(p - proj, axis=-1)


def test_lines_from_two_views_with_true_cameras_are_the_space_lines(scene_factory):
    sc = scene_factory(n=20, views=2, seed=0)
    Xh = homogeneous(sc.X)
    A, B = Xh[:10], Xh[10:]
    L = lines_from_two_views(sc.P[0], sc.P[1], image_lines(sc.P[0], A, B), image_lines(sc.P[1], A, B))
    assert L.shape == (10, 2, 4)
    assert np.allclose(np.einsum("lai,lbi->lab", L, L), np.eye(2))  # orthonormal points
    residual = distance_to_span(np.stack([A, B, 0.3 * A + 0.7 * B], axis=1), L)
    assert residual.max() < 1e-9


def test_lines_from_a_realisation_of_q_have_the_true_invariants(scene_factory):
    # 000 section 6.1: with any realisation of Q the lines are right up to a collineation.
    sc = scene_factory(n=40, views=2, seed=1)
    Xh = homogeneous(sc.X)
    A, B = Xh[:12], Xh[12:24]
    P1, P2 = cameras_from_fundamental(fundamental_from_matches(sc.uv[0], sc.uv[1]))
    L = lines_from_two_views(P1, P2, image_lines(sc.P[0], A, B), image_lines(sc.P[1], A, B))
    truth = np.stack([A, B], axis=1)
    subsets = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11], [0, 5, 10, 3]])
    d = invariant_distance(four_line_invariants(L, subsets), four_line_invariants(truth, subsets))
    assert d.max() < 1e-7


def test_a_line_in_an_epipolar_plane_is_rejected(scene_factory):
    sc = scene_factory(n=2, views=2, seed=2)
    c1 = np.linalg.svd(sc.P[0])[2][-1]
    c2 = np.linalg.svd(sc.P[1])[2][-1]
    a = homogeneous(sc.X[:1])[0]
    b = a + 0.4 * c1 + 0.3 * c2  # in the plane of a and the two camera centres
    l1 = image_lines(sc.P[0], a[None], b[None])
    l2 = image_lines(sc.P[1], a[None], b[None])
    with pytest.raises(DegenerateError, match="epipolar plane"):
        lines_from_two_views(sc.P[0], sc.P[1], l1, l2)


def test_lines_from_two_views_bad_input(scene_factory):
    sc = scene_factory(n=2, views=2, seed=3)
    with pytest.raises(InputError, match=r"\(L, 3\)"):
        lines_from_two_views(sc.P[0], sc.P[1], np.ones((2, 2)), np.ones((2, 3)))
    with pytest.raises(InputError, match="same number"):
        lines_from_two_views(sc.P[0], sc.P[1], np.ones((2, 3)), np.ones((3, 3)))
    with pytest.raises(DegenerateError, match="a = b = 0"):
        lines_from_two_views(sc.P[0], sc.P[1], np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 1.0]]))


def test_line_determinant_vanishes_exactly_when_lines_meet():
    rng = np.random.default_rng(4)
    a, b, c = rng.normal(size=(3, 4))
    assert abs(line_determinant(np.array([a, b]), np.array([a + c, c]))) < 1e-12  # meet at a + c
    assert abs(line_determinant(np.array([a, b]), np.array([c, rng.normal(size=4)]))) > 1e-3


def test_plane_through_three_points_contains_them():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(3, 4))
    pi = plane_through(pts)
    assert np.abs(pts @ pi).max() < 1e-12 * np.linalg.norm(pi)
    x = rng.normal(size=4)
    assert pi @ x == pytest.approx(np.linalg.det(np.vstack([pts, x])), rel=1e-12)  # eq. (14) sign convention


def test_quadric_contains_the_lines_and_is_the_locus_of_lemma_6_12():
    rng = np.random.default_rng(6)
    L = rng.normal(size=(3, 2, 4))
    S = quadric_through_lines(L)
    assert np.allclose(S, S.T)
    t = rng.normal(size=(3, 5, 2))
    on_lines = np.einsum("lka,lai->lki", t, L).reshape(-1, 4)
    assert np.abs(np.einsum("ni,ij,nj->n", on_lines, S, on_lines)).max() < 1e-12 * np.abs(on_lines).max() ** 2
    # Points of the quadric: where random lines meet it.
    found = 0
    for _ in range(20):
        a, b = rng.normal(size=(2, 4))
        qa, qb, qab = a @ S @ a, b @ S @ b, a @ S @ b
        disc = qab**2 - qa * qb
        if disc <= 0:
            continue
        for s in ((-qab + np.sqrt(disc)) / qa, (-qab - np.sqrt(disc)) / qa):
            x = s * a + b
            # The planes through x and each line meet in a common line: rank 2 (the lemma's condition).
            planes = np.array([plane_through(np.vstack([L[i], x[None]])) for i in range(3)])
            sv = np.linalg.svd(planes / np.linalg.norm(planes, axis=1, keepdims=True), compute_uv=False)
            assert sv[2] < 1e-8
            found += 1
    assert found >= 4
    off = rng.normal(size=4)
    planes = np.array([plane_through(np.vstack([L[i], off[None]])) for i in range(3)])
    assert np.linalg.svd(planes / np.linalg.norm(planes, axis=1, keepdims=True), compute_uv=False)[2] > 1e-3


def test_quadric_needs_skew_lines():
    rng = np.random.default_rng(7)
    L = rng.normal(size=(3, 2, 4))
    L[1, 0] = L[0, 0] + L[0, 1]  # lines 0 and 1 meet
    with pytest.raises(DegenerateError, match="lines 0 and 1 meet"):
        quadric_through_lines(L)


@pytest.mark.parametrize("seed,is_complex", [(0, False), (2, False), (3, False), (1, True), (13, True)])
def test_transversals_meet_all_four_lines(seed, is_complex):
    L = np.random.default_rng(seed).normal(size=(4, 2, 4))
    T = transversals(L)
    assert T.shape == (2, 2, 4)
    assert np.iscomplexobj(T) == is_complex
    for k in range(2):
        for i in range(4):
            B = np.linalg.svd(L[i])[2][:2]
            assert abs(line_determinant(T[k], B)) < 1e-9
    if np.iscomplexobj(T):
        assert np.allclose(T[1], np.conj(T[0]))


def test_transversals_of_meeting_lines_are_rejected():
    rng = np.random.default_rng(8)
    L = rng.normal(size=(4, 2, 4))
    L[3, 1] = L[2, 0]  # lines 2 and 3 meet
    with pytest.raises(DegenerateError, match="lines 2 and 3 meet"):
        transversals(L)
