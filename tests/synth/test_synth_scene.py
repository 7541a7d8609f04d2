"""Whole synthetic pairs: the self-checks of issue 3 on small renders.

Small pairs keep the geometry of the defaults: the relief scales with the
footprint (size x GSD), so 256 px at 4 m is the default 1024 px at 1 m
shrunk, with the same angles, overlap and base-to-height ratio.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereo.cli.main import main
from stereo.errors import ConfigError
from stereo.io.geotiff import GeoGrid, read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.geometry import project
from stereo.synth.cameras import base_to_height
from stereo.synth.radiometry import expose, random_radiometry
from stereo.synth.raycast import RayCaster
from stereo.synth.scene import COLUMN_FRACTIONS, SynthSpec, render_pair, render_radiance, write_synthetic_pair
from stereo.synth.terrain import Heightfield, Terrain
from stereo.synth.texture import make_texture
from stereo.synth.visibility import overlap_fraction

DEFAULTS_SMALL = SynthSpec(size=256, gsd=4.0)


@pytest.fixture(scope="module")
def hills():
    return render_pair(DEFAULTS_SMALL)


@pytest.fixture(scope="module")
def triplet():
    return render_pair(SynthSpec(terrain="urban", size=160, gsd=3.0, views=3, bits=16, seed=4))


@pytest.fixture(scope="module")
def mountain():
    return render_pair(SynthSpec(terrain="mountain", size=160, gsd=4.0, seed=2, off_nadir=40.0, roll_diff=90.0,
                                 scale=1.5))


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


@pytest.mark.parametrize("name", ["hills", "triplet", "mountain"])
def test_gcps_project_where_observed_and_are_first_hits(name, request):
    pair = request.getfixturevalue(name)
    gcps = pair.gcps
    assert len(np.unique(gcps.ids)) == 12
    residuals = []
    for view in pair.spec.view_names:
        rows = gcps.image == view
        assert rows.sum() == 12
        X = gcps.world_xyz[rows]
        uv = project(pair.cameras[view], X)
        residuals.append(gcps.uv[rows] - uv)
        hits = pair.caster.cast_pixels(pair.cameras[view], uv)
        assert np.linalg.norm(hits - X, axis=1).max() < 0.01
    r = np.concatenate(residuals)
    assert 0.2 < np.sqrt(np.mean(r**2)) < 0.4  # 0.3 px noise per coordinate
    assert np.abs(r).max() < 1.5
    # Ground points on the surface, spread over the images.
    X = gcps.world_xyz[gcps.image == "left"]
    np.testing.assert_allclose(X[:, 2], pair.terrain.heightfield.sample(X[:, 0], X[:, 1]), atol=0.005)
    uv = gcps.uv[gcps.image == "left"]
    gaps = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(12) * 1e9
    assert gaps.min() > pair.spec.size / 20


def test_tie_points_are_rough_clicks(hills):
    left, right = hills.tiepoints
    assert len(left) == 5
    np.testing.assert_array_equal(left, np.round(left))
    X = hills.caster.cast_pixels(hills.cameras["left"], left)
    error = np.linalg.norm(right - project(hills.cameras["right"], X), axis=1)
    assert np.all((error >= 2.0 - 1e-9) & (error <= 4.0 + 1e-9))


def test_patches_around_one_ground_point_correlate(hills):
    """Left patch against the right image warped through the tangent plane of
    the ground at each GCP (the views differ in rotation, scale and
    radiometry)."""
    half = 5
    hf = hills.terrain.heightfield
    left = hills.images["left"].astype(np.float32)
    right = hills.images["right"].astype(np.float32)
    scores = []
    for x, y, _ in hills.gcps.world_xyz[hills.gcps.image == "left"]:
        e = 0.5
        gx = (hf.sample(x + e, y) - hf.sample(x - e, y)) / (2 * e)
        gy = (hf.sample(x, y + e) - hf.sample(x, y - e)) / (2 * e)
        plane = np.array([[1.0, 0, 0], [0, 1.0, 0], [gx, gy, hf.sample(x, y) - gx * x - gy * y], [0, 0, 1.0]])
        H = (hills.cameras["right"] @ plane) @ np.linalg.inv(hills.cameras["left"] @ plane)
        u, v = project(hills.cameras["left"], np.array([[x, y, hf.sample(x, y)]]))[0]
        T = np.array([[1.0, 0, u - half], [0, 1.0, v - half], [0, 0, 1.0]])
        corners = np.array([[0, 0, 1], [2 * half, 0, 1], [0, 2 * half, 1], [2 * half, 2 * half, 1.0]]) @ (H @ T).T
        corners = corners[:, :2] / corners[:, 2:]
        if corners.min() < 0 or corners.max() > hills.spec.size - 1 or min(u, v) < half \
                or max(u, v) > hills.spec.size - 1 - half:
            continue
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        a = cv2.warpPerspective(left, T, (2 * half + 1, 2 * half + 1), flags=flags)
        b = cv2.warpPerspective(right, H @ T, (2 * half + 1, 2 * half + 1), flags=flags)
        if a.std() > 8.0:  # well-textured ground
            scores.append(_ncc(a, b))
    assert len(scores) >= 5
    assert np.mean(np.array(scores) > 0.8) >= 0.8
    assert np.median(scores) > 0.9


def test_defaults_overlap_gsd_and_base_to_height(hills):
    size = (hills.spec.size, hills.spec.size)
    L, R = hills.cameras["left"], hills.cameras["right"]
    overlap = overlap_fraction(hills.caster, L, R, size, tolerance=0.02, step=2)
    assert 0.6 <= overlap <= 0.8
    assert hills.scene["measured"]["overlap"]["right"] == pytest.approx(overlap, abs=0.02)
    # GSD at the image centre: the ground (horizontal) area between the hits of the pixel's corners.
    c = (hills.spec.size - 1) / 2
    for view, gsd in (("left", 4.0), ("right", 4.8)):
        corners = np.array([[c - 0.5, c - 0.5], [c + 0.5, c - 0.5], [c - 0.5, c + 0.5]])
        h = hills.caster.cast_pixels(hills.cameras[view], corners)
        a, b = h[1, :2] - h[0, :2], h[2, :2] - h[0, :2]
        assert math.sqrt(abs(a[0] * b[1] - a[1] * b[0])) == pytest.approx(gsd, rel=0.15)
    z_mean = hills.scene["measured"]["mean_elevation_m"]
    assert base_to_height(L, R, z_mean) == pytest.approx(0.5, rel=0.03)
    assert hills.scene["base_to_height"] == 0.5 and hills.scene["gsd_m"] == 4.0


def test_render_is_deterministic_in_the_seed():
    spec = SynthSpec(size=96, gsd=8.0, seed=7)
    a, b = render_pair(spec), render_pair(spec)
    c = render_pair(SynthSpec(size=96, gsd=8.0, seed=8))
    for view in ("left", "right"):
        np.testing.assert_array_equal(a.images[view], b.images[view])
        np.testing.assert_array_equal(a.cameras[view], b.cameras[view])
        assert not np.array_equal(a.images[view], c.images[view])
    np.testing.assert_array_equal(a.gcps.uv, b.gcps.uv)
    np.testing.assert_array_equal(a.truth_dem, b.truth_dem)


def test_third_view_and_16_bit_are_written_per_contract(triplet, tmp_path):
    assert set(triplet.images) == {"left", "right", "third"}
    for image in triplet.images.values():
        assert image.dtype == np.uint16 and image.max() > 4095 and image.min() >= 1
    folder = write_synthetic_pair(triplet, tmp_path / "urban3")
    pair = read_pair(folder)
    assert pair.views == ("left", "right", "third")
    assert pair.left.bits == 16 and pair.third.shape == (160, 160)
    np.testing.assert_array_equal(pair.third.data, triplet.images["third"])
    assert (pair.gcps.image == "third").sum() == 12
    left, third = pair.tiepoints_third
    X = triplet.caster.cast_pixels(triplet.cameras["left"], left)
    error = np.linalg.norm(third - project(triplet.cameras["third"], X), axis=1)
    assert np.all((error > 1.99) & (error < 4.01))
    assert pair.crs_epsg == 32633 and pair.dem_resolution == 3.0
    assert set(pair.truth_cameras) == {"left", "right", "third"}
    scene = json.loads((folder / "truth" / "scene.json").read_text())
    assert scene["terrain"] == "urban" and scene["seed"] == 4 and scene["command"].startswith("stereo synth ")


def test_truth_dem_is_the_heightfield_on_its_grid(hills, tmp_path):
    folder = write_synthetic_pair(hills, tmp_path / "hills")
    dem, grid = read_geotiff(folder / "truth" / "dem.tif")
    assert grid == hills.truth_grid and grid.resolution == 4.0 and dem.dtype == np.float32
    valid = np.isfinite(dem)
    assert 0.1 < valid.mean() < 0.9  # NaN outside every view
    X, Y = grid.cell_centres()
    z = hills.terrain.heightfield.sample(X[valid], Y[valid])
    np.testing.assert_allclose(dem[valid], z, atol=1e-4)
    # Valid cells are those whose column, from the lowest ground up, some image covers.
    z = hills.terrain.heightfield.sample(X, Y).ravel()
    lowest = float(np.nanmin(hills.terrain.heightfield.z))

    def inside(P, height):
        uv = project(P, np.column_stack([X.ravel(), Y.ravel(), height]))
        return np.all((uv >= -0.5) & (uv <= hills.spec.size - 0.5), axis=1)

    column = [inside(P, lowest + f * (z - lowest)) for P in hills.cameras.values() for f in COLUMN_FRACTIONS]
    np.testing.assert_array_equal(valid.ravel(), np.logical_or.reduce(column))
    tops = [inside(P, z) for P in hills.cameras.values()]
    assert not (np.logical_or.reduce(tops) & ~valid.ravel()).any()
    assert np.logical_and.reduce(tops).sum() < 0.9 * valid.sum()  # more than the stereo coverage
    # Every GCP lies on ground the DEM covers.
    xyz = hills.gcps.world_xyz
    col, row = grid.xy_to_colrow(xyz[:, 0], xyz[:, 1])
    assert np.isfinite(dem[np.rint(row).astype(int), np.rint(col).astype(int)]).all()


def test_pixels_that_see_no_terrain_are_zero(hills):
    """The rendered heightfield cut down to its middle, so that some rays miss it."""
    t = hills.terrain
    h, w = t.heightfield.z.shape
    r0, r1, c0, c1 = h // 3, 2 * h // 3, w // 3, 2 * w // 3
    g = t.heightfield.grid
    grid = GeoGrid(g.x_min + c0 * g.resolution, g.y_max - r0 * g.resolution, g.resolution, c1 - c0, r1 - r0, g.epsg)
    crop = Terrain(Heightfield(t.heightfield.z[r0:r1, c0:c1], grid), t.cover[r0:r1, c0:c1],
                   t.patch[r0:r1, c0:c1], t.kind, t.relief)
    caster = RayCaster(crop.heightfield)
    P = hills.cameras["left"]
    radiance = render_radiance(caster, make_texture(np.random.default_rng(0), crop), P, 128)
    image = expose(radiance, random_radiometry(np.random.default_rng(1)), np.random.default_rng(2), 8)
    missed = np.isnan(radiance)
    assert 0.05 < missed.mean() < 0.95
    assert np.all(image[missed] == 0) and np.all(image[~missed] >= 1)


def test_bad_specs_are_config_errors():
    for bad in (dict(terrain="desert"), dict(views=4), dict(bits=12), dict(size=10), dict(off_nadir=80.0),
                dict(scale=2.5), dict(scale=0.4), dict(roll_diff=200.0), dict(base_height=0.01), dict(relief=0.5),
                dict(relief=float("nan")), dict(gcp_noise=-0.1), dict(gcp_noise=6.0), dict(focal=0.5)):
        with pytest.raises(ConfigError):
            SynthSpec(**bad)
    # A relief above half the flying height is refused, naming the way out.
    with pytest.raises(ConfigError, match="--relief: expected at most 206 m.*raise --focal"):
        SynthSpec(size=256, relief=300.0)
    SynthSpec(size=256, relief=300.0, focal=4.0)


def test_later_options_at_their_defaults_leave_the_record_and_command_as_before():
    """The sample pairs stay byte-identical: ``--relief``, ``--gcp-noise`` and
    ``--focal`` at their defaults add nothing to scene.json's spec or the command."""
    old_keys = ["terrain", "seed", "size", "views", "off_nadir", "roll_diff", "scale", "bits", "gsd", "base_height",
                "overlap"]
    assert list(SynthSpec().record()) == old_keys
    assert "--relief" not in SynthSpec().command("x") and "--gcp-noise" not in SynthSpec().command("x")
    spec = SynthSpec(relief=400.0, gcp_noise=1.0, focal=5.0)
    assert spec.record()["relief"] == 400.0 and spec.record()["gcp_noise"] == 1.0
    assert spec.command("x").endswith(" --relief 400 --gcp-noise 1 --focal 5")
    assert SynthSpec(**json.loads(json.dumps(spec.record()))) == spec


def test_relief_sets_the_truth_dems_peak_to_valley():
    """``--relief 400``: the truth DEM spans 400 m from valley to peak over the
    ground both images cover; the rest of the scene follows (GCPs on the surface)."""
    pair = render_pair(SynthSpec(terrain="mountain", size=128, gsd=4.0, relief=400.0, focal=6.0, seed=3,
                                 roll_diff=180.0, gcp_noise=1.0))
    X, Y = pair.truth_grid.cell_centres()
    XYZ = np.column_stack([X.ravel(), Y.ravel(), pair.truth_dem.ravel()])
    both = np.isfinite(XYZ[:, 2])
    for P in pair.cameras.values():
        uv = project(P, np.nan_to_num(XYZ))
        both &= np.all((uv >= -0.5) & (uv <= 127.5), axis=1)
    span = float(np.ptp(XYZ[both, 2]))
    assert span == pytest.approx(400.0, rel=0.02)
    X = pair.gcps.world_xyz
    np.testing.assert_allclose(X[:, 2], pair.terrain.heightfield.sample(X[:, 0], X[:, 1]), atol=0.005)
    r = pair.gcps.uv - np.concatenate([project(pair.cameras[v], X[pair.gcps.image == v]) for v in ("left", "right")])
    assert 0.7 < np.sqrt(np.mean(r**2)) < 1.3  # 1 px of click noise per coordinate
    assert pair.scene["spec"]["relief"] == 400.0 and pair.scene["gcp_noise_px"] == 1.0


def test_cli_end_to_end(tmp_path, capsys):
    out = tmp_path / "tiny"
    assert main(["synth", str(out), "--size", "96", "--gsd", "8", "--seed", "3", "--terrain", "urban"]) == 0
    printed = capsys.readouterr().out
    assert "overlap" in printed and "GSD" in printed
    pair = read_pair(out)
    assert pair.left.shape == (96, 96) and pair.truth_dem is not None
    scene = json.loads((out / "truth" / "scene.json").read_text())
    assert scene["command"] == SynthSpec(terrain="urban", seed=3, size=96, gsd=8.0).command(str(out))
    # The truth as an answer scores perfectly through the command line.
    answer = tmp_path / "answer"
    answer.mkdir()
    (answer / "dem.tif").write_bytes((out / "truth" / "dem.tif").read_bytes())
    assert main(["eval", str(out), str(answer), "--json", str(tmp_path / "score.json")]) == 0
    figures = json.loads((tmp_path / "score.json").read_text())
    assert figures["completeness_pct"] == 100.0 and figures["nmad_m"] == 0.0
    assert figures["q_epipolar_rms_px"] is None


@pytest.mark.parametrize("args, message", [
    (["--views", "4"], "views"),
    (["--size", "abc"], "--size"),
    (["--terrain", "desert"], "terrain"),
    (["--off-nadir", "5"], "--off-nadir"),
    (["--relief", "-3"], "--relief"),
    (["--relief", "high"], "--relief"),
    (["--gcp-noise", "9"], "--gcp-noise"),
])
def test_cli_bad_arguments_exit_2_with_one_line(tmp_path, capsys, args, message):
    assert main(["synth", str(tmp_path / "x"), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("stereo: error:") and message in err
    assert not (tmp_path / "x").exists()


def test_existing_folder_needs_force(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    assert main(["synth", str(tmp_path / "x"), "--size", "64", "--gsd", "10"]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "x"), "--size", "64", "--gsd", "10", "--force"]) == 0
    assert read_pair(tmp_path / "x").left.shape == (64, 64)
    assert main(["synth", str(tmp_path / "x"), "--size", "64", "--gsd", "20", "--force"]) == 0
    assert read_pair(tmp_path / "x").left.shape == (64, 64)


def test_force_replaces_only_a_synthetic_pair_folder(tmp_path, capsys):
    folder = tmp_path / "x"
    assert main(["synth", str(folder), "--size", "64", "--gsd", "20"]) == 0
    (folder / "truth" / "my.txt").write_text("mine")
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "a.tif").write_bytes(b"II*")
    for target, message in ((folder, "x: holds truth/my.txt, which `stereo synth` does not write"),
                            (tmp_path / "y", "y: is not a `stereo synth` pair folder (no readable truth/scene.json)")):
        assert main(["synth", str(target), "--size", "64", "--gsd", "20", "--force"]) == 2
        assert message in capsys.readouterr().err
    assert (folder / "truth" / "my.txt").read_text() == "mine" and (tmp_path / "y" / "a.tif").exists()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_small_steep_scenes_keep_their_tie_points_on_the_images(tmp_path, seed):
    """A tie point's error must not push it off a small image (the pair folder would be refused)."""
    folder = tmp_path / "steep"
    assert main(["synth", str(folder), "--size", "128", "--off-nadir", "55", "--seed", str(seed), "--gsd", "2"]) == 0
    pair = read_pair(folder)
    for uv, image in zip(pair.tiepoints, (pair.left, pair.right)):
        assert image.contains(uv).all()


def test_a_spec_knows_whether_a_folder_holds_its_render(tmp_path):
    """The bench scripts' cache test: the folder's truth/scene.json records the spec."""
    quick = Path(__file__).resolve().parents[2] / "sample_pairs" / "quick"
    recorded = json.loads((quick / "truth" / "scene.json").read_text())["spec"]
    spec = SynthSpec(**recorded)
    assert spec.rendered_in(quick)
    assert not SynthSpec(**{**recorded, "seed": recorded["seed"] + 1}).rendered_in(quick)
    assert not spec.rendered_in(tmp_path)  # no scene.json
    (tmp_path / "truth").mkdir()
    (tmp_path / "truth" / "scene.json").write_text("not json")
    assert not spec.rendered_in(tmp_path)


def test_a_pair_whose_views_see_too_little_common_ground_is_refused(tmp_path):
    """Relief high for the flying height moves the footprints apart from the
    plane the overlap was set on: a corpus draw (hills, 40 degrees off nadir,
    base-to-height 0.6) kept 1 % of the overlap of 0.7 asked. Such a scene
    is refused with the share it has, and nothing is written."""
    out = tmp_path / "apart"
    args = ["synth", "--out", str(out), "--terrain", "hills", "--seed", "104", "--size", "512", "--gsd", "1",
            "--off-nadir", "40", "--roll-diff", "135", "--scale", "1.5", "--base-height", "0.6", "--relief",
            "166.7", "--focal", "3.24"]
    assert main(args) == 2
    assert not out.exists()
    # Less off nadir, the same relief: the views see enough of each other.
    assert main([*args[:-8], "--off-nadir", "35", *args[-6:]]) == 0
    assert min(json.loads((out / "truth" / "scene.json").read_text())["measured"]["overlap"].values()) > 0.5
