"""triangulate, triangulate_many, ray_distance against synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError
from stereo.geometry.cameras import cameras_from_fundamental
from stereo.geometry.normalize import from_homogeneous
from stereo.geometry.residuals import reprojection_error
from stereo.geometry.triangulation import ray_distance, triangulate, triangulate_many
from tests.truth import true_fundamental

UTM = (4e5, 7e6, 300.0)
EXTENT = 100.0  # metres, make_scene's default



def rms_reprojection(Ps, X, uvs, masks=None):
    masks = masks or [np.ones(len(X), bool)] * len(Ps)
    err = np.concatenate([reprojection_error(P, X[m], uv[m]) for P, uv, m in zip(Ps, uvs, masks)])
    return float(np.sqrt(np.mean(err**2)))


@pytest.mark.parametrize("seed", [0, 1])
def test_linear_exact_in_realised_frame(scene_factory, seed):
    scene = scene_factory(n=80, seed=seed, offset=UTM)
    P1, P2 = cameras_from_fundamental(true_fundamental(*scene.P))
    X = triangulate(P1, P2, *scene.uv)
    assert X.shape == (80, 4)
    np.testing.assert_allclose(np.linalg.norm(X, axis=1), 1.0, atol=1e-12)
    assert np.all(X[:, 3] >= 0)
    assert reprojection_error(P1, X, scene.uv[0]).max() < 1e-6
    assert reprojection_error(P2, X, scene.uv[1]).max() < 1e-6


@pytest.mark.parametrize("method", ["linear", "midpoint"])
@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), UTM])
def test_exact_in_true_frame(scene_factory, method, offset):
    scene = scene_factory(n=80, seed=2, offset=offset)
    X = from_homogeneous(triangulate(*scene.P, *scene.uv, method=method))
    # 1e-9 of the scene's extent, also with UTM-sized coordinates.
    assert np.abs(X - scene.X).max() < 1e-9 * EXTENT


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_linear_noisy_reprojection_near_optimal(scene_factory, seed):
    scene = scene_factory(n=400, seed=seed, noise=0.5)
    P1, P2 = cameras_from_fundamental(true_fundamental(*scene.P))
    X_realised = triangulate(P1, P2, *scene.noisy)
    X_true = triangulate(*scene.P, *scene.noisy)
    rms = rms_reprojection([P1, P2], X_realised, scene.noisy)
    # Two views, 0.5 px noise: the least-squares optimum is 0.5 / sqrt(2) = 0.354 px;
    # the DLT with unit rows only (no reweighting) gives 0.34 to 0.73 px on
    # these scenes depending on the frame.
    assert rms < 0.4
    assert rms_reprojection(scene.P, X_true, scene.noisy) == pytest.approx(rms, abs=1e-3)
    # Nearly the same image points in either projective frame (the reweighted
    # DLT's fixed point depends slightly on the frame: measured <= 0.026 px).
    for P_r, P_t in zip([P1, P2], scene.P):
        a = from_homogeneous(X_realised @ P_r.T)
        b = from_homogeneous(X_true @ P_t.T)
        assert np.abs(a - b).max() < 0.05


def test_midpoint_noisy_reprojection(scene_factory):
    scene = scene_factory(n=400, seed=6, noise=0.5)
    X = triangulate(*scene.P, *scene.noisy, method="midpoint")
    assert rms_reprojection(scene.P, X, scene.noisy) < 0.45


def test_many_views_with_masks_exact(scene_factory):
    scene = scene_factory(n=60, views=3, seed=7, offset=UTM)
    masks = [np.ones(60, bool), np.ones(60, bool), np.ones(60, bool)]
    masks[0][:15] = False  # seen in views 1 and 2 only
    masks[2][15:30] = False  # seen in views 0 and 1 only
    uvs = [np.where(m[:, None], uv, np.nan) for uv, m in zip(scene.uv, masks)]
    X = from_homogeneous(triangulate_many(scene.P, uvs, masks))
    assert np.abs(X - scene.X).max() < 1e-9 * EXTENT


def test_many_views_noisy(scene_factory):
    scene = scene_factory(n=400, views=3, seed=8, noise=0.5)
    X = triangulate_many(scene.P, scene.noisy)
    # Three views: optimum RMS is 0.5 * sqrt(3 / 3) = 0.5 px.
    assert rms_reprojection(scene.P, X, scene.noisy) < 0.55
    assert np.sqrt(np.mean((from_homogeneous(X) - scene.X) ** 2)) < 0.1  # metres


def test_two_views_of_many_equals_triangulate(scene_factory):
    scene = scene_factory(n=30, seed=9, noise=0.5)
    np.testing.assert_allclose(triangulate_many(scene.P, scene.noisy), triangulate(*scene.P, *scene.noisy), atol=1e-12)


def _closest_points_lstsq(P1, P2, uv1, uv2):
    """Independent reference: per point, lstsq for the ray parameters."""
    out = []
    for a, b in zip(uv1, uv2):
        rays = []
        for P, u in ((P1, a), (P2, b)):
            M = P[:, :3]
            rays.append((-np.linalg.solve(M, P[:, 3]), np.linalg.solve(M, [u[0], u[1], 1.0])))
        (c1, d1), (c2, d2) = rays
        (lam, mu), *_ = np.linalg.lstsq(np.column_stack([d1, -d2]), c2 - c1, rcond=None)
        out.append((c1 + lam * d1, c2 + mu * d2))
    return np.array(out)  # (N, 2, 3)


def test_ray_distance_and_midpoint_match_reference(scene_factory):
    scene = scene_factory(n=25, seed=10, noise=0.5)
    ref = _closest_points_lstsq(*scene.P, *scene.noisy)
    dist = ray_distance(*scene.P, *scene.noisy)
    np.testing.assert_allclose(dist, np.linalg.norm(ref[:, 0] - ref[:, 1], axis=1), rtol=1e-6, atol=1e-9)
    assert np.all(dist > 1e-4)  # noisy rays do miss each other, by centimetres
    assert dist.max() < 0.5
    mid = from_homogeneous(triangulate(*scene.P, *scene.noisy, method="midpoint"))
    np.testing.assert_allclose(mid, ref.mean(axis=1), atol=1e-8)


def test_ray_distance_exact_is_zero_utm(scene_factory):
    scene = scene_factory(n=40, seed=11, offset=UTM)
    assert ray_distance(*scene.P, *scene.uv).max() < 1e-6  # metres


def test_parallel_rays():
    K = np.array([[1000.0, 5.0, 320.0], [0.0, 980.0, 240.0], [0.0, 0.0, 1.0]])
    baseline = np.array([10.0, 0.0, 0.0])
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K @ np.hstack([np.eye(3), -baseline[:, None]])
    uv = np.array([[400.0, 300.0], [100.0, 50.0]])
    d = np.linalg.solve(K, np.column_stack([uv, np.ones(2)]).T).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    np.testing.assert_allclose(ray_distance(P1, P2, uv, uv), np.linalg.norm(np.cross(baseline, d), axis=1), rtol=1e-12)
    for method in ("linear", "midpoint"):
        X = triangulate(P1, P2, uv, uv, method=method)
        assert np.abs(X[:, 3]).max() < 1e-12  # the rays meet at infinity
        np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", X[:, :3], d)), 1.0, atol=1e-12)


def test_empty_input(scene_factory):
    P = scene_factory(n=5, seed=12).P
    empty = np.zeros((0, 2))
    assert triangulate(*P, empty, empty).shape == (0, 4)
    assert triangulate(*P, empty, empty, method="midpoint").shape == (0, 4)
    assert ray_distance(*P, empty, empty).shape == (0,)


def test_bad_inputs(scene_factory):
    scene = scene_factory(n=10, seed=13)
    uv1, uv2 = scene.uv
    bad = uv1.copy()
    bad[3, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        triangulate(*scene.P, bad, uv2)
    with pytest.raises(InputError, match="NaN"):
        ray_distance(*scene.P, uv1, np.where(bad == bad, uv2, np.inf))
    with pytest.raises(InputError, match="same number"):
        triangulate(*scene.P, uv1, uv2[:-1])
    with pytest.raises(InputError, match=r"\(N, 2\)"):
        triangulate(*scene.P, uv1[:, :1], uv2)
    with pytest.raises(InputError, match="method"):
        triangulate(*scene.P, uv1, uv2, method="optimal")
    with pytest.raises(InputError, match="3x4"):
        triangulate(scene.P[0][:2], scene.P[1], uv1, uv2)
    masks = [np.ones(10, bool), np.ones(10, bool)]
    masks[1][4] = False
    with pytest.raises(InputError, match="fewer than 2 views"):
        triangulate_many(scene.P, scene.uv, masks)
    with pytest.raises(InputError, match="boolean"):
        triangulate_many(scene.P, scene.uv, [np.ones(10), np.ones(10)])
    with pytest.raises(InputError, match="at least 2 cameras"):
        triangulate_many(scene.P[:1], scene.uv[:1])


def test_degenerate_cameras(scene_factory):
    scene = scene_factory(n=10, seed=14)
    P = scene.P[0]
    with pytest.raises(DegenerateError, match="common centre"):
        triangulate(P, np.diag([2.0, 1.0, 1.0]) @ P, *scene.uv)
    affine = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    with pytest.raises(DegenerateError, match="infinity"):
        triangulate(affine, scene.P[1], *scene.uv, method="midpoint")
