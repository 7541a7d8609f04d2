"""The sparse stage's two ways in (issue 16, item 1): correlation through the
tie points' M_I, and SIFT features where that cannot bootstrap, each checked
by the tie points against synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest

import stereo.match.sparse as sparse
from stereo import NotEnoughMatchesError
from stereo.config import Config
from stereo.geometry.residuals import epipolar_distance
from stereo.match.features import feature_level, feature_matches
from stereo.match.pipeline import match_pair
from stereo.match.pyramid import build_pyramid, mask_pyramid, normalize_radiometry, valid_mask

from .synthetic import make_pair


def _pyramids(pair, levels=3):
    out = []
    for image in (pair.image1, pair.image2):
        mask = valid_mask(image)
        out += [build_pyramid(normalize_radiometry(image, mask), levels), mask_pyramid(mask, levels)]
    return out


def test_sift_matches_lie_on_the_true_epipolar_lines_under_rotation_and_scale():
    pair = make_pair(320, 150.0, 1.6, seed=5, max_disp=30.0)
    pyr1, masks1, pyr2, masks2 = _pyramids(pair)
    found = feature_matches(pyr1, masks1, pyr2, masks2)
    assert len(found.uv1) > 300
    d = epipolar_distance(pair.Q, found.uv1, found.uv2)
    assert np.mean(d < 1.0) > 0.9  # few blunders survive the ratio test and the mutual check
    assert np.median(d[d < 1.0]) < 0.3


def test_sift_positions_use_the_projects_pixel_centres():
    """An image and itself turned by 180 degrees: (u, v) is (W - 1 - u, H - 1 - v)
    exactly when (0, 0) is the centre of the top-left pixel."""
    pair = make_pair(256, 0.0, 1.0, seed=3, max_disp=0.0)
    image = pair.image1
    mask = valid_mask(image)
    pyr, masks = build_pyramid(normalize_radiometry(image, mask), 1), mask_pyramid(mask, 1)
    found = feature_matches(pyr, masks, [p[::-1, ::-1].copy() for p in pyr], [m[::-1, ::-1].copy() for m in masks])
    expected = np.array([image.shape[1] - 1, image.shape[0] - 1]) - found.uv1
    residual = found.uv2 - expected
    close = np.linalg.norm(residual, axis=1) < 1.0
    assert close.sum() > 500
    assert np.all(np.abs(np.median(residual[close], axis=0)) < 0.02)


def test_sift_searches_the_finest_level_within_its_pixel_budget():
    pyramid = [np.zeros((1000, 2000)), np.zeros((500, 1000)), np.zeros((250, 500))]
    assert feature_level(pyramid, max_pixels=2_000_000) == 0
    assert feature_level(pyramid, max_pixels=600_000) == 1
    assert feature_level(pyramid, max_pixels=10) == 2


def test_a_strong_correlation_bootstrap_does_not_run_sift(monkeypatch):
    def refuse(*_args, **_kwargs):
        raise AssertionError("SIFT ran although correlation bootstrapped strongly")

    monkeypatch.setattr(sparse, "feature_matches", refuse)
    monkeypatch.setattr(sparse, "STRONG_SPARSE_INLIERS", 100)  # this small pair has a few hundred
    pair = make_pair(256, 30.0, 1.0, seed=2)
    result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    assert result.counts["sparse_source"] == "correlation" and result.counts["q_inliers_sparse"] >= 100
    assert not any("sparse matching" in w for w in result.warnings)


def test_sift_takes_over_where_correlation_cannot_bootstrap(monkeypatch):
    def fail(*_args, **_kwargs):
        raise NotEnoughMatchesError("matching: only 3 interest points matched at the coarsest level")

    monkeypatch.setattr(sparse, "_by_correlation", fail)
    pair = make_pair(320, 120.0, 1.4, seed=3, max_disp=40.0)
    result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    assert result.counts["sparse_source"] == "sift"
    note = next(w for w in result.warnings if w.startswith("sparse matching: "))
    assert "only 3 interest points matched" in note and "used sift" in note
    err = pair.true_match_error(result.uv1, result.uv2)
    assert result.counts["accepted"] > 10_000 and np.median(err) < 0.15


def test_a_q_the_tie_points_disagree_with_is_refused_with_both_figures():
    pair = make_pair(256, 30.0, 1.0, seed=2)
    rng = np.random.default_rng(0)
    tie2 = pair.tie2 + rng.uniform(-60, 60, pair.tie2.shape)  # every tie point tens of px wrong
    with pytest.raises(NotEnoughMatchesError) as caught:
        match_pair(pair.image1, pair.image2, pair.tie1, tie2)
    message = str(caught.value)
    assert message.startswith("sparse matching: correlation through the tie points' M_I: ")
    assert "SIFT features: " in message and "px from their lines" in message
    assert "the tie points may be wrong" in message


def _camera_matches(n, seed, region=None):
    """Exact matches (0.1 px noise) of points on rough ground seen by two oblique cameras."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(-100, 100, n), rng.uniform(-100, 100, n), rng.uniform(0, 40, n)])
    if region is not None:
        X = X[(X[:, 0] < region) & (X[:, 1] < region)]
    K = np.array([[800.0, 0, 256], [0, 800.0, 256], [0, 0, 1]])

    def camera(yaw, tilt, centre):
        cz, sz, ct, st = np.cos(yaw), np.sin(yaw), np.cos(tilt), np.sin(tilt)
        R = np.array([[1, 0, 0], [0, ct, -st], [0, st, ct]]) @ np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
        R = np.diag([1.0, -1.0, -1.0]) @ R  # looking down
        return K @ np.column_stack([R, -R @ centre])

    P1, P2 = camera(0.0, 0.2, np.array([0.0, -60.0, 500.0])), camera(1.2, -0.1, np.array([150.0, 40.0, 520.0]))
    Xh = np.column_stack([X, np.ones(len(X))])
    uv = [(Xh @ P.T)[:, :2] / (Xh @ P.T)[:, 2:] + rng.normal(0, 0.1, (len(X), 2)) for P in (P1, P2)]
    return uv[0], uv[1], P1, P2


def _stage(uv1, uv2, source):
    ties = np.arange(0, len(uv1), max(1, len(uv1) // 5))[:5]
    return sparse._fit(uv1, uv2, uv1[ties], uv2[ties], np.ones(len(ties), bool), Config(), source, [])


def test_two_ways_that_explain_each_other_are_fitted_together():
    a1, a2, _, _ = _camera_matches(300, 0)
    b1, b2, _, _ = _camera_matches(600, 1)
    first, second = _stage(a1, a2, "correlation"), _stage(b1, b2, "sift")
    joined = sparse._joined(first, second, a1[:5], a2[:5], Config())
    assert joined.source == "correlation+sift"
    assert joined.inliers.sum() > 0.95 * (first.inliers.sum() + second.inliers.sum())


def test_of_two_ways_the_one_whose_q_explains_the_others_matches_is_kept():
    """Correlation matches of one corner only, all 0.8 px off across their lines
    the same way (a Q right there and wrong elsewhere): SIFT's Q, from matches
    all over, explains more of them than theirs explains of SIFT's."""
    a1, a2, P1, P2 = _camera_matches(9000, 2, region=-40.0)  # more matches than SIFT's
    b1, b2, _, _ = _camera_matches(600, 3)
    from stereo.geometry.cameras import fundamental_from_cameras

    Q = fundamental_from_cameras(P1, P2)
    line = np.column_stack([a1, np.ones(len(a1))]) @ Q.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    first = _stage(a1, a2 + 0.8 * normal, "correlation")
    second = _stage(b1, b2, "sift")
    chosen = sparse._joined(first, second, b1[:5], b2[:5], Config())
    assert chosen is second
