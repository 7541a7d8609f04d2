"""Absolute orientation against synthetic truth: cameras, GCP residuals, blunders, filters."""

import numpy as np
import pytest

from stereo.config import GcpConfig
from stereo.geometry import project
from stereo.recon.orientation import GroundObservations, _projection_jacobian, orient
from stereo.recon.points import world_points
from tests.truth import true_fundamental


def scene(scene_factory, noise=0.3, blunder=None, seed=5):
    sc = scene_factory(n=1500, noise=0.0, seed=seed, offset=(5e5, 4.2e6, 300.0))
    P1, P2 = sc.P
    rng = np.random.default_rng(seed)
    gcp = rng.choice(len(sc.X), 12, replace=False)
    ids = np.concatenate([gcp, gcp]).astype(str)
    xyz = np.concatenate([sc.X[gcp], sc.X[gcp]])
    view = np.repeat([0, 1], 12)
    uv = np.concatenate([sc.uv[0][gcp], sc.uv[1][gcp]]) + rng.normal(0, noise, (24, 2))
    if blunder is not None:
        uv[blunder] += [10.0, -6.0]
    return sc, ids, xyz, view, uv


def test_noise_free_orientation_recovers_the_cameras(scene_factory):
    sc, ids, xyz, view, uv = scene(scene_factory, noise=0.0)
    o = orient(true_fundamental(*sc.P), sc.uv[0], sc.uv[1], GroundObservations(ids, xyz, view, uv), GcpConfig())
    assert o.gcp_residual_px.max() < 1e-4
    pts = world_points(o.A1, o.A2, sc.uv[0], sc.uv[1], xyz)
    assert pts.keep.mean() > 0.99  # a random cloud has a few isolated points
    assert np.abs(pts.xyz - sc.X).max() < 1e-3  # metres, UTM-sized coordinates
    np.testing.assert_allclose(project(o.A2, sc.X), sc.uv[1], atol=1e-4)


@pytest.mark.parametrize("with_points", [False, True])
def test_the_bundles_analytic_jacobian_matches_finite_differences(with_points):
    rng = np.random.default_rng(3)
    C = rng.normal(size=(3, 4))
    X = rng.normal(size=(6, 3)) + [0.0, 0.0, 6.0]
    point_cols = 12 + 3 * np.arange(6) if with_points else None
    cols, vals = _projection_jacobian(C, X, 0, point_cols)

    def pixels(p):
        return project(p[:12].reshape(3, 4), p[12:].reshape(-1, 3) if with_points else X).ravel()

    p0 = np.concatenate([C.ravel(), X.ravel()]) if with_points else C.ravel()
    step = 1e-6 * np.eye(len(p0))
    numeric = np.column_stack([(pixels(p0 + e) - pixels(p0 - e)) / 2e-6 for e in step])
    analytic = np.zeros_like(numeric)
    for n in range(6):
        for r in range(2):
            analytic[2 * n + r, cols[n, r]] = vals[n, r]
    np.testing.assert_allclose(analytic, numeric, atol=1e-5 * np.abs(numeric).max())


def test_bundle_fits_gcps_no_worse_than_the_linear_h(scene_factory):
    sc, ids, xyz, view, uv = scene(scene_factory, noise=0.3)
    o = orient(true_fundamental(*sc.P), sc.uv[0], sc.uv[1], GroundObservations(ids, xyz, view, uv), GcpConfig())
    assert np.sqrt(np.mean(o.gcp_residual_px**2)) <= np.sqrt(np.mean(o.gcp_residual_linear_px**2)) + 1e-6
    assert o.gcp_residual_px.max() < 1.5
    assert not o.blunder_ids
    err = np.linalg.norm(world_points(o.A1, o.A2, sc.uv[0], sc.uv[1], xyz).xyz - sc.X, axis=1)
    assert np.median(err) < 0.5  # metres on a 100 m scene


@pytest.mark.parametrize("reject", [False, True])
def test_a_blunder_is_flagged_and_can_be_dropped(scene_factory, reject):
    sc, ids, xyz, view, uv = scene(scene_factory, noise=0.3, blunder=3)
    o = orient(true_fundamental(*sc.P), sc.uv[0], sc.uv[1], GroundObservations(ids, xyz, view, uv),
               GcpConfig(reject_blunders=reject))
    if reject:
        assert o.dropped_ids == [ids[3]]
        clean = ids != ids[3]
        assert o.gcp_residual_px[clean].max() < 1.5
    else:
        assert ids[3] in o.blunder_ids and not o.dropped_ids


def test_filters_remove_points_behind_and_far_off(scene_factory):
    sc, ids, xyz, view, uv = scene(scene_factory, noise=0.0)
    o = orient(true_fundamental(*sc.P), sc.uv[0], sc.uv[1], GroundObservations(ids, xyz, view, uv), GcpConfig())
    uv1, uv2 = sc.uv[0].copy(), sc.uv[1].copy()
    raised = sc.X[:5] + [0.0, 0.0, 90.0]  # wrong matches: points far above the ground control
    uv2[:5] = project(sc.P[1], raised)
    uv1[:5] = project(sc.P[0], raised)
    pts = world_points(o.A1, o.A2, uv1, uv2, xyz)
    assert not pts.keep[:5].any()
    assert pts.removed["outside_height_range"] >= 5
    assert pts.keep[5:].mean() > 0.99
    assert sum(pts.removed.values()) >= 5
