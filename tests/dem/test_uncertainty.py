"""The error layer against truth: its terms on known surfaces, the height
sensitivity of a known camera pair, and a whole run's calibration on a
synthetic urban pair (dem_error.tif against |DEM - truth|, sigma in the
point clouds)."""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest
from scipy import stats

from stereo.dem import uncertainty
from stereo.dem.uncertainty import error_layer, error_terms, local_planes
from stereo.eval import resample_to_grid, visible_cells
from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.io.ply import read_ply
from stereo.match.epipolar import parallax_laplacian, precision_along
from stereo.recon.points import world_points
from stereo.run import run_pair
from stereo.synth import SynthSpec, synthesize


def test_local_planes_fit_planes_exactly_and_see_steps():
    rows, cols = np.mgrid[0:40, 0:50].astype(float)
    plane = 100.0 + 0.3 * cols - 0.4 * rows
    residual, slope = local_planes(plane)
    assert np.nanmax(residual) < 1e-6
    np.testing.assert_allclose(slope, 0.5, atol=1e-6)
    step = plane + np.where(cols >= 25, 4.0, 0.0)
    residual, _ = local_planes(step)
    assert residual[:, 23:27].min() > 0.5 and np.nanmax(residual[:, :20]) < 1e-6  # the 5-cell squares over the step
    holes = plane.copy()
    holes[::2, ::2] = np.nan
    residual, slope = local_planes(holes)
    assert np.nanmax(residual) < 1e-6 and np.nanmax(np.abs(slope - 0.5)) < 1e-6


def test_error_layer_of_flat_ground_is_the_precision_and_grows_into_a_hole_beside_a_step():
    raw = np.full((40, 40), 50.0)
    sigma = np.full(raw.shape, 0.2)
    layer = error_layer(raw, sigma, np.ones(raw.shape, bool), orientation=0.5)
    expect = np.hypot(uncertainty.PRECISION_SCALE * 0.2, uncertainty.ORIENTATION_SCALE * 0.5)
    np.testing.assert_allclose(layer, expect, rtol=1e-5)
    # A hole of 8 columns between a 10 m roof and the ground, filled: its sigma
    # grows with the distance to the data, the step's height per cell.
    raw[:, 24:] = 60.0
    raw[:, 16:24] = np.nan
    sigma[:, 16:24] = np.nan
    terms = error_terms(raw, sigma)
    np.testing.assert_allclose(terms["distance"][20, 16:24], [1, 2, 3, 4, 4, 3, 2, 1])
    layer = error_layer(raw, sigma, np.ones(raw.shape, bool))
    inside = layer[20, 16:20]
    assert np.all(np.diff(inside) > 0)
    assert inside[-1] > uncertainty.GROWTH_STEP * 4 * 10.0 * 0.99  # four cells from a 10 m step
    assert layer[20, 5] == pytest.approx(uncertainty.PRECISION_SCALE * 0.2, rel=1e-5)
    assert np.isnan(error_layer(raw, sigma, np.zeros(raw.shape, bool))).all()


def test_precision_grows_with_noise_and_with_the_parallax_curvature():
    score = np.array([0.99, 0.9, 0.99, 0.99], np.float32)
    curvature = np.array([0.2, 0.2, 0.05, 0.2], np.float32)
    lap = np.array([0.0, 0.0, 0.0, 0.2], np.float32)
    p = precision_along(score, curvature, lap, 11)
    assert p[1] > p[0] and p[2] > p[0] and p[3] > p[0]
    # The noise term: (1 - rho) / (n c) under the scale.
    from stereo.match import epipolar
    assert p[0] == pytest.approx(epipolar.PRECISION_SCALE * np.sqrt(0.01 / (121 * 0.2)), rel=1e-3)
    # The Laplacian of a parabola t = a u^2 is 2 a, whatever the reach.
    u = np.arange(60, dtype=np.float32)
    field = np.tile(0.01 * u**2, (30, 1))
    np.testing.assert_allclose(parallax_laplacian(field)[10:20, 10:50], 0.02, rtol=1e-4)


def test_height_sigma_of_a_nadir_pair_is_depth_squared_over_focal_times_base():
    """Two nadir cameras of focal f at height H, a base B apart: a point at
    depth D has disparity f B / D, so one pixel along the line moves it by
    D^2 / (f B) in height."""
    f, B, H = 1000.0, 200.0, 1000.0
    K = np.array([[f, 0, 500.0], [0, -f, 500.0], [0, 0, -1.0]])  # looking down, v southwards
    A1 = K @ np.hstack([np.eye(3), -np.array([[0.0], [0.0], [H]])])
    A2 = K @ np.hstack([np.eye(3), -np.array([[B], [0.0], [H]])])
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-100, 300, 50), rng.uniform(-200, 200, 50), rng.uniform(0, 300, 50)])
    from stereo.geometry import project

    uv1, uv2 = project(A1, X), project(A2, X)
    gcps = X[:10]
    points = world_points(A1, A2, uv1, uv2, gcps, precision=np.full(50, 0.5))
    depth = H - X[:, 2]
    np.testing.assert_allclose(points.height_per_px, depth**2 / (f * B), rtol=1e-3)
    np.testing.assert_allclose(points.sigma, 0.5 * depth**2 / (f * B), rtol=1e-3)
    np.testing.assert_allclose(points.xyz, X, atol=1e-6)


@pytest.fixture(scope="module")
def urban_run(tmp_path_factory):
    """A 384 px synthetic urban pair and its run."""
    root = tmp_path_factory.mktemp("errlayer")
    synthesize(root / "pair", SynthSpec(terrain="urban", size=384, seed=3))
    result = run_pair(root / "pair", root / "out", write_report_html=False)
    return root / "pair", root / "out", result


def test_dem_error_predicts_the_real_error(urban_run):
    """The shares of cells within 1, 2 and 3 predicted sigmas of the truth
    and the rank correlation of sigma with |DEM - truth|, on a pair the
    constants were not fitted on; the bounds leave a margin around what the
    pair gives (scripts/bench_error.py measures the same on larger scenes)."""
    pair_dir, out, _ = urban_run
    dem, grid = read_geotiff(out / "dem.tif")
    sigma, _ = read_geotiff(out / "dem_error.tif")
    pair = read_pair(pair_dir)
    truth, truth_grid = read_geotiff(pair.truth_dem)
    sizes = {view: (img.width, img.height) for view, img in zip(pair.views, pair.images)}
    seen = visible_cells(truth, truth_grid, pair.truth_cameras, sizes)
    scored = (resample_to_grid(seen.astype(np.float32), truth_grid, grid) > 0.999) & np.isfinite(dem)
    error = np.abs(dem - resample_to_grid(truth, truth_grid, grid))[scored]
    s = sigma[scored]
    assert np.all(np.isfinite(s)) and np.all(s > 0) and scored.sum() > 20000
    within = [100.0 * np.mean(error <= k * s) for k in (1, 2, 3)]
    # Conservative on this pair since its GCPs are held to the match field
    # (stereo.recon.orientation.SurfaceTies): its DEM got better than the
    # calibration scenes' did, and the layer's constants are theirs.
    assert 50.0 <= within[0] <= 90.0, within
    assert within[1] >= 85.0 and within[2] >= 93.0, within
    assert stats.spearmanr(s, error).statistic >= 0.2


def test_point_clouds_carry_the_points_sigma(urban_run):
    _, out, result = urban_run
    ply = read_ply(out / "points.ply")
    las = laspy.read(out / "points.laz")
    assert "ray_error" not in ply and "sigma" in ply
    expected = result.points.sigma[result.points.keep].astype(np.float32)
    np.testing.assert_array_equal(ply["sigma"], expected)
    np.testing.assert_array_equal(las["sigma"], expected)
    assert np.all(np.isfinite(expected)) and np.all(expected > 0)
    report = json.loads((out / "report.json").read_text())
    summary = report["error_layer"]
    sigma, _ = read_geotiff(out / "dem_error.tif")
    assert summary["median_sigma_m"] == pytest.approx(float(np.nanmedian(sigma)), abs=1e-4)
    # Measured cells are the grid's and the fill points' (dem_filled.tif 0 and 2), filled ones interpolated (1). The
    # fill points' cells are the hard ground where the grid failed and may be less certain than the interpolated
    # ones; the grid's own cells are the most certain.
    layer, _ = read_geotiff(out / "dem_filled.tif")
    valid = np.isfinite(sigma)
    assert summary["measured_median_sigma_m"] == pytest.approx(float(np.median(sigma[valid & (layer != 1)])), abs=1e-4)
    assert summary["filled_median_sigma_m"] == pytest.approx(float(np.median(sigma[valid & (layer == 1)])), abs=1e-4)
    assert float(np.median(sigma[valid & (layer == 0)])) < summary["filled_median_sigma_m"] < summary["p90_sigma_m"]
