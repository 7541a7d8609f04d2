"""The matcher against exact truth: synthetic warped pairs and Middlebury's motorcycle."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data

from stereo import InputError, NotEnoughMatchesError, StereoError
from stereo.config import Config, MatchingConfig, load_config
from stereo.geometry.fundamental import epipoles
from stereo.geometry.residuals import epipolar_distance
from stereo.match.dense import _least_squares_where_bending, _second_pass, fill_points
from stereo.match.epipolar import REJECT_LR, REJECT_OUTSIDE, REJECT_SCORE, grid_points, match_fields, warp_to_first
from stereo.match.interest import interest_points
from stereo.match.pipeline import match_pair
from stereo.match.pyramid import (
    build_pyramid,
    mask_pyramid,
    normalize_radiometry,
    pyramid_depth,
)

from .synthetic import make_pair, texture

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_pyramid_halves_and_keeps_pixel_centres():
    assert pyramid_depth((1024, 1024), 64) == 5
    assert pyramid_depth((256, 300), 64) == 3
    image = np.zeros((128, 128), np.float32)
    image[64, 40] = 1.0
    pyr = build_pyramid(image, 3)
    assert [p.shape for p in pyr] == [(128, 128), (64, 64), (32, 32)]
    # level-0 pixel (u, v) is at (u, v) / 2**l: the blob's centre of mass moves accordingly
    for level, img in enumerate(pyr):
        v, u = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
        centre = np.array([(u * img).sum(), (v * img).sum()]) / img.sum()
        np.testing.assert_allclose(centre, np.array([40, 64]) / 2**level, atol=1e-6)
    masks = mask_pyramid(np.pad(np.ones((100, 100), bool), 14), 3)
    assert not masks[2][:3].any() and masks[2][16, 16]


def test_radiometric_normalisation_makes_16_bit_like_8_bit():
    rng = np.random.default_rng(0)
    img8 = rng.uniform(0, 255, (64, 64))
    img16 = img8 * 257 * 0.25 + 1000
    np.testing.assert_allclose(normalize_radiometry(img8), normalize_radiometry(img16), atol=1e-5)


def test_interest_points_are_spread_and_capped_per_cell():
    image = normalize_radiometry(data.camera().astype(np.float32))
    pts = interest_points(image, cell=64, per_cell=3, border=8)
    cells = (pts[:, 1] // 64).astype(int) * 100 + (pts[:, 0] // 64).astype(int)
    _, counts = np.unique(cells, return_counts=True)
    assert counts.max() <= 3
    assert len(counts) >= 40  # most of the 64 cells have points
    assert pts.min() >= 8 and pts.max() <= 512 - 9
    assert len(interest_points(np.zeros((64, 64), np.float32), 16, 4)) == 0


@pytest.mark.parametrize(
    ("rotation", "scale", "bits"),
    [(0.0, 1.0, 8), (90.0, 1.5, 8), (40.0, 1.2, 16), (-65.0, 0.7, 8)],
)
def test_matches_are_dense_and_accurate(rotation, scale, bits):
    pair = make_pair(256, rotation, scale, perspective=0.3, bits=bits, seed=1)
    result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    err = pair.true_match_error(result.uv1, result.uv2)
    assert result.counts["accepted"] >= 0.85 * result.counts["grid_points"]
    assert np.median(err) < 0.15
    assert np.mean(err > 2.0) < 0.005
    # Q against the true correspondences, and M_I compatible with it
    x = np.column_stack([np.arange(20, 230, 10.0), np.linspace(30, 220, 21)])
    d = cv2.remap(pair.disparity, x[:, 0].astype(np.float32)[None], x[:, 1].astype(np.float32)[None],
                  cv2.INTER_LINEAR)[0]
    uv1 = np.column_stack([x[:, 0] + d, x[:, 1]])
    uv2 = cv2.perspectiveTransform(x[None], pair.H)[0]
    assert np.sqrt(np.mean(epipolar_distance(result.Q, uv1, uv2) ** 2)) < 0.2
    skew = result.M_I.T @ result.Q
    assert np.abs(skew + skew.T).max() < 1e-9 * np.abs(skew).max()


def test_rejected_points_say_why():
    pair = make_pair(256, 30.0, 1.0, seed=2)
    result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    assert len(result.rejected_uv1) == len(result.rejected_reason)
    assert sum(result.counts["rejected"].values()) == len(result.rejected_uv1)
    assert result.counts["accepted"] + len(result.rejected_uv1) == result.counts["grid_points"]
    assert set(result.rejected_reason) <= {"outside_second_image", "no_texture", "low_score", "left_right_failure"}
    assert result.interest_accepted.mean() > 0.8


def test_survives_a_tie_point_200_px_wrong():
    pair = make_pair(256, 20.0, 1.1, seed=3)
    tie2 = pair.tie2.copy()
    tie2[1] -= [200.0, 0.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = match_pair(pair.image1, pair.image2, pair.tie1, tie2)
    err = pair.true_match_error(result.uv1, result.uv2)
    assert np.median(err) < 0.15
    assert result.counts["accepted"] >= 0.85 * result.counts["grid_points"]
    assert any("tie point 2" in w for w in result.warnings)


@pytest.mark.parametrize(
    ("config", "least_density", "most_bad", "most_bad_first"),
    [
        # measured 85.8 % dense, 6.0 % of the grid's errors > 2 px; without the retries' matches 4.5 % (78.5 %
        # dense before the retries): a fifth of those are wrong, on this indoor scene's occlusions, and so
        # are many of the fill points beside its failed grid points (matching.fill_points_px)
        (None, 0.81, 0.062, 0.05),
        # a 9 px window, a wider search and no retries: 79.3 %, 4.0 %
        ("close_range.yaml", 0.77, 0.045, 0.045),
    ],
)
def test_motorcycle_density_and_errors(config, least_density, most_bad, most_bad_first):
    """Middlebury's motorcycle (rectified): disparity errors against its ground truth, at half size."""
    left, right, disp = data.stereo_motorcycle()
    g1 = cv2.resize(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    g2 = cv2.resize(cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    d = cv2.resize(np.where(np.isfinite(disp), disp, 0).astype(np.float32), None, fx=0.5, fy=0.5,
                   interpolation=cv2.INTER_NEAREST) / 2
    rng = np.random.default_rng(0)
    tie1 = np.array([[75, 50], [300, 60], [100, 200], [310, 210], [190, 125]], float)
    tie2 = tie1 - np.column_stack([d[tie1[:, 1].astype(int), tie1[:, 0].astype(int)], np.zeros(5)])
    tie2 += rng.normal(0, 1.5, tie2.shape)
    settings = load_config(None if config is None else CONFIGS / config)
    result = match_pair(g1.astype(np.float32), g2.astype(np.float32), tie1, tie2, settings)
    rows, cols = result.uv1[:, 1].astype(int), result.uv1[:, 0].astype(int)
    truth = d[rows, cols]
    known = truth > 0
    grid = result.measured[known]
    err = np.abs(result.uv1[:, 0] - result.uv2[:, 0] - truth)[known]
    density = result.counts["accepted"] / result.counts["grid_points"]
    assert density > least_density
    assert np.mean(err[grid] > 2) < most_bad
    assert np.mean(err[grid & ~result.retried[known]] > 2) < most_bad_first
    assert (config is None) == bool(result.fill.any())  # close_range.yaml takes none
    assert np.median(np.abs(result.uv1[:, 1] - result.uv2[:, 1])) < 0.2


def test_the_dense_search_radius_leaves_the_sparse_stage_alone():
    """A wider ``matching.search_radius`` widens the epipolar search only:
    the unconstrained 2-D search keeps its own radii (a 33 x 33 px search at
    the coarsest level made Q fail on ``urban``)."""
    pair = make_pair(256, 30.0, 1.0, seed=2)
    base = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    wide = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2, Config().replace({"matching.search_radius": 8}))
    for key in ("unconstrained_matches", "q_inliers_sparse"):
        assert wide.counts[key] == base.counts[key]
    assert wide.counts["accepted"] > 0.97 * base.counts["accepted"]


def test_the_sparse_stage_measures_its_matches_at_full_resolution(monkeypatch):
    """The unconstrained matches the first ``Q`` comes from are measured on
    level 0. Stopped at level 1 they err by 0.17 px (median) here instead of
    0.07 px; on ``urban`` (under 300 of them) that ``Q`` bent the dense
    search enough to cost 0.09 m of height NMAD."""
    import stereo.match.sparse as stage

    sparse = []
    real = stage.hierarchical_match

    def spy(*args, **kwargs):
        result = real(*args, **kwargs)
        sparse.append(result[0])
        return result

    monkeypatch.setattr(stage, "hierarchical_match", spy)
    pair = make_pair(256, 30.0, 1.0, seed=2)
    match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    err = pair.true_match_error(sparse[0].uv1, sparse[0].uv2)
    assert len(err) > 200
    assert np.median(err) < 0.1


def test_both_searches_measure_each_match(monkeypatch):
    """The accepted parallaxes are the mean of the search from each image
    (``both_ways``, in the search and in its second pass): here they err
    less than the first image's searches alone."""
    import stereo.match.dense as dense
    import stereo.match.epipolar as epipolar

    pair = make_pair(256, 30.0, 1.0, perspective=0.3, seed=2)

    def errors():
        result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
        return pair.true_match_error(result.uv1, result.uv2)

    both = errors()
    monkeypatch.setattr(epipolar, "both_ways", lambda t, s_back, consistent: t)
    monkeypatch.setattr(dense, "both_ways", lambda t, s_back, consistent: t)
    forward = errors()
    assert np.median(both) < 0.05
    assert np.median(both) < 0.9 * np.median(forward)


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        ("three_ties", NotEnoughMatchesError, "at least 4 are needed"),
        ("tie_outside", InputError, "tie point 3: (900.0, 80.0) is outside the first image"),
        ("collinear", StereoError, "collinear"),
        ("blank", InputError, "second image: the image is blank"),
        ("no_overlap", NotEnoughMatchesError, "may not overlap"),
    ],
)
def test_bad_input_gets_a_clear_error(change, error, message):
    pair = make_pair(128, 0.0, 1.0, seed=4)
    img1, img2, tie1, tie2 = pair.image1, pair.image2, pair.tie1.copy(), pair.tie2.copy()
    if change == "three_ties":
        tie1, tie2 = tie1[:3], tie2[:3]
    elif change == "tie_outside":
        tie1[2] = [900.0, 80.0]
    elif change == "collinear":
        tie1 = np.column_stack([np.linspace(10, 100, 5), np.linspace(10, 100, 5)])
        tie2 = tie1 * 1.1
    elif change == "blank":
        img2 = np.full_like(img2, 100.0)
    elif change == "no_overlap":
        # another scene altogether: nothing correlates under the tie points' M_I
        img2 = cv2.resize(data.moon(), img2.shape[::-1]).astype(np.float32) + 1.0
    with pytest.raises(error, match=_escape(message)):
        match_pair(img1, img2, tie1, tie2)


def _escape(text: str) -> str:
    import re

    return re.escape(text)


def test_quick_sample_pair_against_its_truth_cameras_and_dem():
    from pathlib import Path

    from stereo.io.geotiff import read_geotiff
    from stereo.io.pairfolder import read_pair
    from stereo.synth.raycast import RayCaster
    from stereo.synth.terrain import Heightfield

    folder = Path(__file__).resolve().parents[2] / "sample_pairs" / "quick"
    pair = read_pair(folder)
    result = match_pair(pair.left.data, pair.right.data, *pair.tiepoints)
    P1, P2 = pair.truth_cameras["left"], pair.truth_cameras["right"]
    X = RayCaster(Heightfield(*read_geotiff(folder / "truth" / "dem.tif"))).cast_pixels(P1, result.uv1)
    seen = np.isfinite(X[:, 0])
    x = X[seen] @ P2[:, :3].T + P2[:, 3]
    err = np.linalg.norm(result.uv2[seen] - x[:, :2] / x[:, 2:], axis=1)
    assert seen.mean() > 0.95
    assert np.median(err) < 0.15
    assert np.mean(err > 2.0) < 0.01
    assert result.counts["accepted"] > 0.6 * result.counts["grid_points"]  # 72 % of the left image overlaps


def _pair_on_true_lines(n_smooth: int, n_step: int, lean_px: float, seed: int = 3):
    """Matches of two known cameras: ``n_smooth`` exact to 0.02 px, then
    ``n_step`` moved ``lean_px`` across their true epipolar lines, all one
    way (as offsets measured next to parallax steps lean); the true Q."""
    from stereo.geometry import fundamental_from_cameras

    rng = np.random.default_rng(seed)
    K = np.array([[800.0, 0, 256], [0, 800.0, 256], [0, 0, 1]])
    a = np.deg2rad(8.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K @ np.hstack([R, [[-120.0], [5.0], [10.0]]])
    n = n_smooth + n_step
    X = np.column_stack([rng.uniform(-300, 300, n), rng.uniform(-300, 300, n), rng.uniform(900, 1100, n), np.ones(n)])
    x1, x2 = X @ P1.T, X @ P2.T
    uv1, uv2 = x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:]
    F = fundamental_from_cameras(P1, P2)
    line = np.column_stack([uv1, np.ones(n)]) @ F.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    uv2 = uv2 + rng.normal(0.0, 0.02, (n, 2))
    uv2[n_smooth:] += lean_px * normal[n_smooth:]
    near_step = np.arange(n) >= n_smooth
    return uv1, uv2, near_step, F, (x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:])


def test_q_is_refitted_from_the_matches_away_from_steps():
    from stereo.match.across import MIN_SMOOTH_MATCHES, robust_q

    uv1, uv2, near_step, _, (true1, true2) = _pair_on_true_lines(1000, 4000, 0.3)
    config = Config()
    Q, inliers = robust_q(uv1, uv2, near_step, config)
    Q_all, inliers_all = robust_q(uv1, uv2, np.zeros(len(uv1), bool), config)
    assert inliers.all() and inliers_all.all()  # every match is within the 1 px threshold
    # Exact correspondences lie on Q's lines to the noise, and not on those of
    # the fit that takes in the leaning matches.
    assert np.sqrt(np.mean(epipolar_distance(Q, true1, true2) ** 2)) < 0.01
    assert np.sqrt(np.mean(epipolar_distance(Q_all, true1, true2) ** 2)) > 0.1
    # Too few matches away from steps: all the inliers, as before.
    few = near_step.copy()
    few[MIN_SMOOTH_MATCHES - 1:] = True
    Q_few, _ = robust_q(uv1, uv2, few, config)
    assert np.allclose(Q_few / np.linalg.norm(Q_few), Q_all / np.linalg.norm(Q_all), atol=1e-9) or \
        np.allclose(Q_few / np.linalg.norm(Q_few), -Q_all / np.linalg.norm(Q_all), atol=1e-9)


def test_matches_near_steps_leave_q_alone():
    """Q from the matches with those near steps (or found by retries) among them is Q from the others alone: RANSAC
    samples only the matches its fit may use. A tenth of the others lie about 1 px from their lines, at the inlier
    threshold, so that a different sample would move which of them the fit takes in."""
    from stereo.match.across import robust_q

    uv1, uv2, near_step, F, _ = _pair_on_true_lines(6000, 3000, 2.0, seed=5)
    line = np.column_stack([uv1, np.ones(len(uv1))]) @ F.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    rng = np.random.default_rng(6)
    edge = np.flatnonzero(~near_step)[::10]
    uv2[edge] += rng.uniform(0.9, 1.1, (len(edge), 1)) * rng.choice([-1.0, 1.0], (len(edge), 1)) * normal[edge]
    config = Config()
    Q_with, _ = robust_q(uv1, uv2, near_step, config)
    Q_without, _ = robust_q(uv1[~near_step], uv2[~near_step], np.zeros(int((~near_step).sum()), bool), config)
    assert np.array_equal(Q_with, Q_without)


def test_the_two_searches_give_the_same_matches_in_two_threads_as_in_one(monkeypatch):
    import stereo.match.epipolar as epipolar

    pair = make_pair(192, 30.0, 1.2, perspective=0.3, seed=4)
    monkeypatch.setattr(epipolar, "CONCURRENT_MAX_PIXELS", 0)  # one thread
    alone = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    monkeypatch.setattr(epipolar, "CONCURRENT_MAX_PIXELS", 2**30)
    together = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    assert len(alone.uv1) > 1000
    assert np.array_equal(alone.uv1, together.uv1) and np.array_equal(alone.uv2, together.uv2)
    assert np.array_equal(alone.Q, together.Q)


def test_matches_reach_the_second_images_edge():
    """The second image is the first shifted 24 px: the finest level's
    windows may reach past its edge (stereo.match.epipolar.SEARCH_CORE), so
    matches come within 3 px of it, not half a window (5 px), and are as
    right as the others."""
    tex = texture(320, 7)
    img1 = np.round(tex[20:276, 0:256] * 200 + 20).astype(np.float32)
    img2 = np.round(tex[20:276, 24:280] * 200 + 20).astype(np.float32)
    tie1 = np.array([[60.0, 40], [220, 50], [70, 210], [230, 220], [150, 128]])
    result = match_pair(img1, img2, tie1, tie1 - [24, 0])
    err = np.hypot(result.uv2[:, 0] - (result.uv1[:, 0] - 24), result.uv2[:, 1] - result.uv1[:, 1])
    edge = result.uv2[:, 0] < 4.5  # closer than half a window (5 px) to the edge
    assert edge.sum() > 100 and result.uv2[:, 0].min() < 3.5
    assert err[edge].max() < 0.3 and np.median(err) < 0.02


def test_seal_cuts_closes_only_the_sides_that_cut_the_image():
    from stereo.match.dense import seal_cuts

    mask = np.ones((20, 30), bool)
    whole = seal_cuts(mask, (0, 0, 30, 20), (20, 30), 5)  # the whole image: nothing is a cut
    assert whole.all() and mask.all()
    # Left and bottom cut; the top and the right on the image's edges.
    inner = seal_cuts(np.ones((20, 50), bool), (10, 0, 60, 20), (50, 60), 5)
    assert not inner[:, :5].any() and not inner[15:, :].any() and inner[:15, 5:].all()


def _errors_without_and_with(max_disp: float, key: str, value: float, others: dict | None = None
                             ) -> tuple[np.ndarray, np.ndarray]:
    """The true errors of the grid's matches of one pair whose parallax has
    a bump of ``max_disp`` px, with the config ``key`` 0 and with it
    ``value`` (``others``: keys set in both runs); the fill points, whose
    number the stages change, apart."""
    pair = make_pair(256, 30.0, 1.2, perspective=0.3, seed=1, max_disp=max_disp)
    errors = []
    for v in (0.0, value):
        result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2,
                            Config().replace({key: v, **(others or {})}))
        grid = ~result.fill
        errors.append(pair.true_match_error(result.uv1[grid], result.uv2[grid]))
    return errors[0], errors[1]


def _least_squares_errors(max_disp: float) -> tuple[np.ndarray, np.ndarray]:
    """Without the least-squares stage and with it (``matching.lsq_sigma`` 2)."""
    return _errors_without_and_with(max_disp, "matching.lsq_sigma", 2.0)


def test_the_least_squares_stage_sharpens_the_matches_where_the_field_bends():
    """Where the parallax bends within the windows (a bump of 40 px over the
    256 px pair, after the second pass), the matches the least-squares stage
    moves err less than before it; where the field hardly bends (6 px), it
    leaves nearly all the matches as they were."""
    before, after = _least_squares_errors(40.0)
    assert len(before) == len(after)
    moved = np.abs(after - before) >= 1e-3
    assert moved.mean() > 0.1
    assert np.median(after[moved]) < 0.96 * np.median(before[moved])
    assert np.median(after) <= np.median(before)
    assert np.mean(after > 2.0) <= np.mean(before > 2.0)
    before, after = _least_squares_errors(6.0)
    assert np.mean(np.abs(after - before) < 1e-3) > 0.98


def test_the_least_squares_stage_leaves_two_plane_matches_alone():
    """The matches the slanted stage measured on two planes keep their
    parallax; elsewhere on a bending pair the accepted pixels move."""
    pair = make_pair(128, 0.0, 1.0, seed=3, max_disp=20.0)
    result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    ones1, ones2 = np.ones(pair.image1.shape, bool), np.ones(pair.image2.shape, bool)
    image1, image2 = normalize_radiometry(pair.image1, ones1), normalize_radiometry(pair.image2, ones2)
    matching = MatchingConfig(lsq_sigma=2.0)
    t0 = np.zeros((image1.shape[0] // 2, image1.shape[1] // 2), np.float32)
    fields = match_fields(build_pyramid(image1, 2), mask_pyramid(ones1, 2), build_pyramid(image2, 2),
                          mask_pyramid(ones2, 2), result.M_I, epipoles(result.Q)[0], t0, matching, 12)
    two_planes = np.zeros(image1.shape, bool)
    two_planes[:, :64] = True
    moved = _least_squares_where_bending(fields, image1, ones1, image2, ones2, result.M_I, two_planes,
                                         matching).parallax
    np.testing.assert_array_equal(moved[:, :64], fields.parallax[:, :64])
    accepted = fields.reason[:, 64:] == 0
    assert np.mean(moved[:, 64:][accepted] != fields.parallax[:, 64:][accepted]) > 0.3


def _shaped_errors(max_disp: float) -> tuple[np.ndarray, np.ndarray]:
    """With square windows and with windows along the field
    (``matching.window_shape_sigma`` 1), both without the second pass
    (which takes the field's shape too)."""
    return _errors_without_and_with(max_disp, "matching.window_shape_sigma", 1.0, {"matching.second_pass_sigma": 0.0})


def test_windows_along_the_field_where_it_bends_and_square_ones_elsewhere():
    """Where the parallax bends within the windows (a bump of 40 px over the
    256 px pair), windows along the field lower the matches' median error;
    where it hardly bends (6 px), the square windows' matches are kept (to
    the Q refitted from them, which moves them by less than 0.001 px)."""
    square, shaped = _shaped_errors(40.0)
    assert len(shaped) == len(square)
    assert np.median(shaped) < 0.93 * np.median(square)
    square, shaped = _shaped_errors(6.0)
    assert np.mean(np.abs(shaped - square) < 1e-3) > 0.95


def test_fill_points_are_the_accepted_pixels_around_failed_grid_points():
    reason = np.zeros((12, 12), np.uint8)
    rows, cols = grid_points(reason.shape, 2)
    reason[5, 5] = REJECT_SCORE  # a grid point that failed
    reason[1, 11] = REJECT_OUTSIDE  # one outside the second image: no fill around it
    reason[6, 4] = REJECT_LR  # an off-grid pixel that failed too
    fill_r, fill_c = fill_points(reason, rows, cols, 2)
    expected = {(r, c) for r in range(3, 8) for c in range(3, 8) if (r % 2, c % 2) != (1, 1) and (r, c) != (6, 4)}
    assert set(zip(fill_r.tolist(), fill_c.tolist())) == expected
    assert len(fill_points(reason, rows, cols, 0)[0]) == 0


def test_fill_points_match_and_move_no_geometry():
    pair = make_pair(256, 30.0, 1.0, seed=2)
    grid_only = Config(matching=MatchingConfig(fill_points_px=0))
    without = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2, grid_only)
    result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    fill = result.fill
    assert fill.sum() == result.counts["fill_points"] > 0
    # the grid's matches, Q and M_I are those of a run without them
    np.testing.assert_array_equal(result.uv1[~fill], without.uv1)
    np.testing.assert_array_equal(result.uv2[~fill], without.uv2)
    np.testing.assert_array_equal(result.Q, without.Q)
    np.testing.assert_array_equal(result.M_I, without.M_I)
    assert {k: result.counts[k] for k in ("grid_points", "accepted", "rejected")} == \
        {k: without.counts[k] for k in ("grid_points", "accepted", "rejected")}
    # off the grid, beside grid points that failed, and right
    off_grid = np.any((result.uv1[fill] - 1) % 2 != 0, axis=1)
    assert off_grid.all()
    failed = without.rejected_uv1[without.rejected_reason != "outside_second_image"]
    reach = np.abs(result.uv1[fill][:, None, :] - failed[None, :, :]).max(axis=2).min(axis=1)
    assert reach.max() <= MatchingConfig().fill_points_px
    err = pair.true_match_error(result.uv1[fill], result.uv2[fill])
    assert np.median(err) < 0.2
    assert np.mean(err > 2.0) < 0.01


def _second_pass_errors(max_disp: float) -> tuple[np.ndarray, np.ndarray]:
    """Without the finest level's second pass and with it (``matching.second_pass_sigma`` 1.5)."""
    return _errors_without_and_with(max_disp, "matching.second_pass_sigma", 1.5)


def test_the_second_pass_sharpens_the_matches_where_the_field_bends():
    """Where the parallax bends within the windows (a bump of 40 px over the
    256 px pair), the matches the second pass takes, with windows along the
    finest level's own field, err much less than before it, and the pair's
    median error drops; where the field hardly bends (6 px), it leaves the
    matches as they were."""
    first, second = _second_pass_errors(40.0)
    assert len(first) == len(second)
    moved = np.abs(second - first) >= 1e-3
    assert moved.mean() > 0.1
    assert np.median(second[moved]) < 0.8 * np.median(first[moved])
    assert np.median(second) < 0.97 * np.median(first)
    assert np.mean(second > 2.0) <= np.mean(first > 2.0)
    first, second = _second_pass_errors(6.0)
    assert np.mean(np.abs(second - first) < 1e-3) > 0.98


def test_the_second_pass_leaves_the_step_zone_alone():
    """Across a parallax step the smoothed field is no surface: the pixels of
    the step zone keep their parallax, the others move."""
    pair = make_pair(128, 0.0, 1.0, seed=3, max_disp=20.0)
    result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2,
                        Config().replace({"matching.second_pass_sigma": 0.0}))
    ones1, ones2 = np.ones(pair.image1.shape, bool), np.ones(pair.image2.shape, bool)
    image1, image2 = normalize_radiometry(pair.image1, ones1), normalize_radiometry(pair.image2, ones2)
    matching = MatchingConfig()
    t0 = np.zeros((image1.shape[0] // 2, image1.shape[1] // 2), np.float32)
    fields = match_fields(build_pyramid(image1, 2), mask_pyramid(ones1, 2), build_pyramid(image2, 2),
                          mask_pyramid(ones2, 2), result.M_I, epipoles(result.Q)[0], t0, matching, 12)
    warped2 = warp_to_first(image2, ones2, result.M_I, image1.shape)
    zone = np.zeros(image1.shape, bool)
    zone[:, :64] = True
    moved = _second_pass(fields, zone, image1, ones1, image2, ones2, result.M_I, warped2, matching).parallax
    np.testing.assert_array_equal(moved[:, :64], fields.parallax[:, :64])
    accepted = fields.reason[:, 64:] == 0
    assert np.mean(moved[:, 64:][accepted] != fields.parallax[:, 64:][accepted]) > 0.5
