"""The sparse stage's third way in (issue 16, item 1): the tie points'
epipolar lines refined by rounds of epipolar matching, against synthetic
truth: its pieces on images with a known shift and slant, and a small steep
mountain of ``stereo synth`` where correlation and SIFT both fail."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

import stereo.match.sparse as sparse
from stereo import NotEnoughMatchesError
from stereo.eval.score import epipolar_rms
from stereo.match.affine_bootstrap import (
    MAX_TIE_RADIUS,
    MIN_CONFIRMED_SHARE,
    across_search,
    parallax_gradient,
    tie_search_radius,
)
from stereo.match.pipeline import match_pair
from stereo.synth.scene import SynthSpec, render_pair

from .synthetic import texture

# A steep little mountain: 256 px, 167 m of relief at 1 m GSD, base-to-height
# 0.6, the views 25 degrees off nadir and turned 90 degrees apart (about 100
# px of parallax off the best plane), as the corpus's m204 at half its size.
STEEP = SynthSpec(terrain="mountain", seed=1, size=256, off_nadir=25.0, roll_diff=90.0, scale=1.0, bits=8,
                  gsd=1.0, base_height=0.6, overlap=0.7, relief=166.7, gcp_noise=0.5, focal=5.03)


@pytest.fixture(scope="module")
def steep():
    return render_pair(STEEP)


def _truth_rms(Q, pair) -> float:
    """RMS distance (px) of exact correspondences (the truth DEM's cells seen by both cameras) to ``Q``'s lines."""
    rows, cols = np.nonzero(np.isfinite(pair.truth_dem))
    x, y = pair.truth_grid.colrow_to_xy(cols, rows)
    X = np.column_stack([x, y, pair.truth_dem[rows, cols]])
    sizes = {name: image.shape[::-1] for name, image in pair.images.items()}
    return epipolar_rms(Q, pair.cameras, sizes, X)


def test_parallax_gradient_of_a_plane():
    v, u = np.mgrid[0:40:2, 0:60:2]
    uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    t = 0.3 * uv[:, 0] - 0.7 * uv[:, 1] + 5.0
    assert np.allclose(parallax_gradient(uv, t), [0.3, -0.7], atol=1e-9)


def test_across_search_measures_the_offset_across_the_lines_through_a_slanted_window():
    """The second image is the first stretched 1.5 times along the lines
    (horizontal) and shifted 2.3 px across them: from matches right along the
    lines and 2.3 px off across, the search finds the true matches, with its
    windows slanted by the parallax gradient (0.5, 0); square windows, which
    see the ground stretched, find fewer and worse."""
    image1 = texture(200, 7)
    v, u = np.mgrid[0:200, 0:300].astype(np.float32)
    image2 = cv2.remap(image1, u / 1.5, v - 2.3, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)
    mask2 = np.zeros(image2.shape, bool)
    mask2[4:-4, 4:-4] = True
    rng = np.random.default_rng(0)
    points = rng.uniform([20, 20], [110, 180], (300, 2))
    truth = points * [1.5, 1.0] + [0.0, 2.3]
    along = points * [1.5, 1.0]
    args = (image1, image2, mask2, points, along, np.eye(3), np.array([1.0, 0.0, 0.0]))
    slanted, ok = across_search(*args, np.tile([0.5, 0.0], (300, 1)), 5, 4, 0.6)
    square, ok_square = across_search(*args, np.zeros((300, 2)), 5, 4, 0.6)
    err = np.linalg.norm(slanted - truth, axis=1)
    assert ok.mean() > 0.95 and np.median(err[ok]) < 0.1 and np.max(err[ok]) < 0.5
    err_square = np.linalg.norm(square - truth, axis=1)
    assert ok_square.sum() < ok.sum() and np.median(err_square[ok_square]) > 2 * np.median(err[ok])


def test_the_first_search_reaches_twice_the_tie_points_spread():
    seed_t = np.array([-30.0, -10.0, 0.0, 12.0, 20.0])  # 30 px off their median, at most
    assert tie_search_radius(seed_t, 2, 5) == 16  # 2 x 30 px over 4, plus one
    assert tie_search_radius(seed_t / 10, 2, 5) == 5  # never below the dense stage's own
    assert tie_search_radius(seed_t * 10, 2, 5) == MAX_TIE_RADIUS


def test_a_steep_mountain_that_neither_correlation_nor_sift_bootstraps_is_matched(steep):
    tie1, tie2 = steep.tiepoints
    images = steep.images["left"].astype(np.float32), steep.images["right"].astype(np.float32)
    result = match_pair(*images, tie1, tie2)
    assert result.counts["sparse_source"] == "tie-lines"
    note = next(w for w in result.warnings if w.startswith("sparse matching: "))
    assert "correlation through the tie points' M_I: " in note and "SIFT features: " in note
    assert "used the tie points' epipolar lines, refined in " in note
    assert result.counts["q_inliers_sparse"] >= sparse.MIN_SPARSE_INLIERS
    assert _truth_rms(result.Q, steep) < 1.0  # the other two ways' Q put the tie points 17-150 px off


def test_without_the_third_way_the_steep_mountain_fails(steep, monkeypatch):
    """The scene of the test above is one the first two ways cannot start."""
    def fail(*_args, **_kwargs):
        raise NotEnoughMatchesError("round 1: switched off")

    monkeypatch.setattr(sparse, "_by_tie_lines", fail)
    tie1, tie2 = steep.tiepoints
    with pytest.raises(NotEnoughMatchesError, match="^sparse matching: correlation through"):
        match_pair(steep.images["left"].astype(np.float32), steep.images["right"].astype(np.float32), tie1, tie2)


def test_images_of_different_ground_are_refused_by_all_three_ways(steep):
    tie1, tie2 = steep.tiepoints
    other = np.round(texture(256, 11) * 200 + 20).astype(np.float32)
    with pytest.raises(NotEnoughMatchesError) as caught:
        match_pair(steep.images["left"].astype(np.float32), other, tie1, tie2)
    message = str(caught.value)
    assert message.startswith("sparse matching: correlation through the tie points' M_I: ")
    assert "SIFT features: " in message and "the tie points' epipolar lines: " in message
    # The third way's refusal names the share of the overlap its rounds confirmed.
    confirmed = re.search(r"only ([0-9.]+)% of the \d+ grid points in the overlap matched along the lines", message)
    assert confirmed and float(confirmed.group(1)) < 100 * MIN_CONFIRMED_SHARE
    assert "the tie points may be wrong" in message
