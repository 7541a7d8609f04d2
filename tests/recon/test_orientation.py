"""Absolute orientation against synthetic truth: cameras, GCP residuals, blunders, filters."""

from dataclasses import replace

import numpy as np
import pytest

from stereo.config import GcpConfig
from stereo.geometry import project
from stereo.recon.gcp_refine import MAX_TIE_WEIGHT, field_weight, tie_weight
from stereo.recon.orientation import GroundObservations, SurfaceTies, _projection_jacobian, orient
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


def surface_scene(scene_factory, seed=7, n_tied=8, n_clicked=4, noise_px=0.3):
    """Matches and GCPs on a smooth terrain seen by the cameras of a scene.
    ``n_tied`` GCPs were moved onto the match field (as by
    stereo.recon.gcp_refine): their two observations lie on it, slid along
    the surface by the clicks' noise ``noise_px``, with the field's
    derivative there; ``n_clicked`` more, beyond the matches' reach, keep
    their two clicks, each off by that noise."""
    cams = scene_factory(n=10, seed=seed, offset=(5e5, 4.2e6, 300.0)).P
    rng = np.random.default_rng(seed)

    def ground(xy):
        x, y = xy[:, 0] - 5e5, xy[:, 1] - 4.2e6
        return np.column_stack([xy, 300.0 + 15.0 * np.sin(x / 9.0) * np.cos(y / 11.0) + 0.2 * x])

    X = ground(np.array([5e5, 4.2e6]) + rng.uniform(-45, 45, (3000, 2)))
    uv1, uv2 = project(cams[0], X), project(cams[1], X)
    n = n_tied + n_clicked
    gcp = ground(np.array([5e5, 4.2e6]) + rng.uniform(-40, 40, (n, 2)))
    gsd = 0.1  # metres: about 1000 px over the scene's 100 m
    slid = ground(gcp[:n_tied, :2] + rng.normal(0.0, noise_px * gsd, (n_tied, 2)))

    def field(u):  # the match field at first-image points u: the second image's view of the ground under them
        xy = slid[:, :2].copy()
        for _ in range(20):  # Newton steps on the ground's projection
            d = 1e-4
            base = project(cams[0], ground(xy))
            jac = np.stack([(project(cams[0], ground(xy + [d, 0.0])) - base) / d,
                            (project(cams[0], ground(xy + [0.0, d])) - base) / d], axis=2)
            xy = xy + np.linalg.solve(jac, (u - base)[..., None])[..., 0]
        return project(cams[1], ground(xy))

    u1 = project(cams[0], slid)
    step = 1e-3
    jacobian = np.stack([(field(u1 + [step, 0.0]) - field(u1 - [step, 0.0])) / (2 * step),
                         (field(u1 + [0.0, step]) - field(u1 - [0.0, step])) / (2 * step)], axis=2)
    clicked = [project(P, gcp[n_tied:]) + rng.normal(0.0, noise_px, (n_clicked, 2)) for P in cams]
    uv = np.concatenate([u1, clicked[0], project(cams[1], slid), clicked[1]])
    ids = np.tile(np.arange(n).astype(str), 2)
    obs = GroundObservations(ids, np.concatenate([gcp, gcp]), np.repeat([0, 1], n), uv)
    ties = SurfaceTies(np.arange(n_tied), n + np.arange(n_tied), jacobian, np.full(n_tied, MAX_TIE_WEIGHT))
    return cams, X, uv1, uv2, obs, ties


def test_gcps_tied_to_the_match_field_give_better_heights(scene_factory):
    errors = {False: [], True: []}
    for seed in range(7, 13):
        cams, X, uv1, uv2, obs, ties = surface_scene(scene_factory, seed=seed)
        for tied in (False, True):
            o = orient(true_fundamental(*cams), uv1, uv2, replace(obs, ties=ties if tied else None), GcpConfig())
            z = world_points(o.A1, o.A2, uv1, uv2, obs.xyz).xyz[:, 2]
            errors[tied].append(np.sqrt(np.mean((z - X[:, 2]) ** 2)))
    # The tied GCPs' heights are right, their positions off along the
    # surface; held to it, they outweigh the clicked ones' noisy parallaxes.
    assert all(t < u for t, u in zip(errors[True], errors[False], strict=True))
    assert np.mean(errors[True]) < 0.7 * np.mean(errors[False])


def test_surface_ties_among_the_kept_observations():
    ties = SurfaceTies(np.array([0, 1, 2]), np.array([3, 4, 5]), np.arange(12.0).reshape(3, 2, 2),
                       np.array([2.0, 3.0, 4.0]))
    keep = np.array([True, False, True, True, True, False])
    kept = ties.among(keep)
    np.testing.assert_array_equal(kept.first, [0])  # only the tie (0, 3) has both observations kept
    np.testing.assert_array_equal(kept.second, [2])
    np.testing.assert_array_equal(kept.weight, [2.0])
    joined = SurfaceTies.joined([ties, kept])
    assert len(joined.first) == 4 and joined.jacobian.shape == (4, 2, 2)
    assert len(SurfaceTies.joined([]).first) == 0


def test_tie_weight_is_the_ratio_of_the_clicks_error_to_the_fields():
    click, fld = 0.6, np.array([0.05, 0.2, 0.6, 2.0])
    w = field_weight(click, fld, np.ones(4, bool))
    np.testing.assert_allclose(tie_weight(w[:3]), np.minimum(click / fld[:3], MAX_TIE_WEIGHT))
    assert tie_weight(np.array([1.0]))[0] == MAX_TIE_WEIGHT
