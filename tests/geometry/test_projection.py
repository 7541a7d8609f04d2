"""geometry.project and geometry.apply_homography, the one home of each map."""

from __future__ import annotations

import numpy as np

from stereo.geometry import apply_homography, project
from stereo.geometry.projection import COLUMNS_FROM_POINTS


def test_euclidean_and_homogeneous_points_project_alike(scene_factory):
    sc = scene_factory(n=40, views=2, seed=2)
    X4 = np.hstack([sc.X, np.ones((len(sc.X), 1))]) * 3.0  # any scale of the homogeneous points
    for P, uv in zip(sc.P, sc.uv):
        np.testing.assert_allclose(project(P, sc.X), uv, atol=1e-9)
        np.testing.assert_allclose(project(P, X4), uv, atol=1e-9)


def test_many_points_project_as_few_do():
    rng = np.random.default_rng(1)
    P = np.hstack([np.eye(3), [[0.0], [0.0], [10.0]]]) + rng.normal(0.0, 0.1, (3, 4))
    X = rng.uniform(-1.0, 1.0, (COLUMNS_FROM_POINTS + 10, 3))
    many = project(P, X)
    few = np.vstack([project(P, X[i : i + 1000]) for i in range(0, len(X), 1000)])
    np.testing.assert_allclose(many, few, rtol=1e-12, atol=1e-12)


def test_apply_homography_keeps_the_shape_and_none_is_the_identity():
    H = np.array([[1.1, 0.1, 5.0], [-0.2, 0.9, -3.0], [1e-4, 2e-4, 1.0]])
    u, v = np.meshgrid(np.arange(4.0), np.arange(3.0))
    hu, hv = apply_homography(H, u, v)
    assert hu.shape == hv.shape == u.shape
    x = np.stack([u.ravel(), v.ravel(), np.ones(u.size)]).T @ H.T
    np.testing.assert_allclose(np.column_stack([hu.ravel(), hv.ravel()]), x[:, :2] / x[:, 2:], rtol=1e-12)
    assert apply_homography(None, u, v) == (u, v)
