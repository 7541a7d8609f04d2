"""The sparse stage's two ways in (issue 16, item 1): correlation through the
tie points' M_I, and SIFT features where that cannot bootstrap, each checked
by the tie points against synthetic truth."""

from __future__ import annotations

import numpy as np
import pytest

import stereo.match.sparse as sparse
from stereo import NotEnoughMatchesError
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


def test_a_sound_correlation_bootstrap_does_not_run_sift(monkeypatch):
    def refuse(*_args, **_kwargs):
        raise AssertionError("SIFT ran although correlation bootstrapped")

    monkeypatch.setattr(sparse, "feature_matches", refuse)
    pair = make_pair(256, 30.0, 1.0, seed=2)
    result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    assert result.counts["sparse_source"] == "correlation"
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
