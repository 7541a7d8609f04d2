"""Scoring output DEMs against synthetic truth and reference DSMs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from stereo.cli.main import main
from stereo.errors import InputError, StereoError
from stereo.eval import RESULT_KEYS, resample_to_grid, score_dem, visible_cells
from stereo.geometry.normalize import skew
from stereo.io.geotiff import GeoGrid, read_geotiff, write_geotiff
from stereo.io.pairfolder import read_pair
from stereo.geometry import project
from stereo.geometry.projection import inside_image
from stereo.synth.cameras import camera_centre
from stereo.synth.scene import SynthSpec, render_pair, write_synthetic_pair
from stereo.synth.visibility import visible


def true_q(P_left, P_right) -> np.ndarray:
    """``[e']_x P' P^+`` (``u_right^T Q u_left = 0``) in a frame centred on the
    left camera (UTM offsets would cost digits), unit norm."""
    G = np.eye(4)
    G[:3, 3] = camera_centre(P_left)
    A, B = P_left @ G, P_right @ G
    Q = skew(B[:, 3]) @ B @ np.linalg.pinv(A)  # the left centre is the new origin: e' = P' (0, 0, 0, 1)
    return Q / np.linalg.norm(Q)


@pytest.fixture(scope="module")
def pair_folder(tmp_path_factory):
    pair = render_pair(SynthSpec(size=128, gsd=4.0, seed=11))
    return write_synthetic_pair(pair, tmp_path_factory.mktemp("eval") / "hills")


def answer(tmp_path, dem, grid, Q=None):
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    write_geotiff(out / "dem.tif", dem, grid)
    if Q is not None:
        (out / "geometry.json").write_text(json.dumps({"Q": np.asarray(Q).tolist()}))
    return out


def test_the_truth_scores_perfectly(pair_folder, tmp_path):
    truth, grid = read_geotiff(pair_folder / "truth" / "dem.tif")
    r = score_dem(pair_folder, answer(tmp_path, truth, grid))
    assert set(RESULT_KEYS) <= set(r)
    assert r["completeness_pct"] == 100.0 and r["nmad_m"] == 0.0 and r["rmse_m"] == 0.0
    assert r["bias_m"] == 0.0 and r["within_1m_pct"] == 100.0 and r["mode"] == "truth"
    # Scored: the cells both cameras see, fewer than the valid cells.
    assert 0.3 * np.isfinite(truth).sum() < r["cells_scored"] < np.isfinite(truth).sum()
    assert r["q_epipolar_rms_px"] is None and "geometry.json" in r["q_epipolar_note"]


def test_a_dem_one_metre_high_has_a_bias_of_one_metre(pair_folder, tmp_path):
    truth, grid = read_geotiff(pair_folder / "truth" / "dem.tif")
    r = score_dem(pair_folder, answer(tmp_path, truth.astype(float) + 1.0, grid))
    assert r["bias_m"] == pytest.approx(1.0, abs=1e-4)
    assert r["rmse_m"] == pytest.approx(1.0, abs=1e-4) and r["nmad_m"] < 1e-4
    assert r["within_2m_pct"] == 100.0 and r["completeness_pct"] == 100.0


def test_holes_lower_the_completeness(pair_folder, tmp_path):
    truth, grid = read_geotiff(pair_folder / "truth" / "dem.tif")
    holed = truth.copy()
    holed[: truth.shape[0] // 2] = np.nan
    r = score_dem(pair_folder, answer(tmp_path, holed, grid))
    full = score_dem(pair_folder, answer(tmp_path, truth, grid))["cells_scored"]
    assert r["cells_scored"] == full
    assert r["completeness_pct"] == pytest.approx(100.0 * r["cells_with_value"] / full)
    assert 5.0 < r["completeness_pct"] < 95.0 and r["rmse_m"] == 0.0


def test_cells_restrict_the_scoring_to_the_ground_given(pair_folder, tmp_path):
    """Two metres off on the west half, exact on the east: scored on the
    east cells only, the DEM is exact; the cells must lie on the
    reference's grid."""
    truth, grid = read_geotiff(pair_folder / "truth" / "dem.tif")
    dem = truth.astype(float).copy()
    west = np.zeros(truth.shape, bool)
    west[:, : truth.shape[1] // 2] = True
    dem[west] += 2.0
    out = answer(tmp_path, dem, grid)
    everywhere = score_dem(pair_folder, out)
    east = score_dem(pair_folder, out, cells=~west)
    assert everywhere["bias_m"] > 0.5
    assert east["bias_m"] == pytest.approx(0.0, abs=1e-4) and east["rmse_m"] == pytest.approx(0.0, abs=1e-4)
    assert 0 < east["cells_scored"] < everywhere["cells_scored"]
    with pytest.raises(InputError, match="do not match the reference's grid"):
        score_dem(pair_folder, out, cells=~west[1:])
    with pytest.raises(InputError, match="among the cells given"):
        score_dem(pair_folder, out, cells=np.zeros(truth.shape, bool))


def test_visibility_is_the_ground_both_cameras_see(pair_folder):
    pair = read_pair(pair_folder)
    truth, grid = read_geotiff(pair.truth_dem)
    sizes = {"left": (128, 128), "right": (128, 128)}
    seen = visible_cells(truth, grid, pair.truth_cameras, sizes)
    rows, cols = np.nonzero(seen)
    x, y = grid.colrow_to_xy(cols, rows)
    X = np.column_stack([x, y, truth[rows, cols]])
    for name in ("left", "right"):
        uv = project(pair.truth_cameras[name], X)
        assert uv.min() >= -0.5 and uv.max() <= 127.5
    only_left = visible_cells(truth, grid, pair.truth_cameras, sizes, views=("left",))
    assert seen.sum() < only_left.sum() and not (seen & ~only_left).any()


def test_visibility_knows_the_occluders_outside_the_stereo_coverage():
    """Tall buildings seen obliquely: walls show in a view whose roofs lie
    outside it, and hide ground inside the stereo coverage. The written truth
    keeps them, so the cells scored as seen are those the rendered scene's
    own ray caster sees; the truth cut at the stereo coverage (as it once was
    written) scores a few percent of hidden ground as seen."""
    pair = render_pair(SynthSpec(terrain="urban", size=192, gsd=0.5, off_nadir=35.0, relief=60.0, seed=3))
    sizes = {"left": (192, 192), "right": (192, 192)}
    cameras = {name: pair.cameras[name] for name in sizes}
    X, Y = pair.truth_grid.cell_centres()
    XYZ = np.column_stack([X.ravel(), Y.ravel(), np.nan_to_num(pair.truth_dem).ravel()])
    both = np.logical_and.reduce([inside_image(project(P, XYZ), sizes[name]) for name, P in cameras.items()])
    cut = np.where(both.reshape(X.shape), pair.truth_dem, np.float32(np.nan))

    def hidden_share(truth):
        rows, cols = np.nonzero(visible_cells(truth, pair.truth_grid, cameras, sizes))
        points = np.column_stack([X[rows, cols], Y[rows, cols], pair.truth_dem[rows, cols]])
        seen = np.logical_and.reduce([visible(pair.caster, P, sizes[name], points, 0.25 * pair.truth_grid.resolution)
                                      for name, P in cameras.items()])
        return 1.0 - seen.mean()

    assert hidden_share(pair.truth_dem) < 0.005
    assert hidden_share(cut) > 0.04


def test_resampling_from_another_grid_is_exact_on_a_plane(pair_folder, tmp_path):
    truth, grid = read_geotiff(pair_folder / "truth" / "dem.tif")

    def plane(x, y):
        return 300.0 + 0.03 * (x - grid.x_min) - 0.05 * (grid.y_max - y)

    X, Y = grid.cell_centres()
    ref = np.where(np.isfinite(truth), plane(X, Y), np.nan).astype(np.float32)
    write_geotiff(tmp_path / "ref.tif", ref, grid)
    # The answer on a grid with another origin and cell size, covering the reference.
    other = GeoGrid(grid.x_min - 7.3, grid.y_max + 5.1, 2.7, int(grid.width * 4 / 2.7) + 8,
                    int(grid.height * 4 / 2.7) + 8, grid.epsg)
    Xo, Yo = other.cell_centres()
    out = answer(tmp_path, plane(Xo, Yo), other)
    r = score_dem(pair_folder, out, ref=tmp_path / "ref.tif")
    assert r["mode"] == "reference" and r["cells_scored"] == int(np.isfinite(ref).sum())
    assert r["completeness_pct"] == 100.0
    assert r["rmse_m"] < 1e-3  # float32 storage of 300 m elevations
    # A smooth surface (the truth itself) resampled to the other grid and back scores near zero.
    back = resample_to_grid(truth, grid, other)
    r = score_dem(pair_folder, answer(tmp_path, back, other))
    assert r["nmad_m"] < 0.05 and r["completeness_pct"] > 95.0


def test_resampling_keeps_exact_nodes_beside_holes():
    grid = GeoGrid(1000.0, 2000.0, 1.0, 4, 3)
    a = np.arange(12.0).reshape(3, 4)
    a[0, 0] = np.nan
    np.testing.assert_array_equal(resample_to_grid(a, grid, grid), a)
    half = GeoGrid(1000.5, 2000.0, 1.0, 4, 3)  # shifted by half a cell east
    b = resample_to_grid(a, grid, half)
    np.testing.assert_allclose(b[1, :3], 0.5 * (a[1, :3] + a[1, 1:]))
    assert np.isnan(b[0, 0]) and np.isnan(b[:, 3]).all()  # beside a hole, and past the last centre


def test_epipolar_figure_of_q(pair_folder, tmp_path):
    truth, grid = read_geotiff(pair_folder / "truth" / "dem.tif")
    cams = read_pair(pair_folder).truth_cameras
    Q = true_q(cams["left"], cams["right"])
    r = score_dem(pair_folder, answer(tmp_path, truth, grid, Q))
    assert r["q_epipolar_rms_px"] < 1e-3
    Qbad = Q + 1e-3 * np.random.default_rng(0).normal(size=(3, 3)) * np.abs(Q).max()
    r_bad = score_dem(pair_folder, answer(tmp_path, truth, grid, Qbad))
    assert r_bad["q_epipolar_rms_px"] > 100 * max(r["q_epipolar_rms_px"], 1e-6)


def test_reference_dsm_of_a_pair_without_truth_dem(pair_folder, tmp_path):
    copy = tmp_path / "real"
    shutil.copytree(pair_folder, copy)
    (copy / "truth" / "dem.tif").rename(copy / "truth" / "ref_dsm.tif")
    ref, grid = read_geotiff(copy / "truth" / "ref_dsm.tif")
    r = score_dem(copy, answer(tmp_path, ref, grid))
    assert r["mode"] == "reference" and r["reference"].endswith("ref_dsm.tif")
    assert r["cells_scored"] == int(np.isfinite(ref).sum()) and r["nmad_m"] == 0.0
    (copy / "truth" / "ref_dsm.tif").unlink()
    with pytest.raises(InputError, match="nothing to score against"):
        score_dem(copy, tmp_path / "out")


def test_crs_mismatch_is_refused(pair_folder, tmp_path):
    truth, grid = read_geotiff(pair_folder / "truth" / "dem.tif")
    other = GeoGrid(grid.x_min, grid.y_max, grid.resolution, grid.width, grid.height, 32634)
    with pytest.raises(InputError, match="CRS"):
        score_dem(pair_folder, answer(tmp_path, truth, other))


def test_missing_inputs_are_one_line_errors(pair_folder, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(StereoError, match="dem.tif"):
        score_dem(pair_folder, empty)
    with pytest.raises(StereoError, match="not found"):
        score_dem(tmp_path / "no_pair", empty)
    for args in ([str(pair_folder), str(empty)], [str(tmp_path / "no_pair"), str(empty)],
                 [str(pair_folder), str(tmp_path / "no_out")]):
        assert main(["eval", *args]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("stereo: error:")


def test_cli_prints_a_table_and_writes_json(pair_folder, tmp_path, capsys):
    truth, grid = read_geotiff(pair_folder / "truth" / "dem.tif")
    out = answer(tmp_path, truth.astype(float) - 2.0, grid)
    assert main(["eval", str(pair_folder), str(out), "--json", str(tmp_path / "s.json")]) == 0
    table = capsys.readouterr().out
    assert "completeness" in table and "-2.000 m" in table and "unavailable" in table
    figures = json.loads((tmp_path / "s.json").read_text())
    assert list(figures) == list(RESULT_KEYS)
    assert figures["bias_m"] == pytest.approx(-2.0, abs=1e-4) and figures["q_epipolar_rms_px"] is None


def test_real_pair_against_its_reference_dsm(shared_data, tmp_path):
    folder = shared_data / "pleiades_pair"
    ref, grid = read_geotiff(folder / "truth" / "ref_dsm.tif")
    cams = read_pair(folder).truth_cameras
    out = answer(tmp_path, ref, grid, true_q(cams["left"], cams["right"]))
    r = score_dem(folder, out)
    assert r["mode"] == "reference" and r["completeness_pct"] == 100.0 and r["nmad_m"] == 0.0
    assert r["cells_scored"] == int(np.isfinite(ref).sum())
    assert r["q_epipolar_rms_px"] < 1e-2  # the fitted cameras define Q exactly
