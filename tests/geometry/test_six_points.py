"""Six points in three views (000 section 7, Propositions 7.14 and 7.15), against synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError
from stereo.geometry.cameras import fundamental_from_cameras
from stereo.geometry.invariants import invariant_distance, six_point_invariant
from stereo.geometry.normalize import skew
from stereo.geometry.six_points import (
    six_points_three_views,
    view_quadric,
)


def homogeneous(X):
    return np.hstack([X, np.ones((len(X), 1))])


def canonical_frame(X):
    """The collineation H with H x_i ~ e_i (i = 1..4), H x5 = (1, 1, 1, 1)."""
    A = X[:4].T
    return np.linalg.inv(A * np.linalg.solve(A, X[4]))


def same_up_to_scale(A, B):
    return float(invariant_distance(np.ravel(A), np.ravel(B)))


@pytest.mark.parametrize("seed", range(5))
def test_the_true_structure_and_fundamental_matrices_are_among_the_solutions(scene_factory, seed):
    sc = scene_factory(n=6, views=3, seed=seed)
    sols = six_points_three_views(*sc.uv)
    assert len(sols) in (1, 3)
    truth = six_point_invariant(homogeneous(sc.X))
    best = min(range(len(sols)), key=lambda k: invariant_distance(truth, sols[k].X[5]))
    assert invariant_distance(truth, sols[best].X[5]) < 1e-8
    for (i, j), Q in sols[best].fundamentals.items():
        assert same_up_to_scale(Q, fundamental_from_cameras(sc.P[i], sc.P[j])) < 1e-8
    # Every solution reproduces the images exactly with its own cameras.
    for s in sols:
        for P, uv in zip(s.cameras, sc.uv):
            x = s.X @ P.T
            assert np.abs(x[:, :2] / x[:, 2:] - uv).max() < 1e-6


def test_each_solution_lies_on_the_three_quadrics_which_share_the_five_frame_points(scene_factory):
    # Of the 8 intersections of three quadrics counted by Proposition 7.15, the
    # five frame points are common to all three: at most 3 are solutions.
    sc = scene_factory(n=6, views=3, seed=0)
    H = canonical_frame(homogeneous(sc.X))
    frame = np.vstack([np.eye(4), np.ones(4)])
    quadrics = [view_quadric(uv) for uv in sc.uv]
    for k, S in enumerate(quadrics):
        assert np.abs(np.einsum("ni,ij,nj->n", frame, S, frame)).max() < 1e-12
        centre = np.linalg.svd(sc.P[k] @ np.linalg.inv(H))[2][-1]  # the camera centre, canonical frame
        assert abs(centre @ S @ centre) < 1e-12
    for s in six_points_three_views(*sc.uv):
        assert max(abs(s.X[5] @ S @ s.X[5]) for S in quadrics) < 1e-12


def test_view_quadric_is_the_determinant_of_eq_20(scene_factory):
    # Proposition 7.14: det(A) = 0 of the 12x12 system (20), with x1..x5 canonical,
    # is a quadric in x6, the same (up to scale) as view_quadric.
    sc = scene_factory(n=6, views=1, seed=1)
    uv = sc.uv[0]
    S = view_quadric(uv)
    frame = np.vstack([np.eye(4), np.ones(4)])
    rng = np.random.default_rng(1)
    ratios = []
    for _ in range(6):
        X = np.vstack([frame, rng.normal(size=4)])
        zero = np.zeros(4)
        rows = []
        for x, (u, v) in zip(X, (uv - 500.0) / 500.0):  # any fixed image frame
            rows.append(np.concatenate([x, zero, -u * x]))
            rows.append(np.concatenate([zero, x, -v * x]))
        ratios.append(np.linalg.det(np.array(rows)) / (X[5] @ S @ X[5]))
    assert np.ptp(ratios) < 1e-8 * np.abs(ratios).max()


def test_fundamental_from_cameras_is_proposition_4_4(scene_factory):
    sc = scene_factory(n=10, views=2, seed=2)
    (M, p), (M2, p2) = ((P[:, :3], P[:, 3]) for P in sc.P)
    t, t2 = -np.linalg.solve(M, p), -np.linalg.solve(M2, p2)  # P = (M | -M t)
    adj = np.linalg.det(M2) * np.linalg.inv(M2).T  # M'*
    Q44 = adj @ M.T @ skew(M @ (t2 - t))
    Q = fundamental_from_cameras(sc.P[0], sc.P[1])
    assert same_up_to_scale(Q, Q44) < 1e-10
    x1, x2 = homogeneous(sc.uv[0]), homogeneous(sc.uv[1])
    assert np.abs(np.einsum("ni,ij,nj->n", x2, Q, x1)).max() < 1e-9 * np.linalg.norm(x1) * np.linalg.norm(x2)


@pytest.mark.parametrize("seed", [0, 1])
def test_fundamental_from_cameras_with_utm_sized_world_coordinates(scene_factory, seed):
    """Absolute cameras of a UTM frame (a fourth column a million times the
    others): the same Q as with the world's origin moved to the first centre."""
    from stereo.geometry.residuals import epipolar_distance
    from tests.truth import true_fundamental

    sc = scene_factory(n=30, views=2, seed=seed, offset=(4e5, 7e6, 300.0))
    Q = fundamental_from_cameras(sc.P[0], sc.P[1])
    assert same_up_to_scale(Q, true_fundamental(sc.P[0], sc.P[1])) < 1e-8
    assert epipolar_distance(Q, *sc.uv).max() < 1e-6


def test_six_points_bad_input(scene_factory):
    sc = scene_factory(n=7, views=3, seed=3)
    with pytest.raises(InputError, match="exactly 6"):
        six_points_three_views(sc.uv[0], sc.uv[1], sc.uv[2])
    uv = [u[:6].copy() for u in sc.uv]
    uv[1][2] = 0.5 * (uv[1][0] + uv[1][1])  # points 0, 1, 2 collinear in view 2
    with pytest.raises(DegenerateError, match=r"uv2: points \[0, 1, 2\] are collinear"):
        six_points_three_views(*uv)
    with pytest.raises(DegenerateError, match="share a centre"):
        fundamental_from_cameras(sc.P[0], 2.0 * sc.P[0])
