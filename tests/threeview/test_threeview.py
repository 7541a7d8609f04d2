"""Three-view runs (002 section 4): match triples and their checks, three cameras, a synthetic triplet end to end."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from stereo.config import DemConfig, GcpConfig
from stereo.dem import make_dem
from stereo.errors import NotEnoughMatchesError
from stereo.eval import score_dem
from stereo.geometry import project
from stereo.geometry.resection import projective_cameras
from stereo.geometry.transfer import transfer_epipolar
from stereo.io.ply import read_ply
from stereo.match.threeway import (
    check_triples,
    epipolar_angle,
    field_at,
    join_on_grid,
    third_camera,
    transfer_to_third,
)
from stereo.recon.gcp_refine import refine_gcp_observations
from stereo.recon.orientation import GroundObservations, orient, orient_cameras
from stereo.recon.points import world_points_many
from stereo.run import run_pair
from stereo.synth import SynthSpec, synthesize
from tests.conftest import look_at_camera
from tests.truth import true_fundamental

UTM = (5e5, 4.2e6, 300.0)


def cli(*args):
    return subprocess.run([sys.executable, "-m", "stereo", *map(str, args)], capture_output=True, text=True,
                          timeout=300, check=False)


THIRD_ONLY = ("G01", "G02")  # GCPs whose left and right clicks the fixture removes


@pytest.fixture(scope="module")
def triplet(tmp_path_factory):
    """A 256 px synthetic triplet (two of its GCPs clicked in the third image only), its three-view run and
    its left-right pair run (through ``--views``)."""
    base = tmp_path_factory.mktemp("threeview")
    folder = base / "triplet"
    synthesize(folder, SynthSpec(views=3, size=256, seed=0))
    rows = (folder / "gcps.csv").read_text().splitlines()
    keep = [r for r in rows if not (r.split(",")[0] in THIRD_ONLY and r.split(",")[4] != "third")]
    assert len(keep) == len(rows) - 2 * len(THIRD_ONLY)
    (folder / "gcps.csv").write_text("\n".join(keep) + "\n")
    out = base / "out3"
    result = run_pair(folder, out)
    pair_out = base / "out2"
    done = cli("run", folder, "--views", "left", "right", "--out", pair_out, "--no-report", "--quiet")
    assert done.returncode == 0, done.stderr
    return folder, out, result, pair_out


def three_view_scene(scene_factory, noise=0.0, seed=3):
    sc = scene_factory(n=400, views=3, noise=noise, seed=seed, offset=UTM)
    uv1, uv2, uv3 = sc.noisy
    P1, P2 = projective_cameras(true_fundamental(sc.P[0], sc.P[1]), uv1, uv2)
    return sc, (P1, P2, third_camera(P1, P2, uv1, uv2, uv3))


def test_resected_third_camera_transfers_exactly(scene_factory):
    sc, cams = three_view_scene(scene_factory)
    predicted, angle = transfer_to_third(cams, sc.uv[0], sc.uv[1])
    assert np.abs(predicted - sc.uv[2]).max() < 1e-6
    assert np.all(angle > 0.1)  # general cameras: the epipolar transfer is defined too
    Q13, Q23 = true_fundamental(sc.P[0], sc.P[2]), true_fundamental(sc.P[1], sc.P[2])
    far = angle > 5.0
    np.testing.assert_allclose(transfer_epipolar(Q13, Q23, sc.uv[0][far], sc.uv[1][far]), sc.uv[2][far], atol=1e-5)


def test_the_checks_reject_planted_wrong_matches(scene_factory):
    sc, cams = three_view_scene(scene_factory, noise=0.1)
    uv1, uv2, uv3 = (u.copy() for u in sc.noisy)
    rotated = sc.uv[2] + np.random.default_rng(1).normal(0, 0.1, uv3.shape)  # the right-third matching
    wrong_third = np.arange(0, 5)  # the left-third matching off by a few pixels
    uv3[wrong_third] += [3.0, -2.0]
    # Both pairwise matchings chose the same wrong height on the left ray: the
    # transfer holds, only the right-third matching (from the wrong right
    # point it finds the surface at another depth) can tell.
    wrong_height = np.arange(5, 10)
    X = sc.X[wrong_height]
    ray = X - (-np.linalg.solve(sc.P[0][:, :3], sc.P[0][:, 3]))
    X_wrong = X + 0.05 * ray
    uv2[wrong_height] = project(sc.P[1], X_wrong)
    uv3[wrong_height] = project(sc.P[2], X_wrong)
    ray2 = X_wrong - (-np.linalg.solve(sc.P[1][:, :3], sc.P[1][:, 3]))
    rotated[wrong_height] = project(sc.P[2], X_wrong - 0.05 * ray2)
    rotated[10:15] = np.nan  # the right-third matching found nothing there

    checks = check_triples(uv3, transfer_to_third(cams, uv1, uv2)[0], rotated)
    assert checks["transfer_rejected"][wrong_third].all()
    assert not checks["transfer_rejected"][wrong_height].any()
    assert checks["rotation_rejected"][wrong_height].all()
    assert checks["unconfirmed"][10:15].all()
    assert checks["confirmed"][15:].mean() > 0.95
    assert checks["transfer_tol_px"] < 1.0 and checks["rotation_tol_px"] < 1.0


def test_epipolar_transfer_fails_for_collinear_centres_and_the_tensor_does_not():
    """An along-track triplet: the three centres on one line, every point on a trifocal plane."""
    rng = np.random.default_rng(2)
    X = np.array(UTM) + rng.uniform([-50, -50, 0], [50, 50, 30], (200, 3))
    target = np.array(UTM)
    cams = [look_at_camera(rng, target + [s, 0.0, 800.0], target, 2000.0, pp=(500.0, 500.0)) for s in (-300, 0, 400)]
    uv = [project(P, X) for P in cams]
    P1, P2 = projective_cameras(true_fundamental(cams[0], cams[1]), uv[0], uv[1])
    P3 = third_camera(P1, P2, *uv)
    predicted, angle = transfer_to_third((P1, P2, P3), uv[0], uv[1])
    assert np.all(angle < 1e-3)
    np.testing.assert_allclose(predicted, uv[2], atol=1e-4)
    Q13, Q23 = true_fundamental(cams[0], cams[2]), true_fundamental(cams[1], cams[2])
    assert np.all(np.isclose(epipolar_angle(Q13, Q23, uv[0], uv[1]), 0.0, atol=1e-3))
    epi = transfer_epipolar(Q13, Q23, uv[0], uv[1])
    bad = ~np.all(np.isfinite(epi), axis=1) | (np.linalg.norm(epi - uv[2], axis=1) > 1.0)
    assert bad.mean() > 0.5


def test_field_at_interpolates_a_grid_and_joins_on_it():
    step = 2
    v, u = np.mgrid[1:40:step, 1:60:step]
    grid = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    A = np.array([[1.1, 0.2, 5.0], [-0.1, 0.9, -3.0]])
    matched = grid @ A[:, :2].T + A[:, 2]
    hole = np.linalg.norm(grid - [30.0, 20.0], axis=1) < 3.0
    query = np.array([[10.3, 7.7], [30.0, 20.0], [100.0, 5.0], [np.nan, 1.0]])
    out = field_at(grid[~hole], matched[~hole], step, query)
    np.testing.assert_allclose(out[0], query[0] @ A[:, :2].T + A[:, 2], atol=1e-12)
    assert not np.isfinite(out[1:]).any()
    ia, ib = join_on_grid(grid[~hole], grid[::3], step)
    np.testing.assert_array_equal(grid[~hole][ia], grid[::3][ib])
    assert len(ia) == np.count_nonzero(~hole[::3])


def test_gcps_seen_only_in_the_third_image_orient_all_three_cameras(scene_factory):
    sc = scene_factory(n=1500, views=3, seed=5, offset=UTM)
    P1, P2 = projective_cameras(true_fundamental(sc.P[0], sc.P[1]), sc.uv[0], sc.uv[1])
    cams = [P1, P2, third_camera(P1, P2, *sc.uv)]
    gcp = np.random.default_rng(5).choice(len(sc.X), 10, replace=False)
    pair_ids, third_ids = gcp[:4], gcp[4:]  # four GCPs in the left and right images, six in the third only
    ids = np.concatenate([pair_ids, pair_ids, third_ids]).astype(str)
    xyz = sc.X[np.concatenate([pair_ids, pair_ids, third_ids])]
    view = np.repeat([0, 1, 2], [4, 4, 6])
    uv = np.concatenate([sc.uv[0][pair_ids], sc.uv[1][pair_ids], sc.uv[2][third_ids]])
    o = orient_cameras(cams, list(sc.uv), GroundObservations(ids, xyz, view, uv), GcpConfig())
    assert o.gcp_residual_px.max() < 1e-3
    assert len(o.absolute_cameras) == 3 and o.A1 is o.absolute_cameras[0]
    for A, P in zip(o.absolute_cameras, sc.P):
        np.testing.assert_allclose(project(A, sc.X), project(P, sc.X), atol=1e-3)
    pts = world_points_many(o.absolute_cameras, list(sc.uv), xyz)
    assert np.abs(pts.xyz - sc.X).max() < 1e-3  # metres, UTM-sized coordinates
    two = view < 2
    with pytest.raises(NotEnoughMatchesError):  # the pair alone has 4 GCPs
        orient(true_fundamental(sc.P[0], sc.P[1]), sc.uv[0], sc.uv[1],
               GroundObservations(ids[two], xyz[two], view[two], uv[two]), GcpConfig())


def test_points_from_three_rays_are_better_than_from_two(scene_factory):
    sc = scene_factory(n=2000, views=3, noise=0.3, seed=8, offset=UTM)
    pair = [sc.noisy[0], sc.noisy[1], np.full_like(sc.noisy[2], np.nan)]
    err3 = np.linalg.norm(world_points_many(sc.P, list(sc.noisy), sc.X).xyz - sc.X, axis=1)
    err2 = np.linalg.norm(world_points_many(sc.P, pair, sc.X).xyz - sc.X, axis=1)
    assert np.median(err3) < 0.8 * np.median(err2)


def test_triplet_end_to_end(triplet):
    _, out, result, _ = triplet
    for name in ("dem.tif", "dem_count.tif", "dem_error.tif", "dem_filled.tif", "points.ply", "matches.csv",
                 "matches_third.csv", "matches_right_third.csv", "geometry.json", "report.json", "report.html"):
        assert (out / name).is_file(), name
    assert (out / "matches_third.csv").read_text().splitlines()[0] == "u_left,v_left,u_third,v_third,score"
    assert (out / "matches_right_third.csv").read_text().splitlines()[0] == "u_right,v_right,u_third,v_third,score"
    geometry = json.loads((out / "geometry.json").read_text())
    H = np.array(geometry["H"])
    truth = result.pair.truth_cameras
    X = result.points.xyz[result.points.keep][::50]
    for k, name in enumerate(("left", "right", "third")):
        P, A = np.array(geometry[f"P{k + 1}"]), np.array(geometry["absolute_cameras"][name])
        np.testing.assert_allclose(P @ H, A, rtol=1e-9, atol=1e-9 * np.abs(A).max())
        assert np.median(np.linalg.norm(project(A, X) - project(truth[name], X), axis=1)) < 0.5
    assert np.array(geometry["trifocal_tensor"]).shape == (3, 3, 3)
    report = json.loads((out / "report.json").read_text())
    checks = report["counts"]["triple_checks"]
    assert checks["confirmed"] > 0.5 * checks["candidates"]
    assert checks["transfer_median_px"] < 0.3 and checks["rotation_median_px"] < 0.3
    assert report["views"] == ["left", "right", "third"]
    assert {g["image"] for g in report["gcps"]} == {"left", "right", "third"}
    third_only = [g for g in report["gcps"] if g["id"] in THIRD_ONLY]
    assert [g["image"] for g in third_only] == ["third"] * len(THIRD_ONLY)
    assert max(g["residual_px"] for g in report["gcps"]) < 1.5 and not report["residuals"]["blunder_ids"]
    ply = read_ply(out / "points.ply")
    assert set(np.unique(ply["views"])) == {2.0, 3.0}
    assert np.count_nonzero(ply["views"] == 3) == report["counts"]["points_confirmed_triples"]


def test_triplet_beats_its_left_right_pair(triplet):
    folder, out, _, pair_out = triplet
    three, two = score_dem(folder, out), score_dem(folder, pair_out)  # the cells left and right both see
    assert three["completeness_pct"] >= two["completeness_pct"]
    assert three["completeness_pct"] >= 90.0
    # A pair holds its GCPs to its match field (stereo.recon.orientation's
    # SurfaceTies), a triplet does not; on this 256 px scene the pair's NMAD
    # then comes out a little lower (in stereo run on larger synthetic
    # triplets, the triplet's is lower on eight of nine).
    assert three["nmad_m"] <= min(1.15 * two["nmad_m"], 0.5)
    assert abs(three["bias_m"]) < 0.3
    truth = folder / "truth" / "dem.tif"  # every cell some view sees: the third adds ground
    three_all, two_all = score_dem(folder, out, ref=truth), score_dem(folder, pair_out, ref=truth)
    assert three_all["completeness_pct"] >= two_all["completeness_pct"] + 10.0


def test_views_left_right_runs_a_triplet_as_a_pair(triplet):
    _, out, _, pair_out = triplet
    assert not (pair_out / "matches_third.csv").exists()
    geometry = json.loads((pair_out / "geometry.json").read_text())
    assert "P3" not in geometry and set(geometry["absolute_cameras"]) == {"left", "right"}
    report = json.loads((pair_out / "report.json").read_text())
    assert "triple_checks" not in report["counts"]
    assert {g["image"] for g in report["gcps"]} == {"left", "right"}
    # The triplet's left-right matching is the pair's, but for the pair's fill points off the grid (the grid's
    # pixels are 1, 3, 5, ...).
    pair_rows = (pair_out / "matches.csv").read_text().splitlines()
    on_grid = [row for row in pair_rows[1:] if all(float(x) % 2 == 1 for x in row.split(",")[:2])]
    assert report["counts"]["fill_points"] == len(pair_rows) - 1 - len(on_grid) > 0
    assert [pair_rows[0]] + on_grid == (out / "matches.csv").read_text().splitlines()


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("no_third_image", "third"),
        ("one_view", "views"),
    ],
)
def test_bad_three_view_input_is_one_line(tmp_path, triplet, case, expected):
    folder = tmp_path / "pair"
    shutil.copytree(triplet[0], folder)
    views = ["left", "right", "third"]
    if case == "no_third_image":
        (folder / "third.tif").unlink()
        gcps = (folder / "gcps.csv").read_text().splitlines()
        (folder / "gcps.csv").write_text("\n".join(ln for ln in gcps if ",third," not in ln) + "\n")
    else:
        views = ["left"]
    out = tmp_path / "out"
    result = cli("run", folder, "--views", *views, "--out", out)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stereo: error: "), result.stderr
    assert expected in lines[0]
    assert not out.exists()


def plane_scene(scene_factory, seed=4):
    """Three cameras over the plane z = 300 + 0.1 x' - 0.05 y' (x', y' relative to the scene centre), the
    left image's matching grid back-projected onto it, and its dense matches into the other two images."""
    sc = scene_factory(n=10, views=3, seed=seed, offset=UTM)
    centre = np.array(UTM)
    normal = np.array([-0.1, 0.05, 1.0])

    def on_plane(P, uv):
        M, p4 = P[:, :3], P[:, 3]
        c = -np.linalg.solve(M, p4)
        d = np.linalg.solve(M, np.column_stack([uv, np.ones(len(uv))]).T).T
        t = ((centre - c) @ normal) / (d @ normal)
        return c + t[:, None] * d

    corners = project(sc.P[0], centre + np.array([[-40, -40, 0], [40, 40, 0], [-40, 40, 0], [40, -40, 0.0]]))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    v, u = np.mgrid[int(lo[1]) // 2 * 2 + 1:int(hi[1]):2, int(lo[0]) // 2 * 2 + 1:int(hi[0]):2]
    grid = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    X = on_plane(sc.P[0], grid)
    return sc, grid, X, [project(P, X) for P in sc.P[1:]], on_plane


def test_gcp_clicks_of_three_views_move_onto_the_match_fields(scene_factory):
    sc, grid, _, (uv2, uv3), on_plane = plane_scene(scene_factory)
    rng = np.random.default_rng(4)
    gcp = on_plane(sc.P[0], grid[rng.choice(len(grid), 13, replace=False)])
    in_right = np.arange(13) < 10  # ten GCPs clicked in all three images, three in the left and third only
    ids = np.concatenate([np.arange(13), np.arange(10), np.arange(13)]).astype(str)
    view = np.repeat([0, 1, 2], [13, 10, 13])
    xyz = np.concatenate([gcp, gcp[in_right], gcp])
    exact = np.concatenate([project(sc.P[0], gcp), project(sc.P[1], gcp[in_right]), project(sc.P[2], gcp)])
    clicks = exact + rng.normal(0, 0.3, exact.shape)
    fields = [((0, 1), grid, uv2, true_fundamental(sc.P[0], sc.P[1])),
              ((0, 2), grid, uv3, true_fundamental(sc.P[0], sc.P[2]))]
    moved, _ = refine_gcp_observations(ids, view, clicks, fields, 2)

    def height_error(uv):
        tracks = [np.full((13, 2), np.nan) for _ in range(3)]
        for k in range(3):
            tracks[k][ids[view == k].astype(int)] = uv[view == k]
        return np.abs(world_points_many(sc.P, tracks, xyz).xyz[:, 2] - gcp[:, 2])

    before, after = height_error(clicks), height_error(moved)
    assert np.median(after) < 0.5 * np.median(before)
    assert np.median(after[10:]) < 0.5 * np.median(before[10:])  # refined by the left-third pair


def test_dem_two_tiers_takes_the_reliable_points_first():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 100, (20000, 2))
    hole = np.linalg.norm(xy - 50.0, axis=1) < 20.0  # no reliable point there
    reliable = ~hole & (rng.random(len(xy)) < 0.5)
    z = np.where(reliable, 10.0, 13.0)  # the others are off by 3 m
    product = make_dem(np.column_stack([xy, z]), 1.0, DemConfig(fill_max_px=3, median_px=0), sigma=np.zeros(len(xy)),
                       reliable=reliable)
    x, y = product.grid.cell_centres()
    r = np.hypot(x - 50.0, y - 50.0)
    valid = np.isfinite(product.dem)
    inner = (x > 3) & (y > 3) & (x < 97) & (y < 97)
    assert valid[inner].all()
    np.testing.assert_allclose(product.dem[inner & (r > 22)], 10.0, atol=1e-3)
    np.testing.assert_allclose(product.dem[r < 18], 13.0, atol=1e-3)
    assert product.cells_valid == int(valid.sum())
