"""The dense epipolar search against exact shifts: its direction field, the measurement across the lines,
faint textures; and its peak fit against np.argmax."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo.config import MatchingConfig
from stereo.match.epipolar import (
    MAX_BACKWARD_MARGIN,
    RETRY_HYPOTHESES,
    RETRY_NEIGHBOURHOOD,
    _Answer,
    _peak_fit,
    backward_frame,
    crossed_field,
    direction_field,
    hypothesis_field,
    landed_on,
    match_fields,
    offset_across,
    reframe,
    retry_rejected,
    round_trip,
    search_level,
)

from .synthetic import texture


@pytest.mark.parametrize("across", [-0.35, 0.0, 0.2])
def test_offset_across_measures_a_sub_pixel_shift_across_the_lines(across):
    """Second image = first shifted 3 px along the (horizontal) lines and
    ``across`` px across them; searched at t = 3, every offset is ``across``."""
    ref = texture(160, 4)
    shift = np.float32([[1, 0, 3.0], [0, 1, across]])
    target = cv2.warpAffine(ref, shift, ref.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    d = direction_field(ref.shape, np.array([1.0, 0.0, 0.0]))  # lines along +u: n = (0, 1)
    t = np.full(ref.shape, 3.0, np.float32)
    p = offset_across(ref, target, np.ones_like(ref), np.eye(3), d, t, 11)
    inner = p[20:-20, 20:-20]
    assert abs(np.median(inner) - 0.85 * across) < 0.02  # the parabola's pull towards 0 (docstring)
    assert np.percentile(np.abs(inner - across), 90) < 0.12


@pytest.mark.parametrize("epipole", [(3000.0, -500.0, 1.0), (1.0, 0.2, 0.0), (-40.0, 30.0, 0.5)])
def test_direction_field_points_at_the_epipole(epipole):
    e = np.array(epipole)
    d = direction_field((60, 80), e)
    v, u = np.mgrid[0:60, 0:80].astype(float)
    towards = np.dstack([e[0] - e[2] * u, e[1] - e[2] * v])  # e - e_w u, the direction to e from u
    towards /= np.linalg.norm(towards, axis=2, keepdims=True)
    assert d.dtype == np.float32 and d.shape == (60, 80, 2)
    assert np.abs(d - towards).max() < 1e-6


def test_a_faint_texture_matches_and_min_texture_sets_how_faint():
    """A texture of a few thousandths of grey standard deviation (a dark,
    flat area) still gives the exact parallax; it is called textureless only
    when ``min_texture`` is above that."""
    tex = texture(120, 5)
    ref = (0.3 + 0.08 * (tex - tex.mean())).astype(np.float32)
    shift = np.float32([[1, 0, 2.0], [0, 1, 0]])  # the match of u is u + 2 d, d = (1, 0)
    target = cv2.warpAffine(ref, shift, ref.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    d = direction_field(ref.shape, np.array([1.0, 0.0, 0.0]))
    t0 = np.zeros(ref.shape, np.float32)
    inner = (slice(15, -15), slice(15, -15))
    mean = cv2.boxFilter(ref, -1, (11, 11))
    std = np.sqrt(np.maximum(cv2.boxFilter(ref * ref, -1, (11, 11)) - mean * mean, 0))[inner]
    assert 0.003 < np.median(std) < 0.01
    t, score, interior, valid, textured, _ = search_level(ref, target, np.ones_like(ref), None, d, t0, 4, 11, 0.003)
    assert np.mean(textured[inner]) > 0.9
    assert np.median(np.abs(t[inner] - 2.0)) < 0.05 and np.median(score[inner]) > 0.95
    textured = search_level(ref, target, np.ones_like(ref), None, d, t0, 4, 11, 0.01)[4]
    assert np.mean(textured[inner]) < 0.1


@pytest.mark.parametrize("K", [11, 300])
def test_peak_fit_takes_the_first_largest_score_and_its_neighbours(K):
    """Against np.argmax (the first of equal maxima) and the second
    difference read directly, for the byte path (K < 256) and the general
    one; ties are frequent in scores rounded to a few levels."""
    rng = np.random.default_rng(K)
    scores = np.round(rng.random((K, 40, 30)) * 6).astype(np.float32) / 6
    best, offset, centre, bend = _peak_fit(scores)
    expected = np.argmax(scores, axis=0)
    assert best.dtype == (np.uint8 if K < 256 else np.intp) and np.array_equal(best, expected)
    rows, cols = np.indices(best.shape)
    assert np.array_equal(centre, scores[expected, rows, cols])
    left = scores[np.maximum(expected - 1, 0), rows, cols]
    right = scores[np.minimum(expected + 1, K - 1), rows, cols]
    assert np.array_equal(bend, 2 * centre - left - right)
    ends = (expected == 0) | (expected == K - 1)
    assert (offset[ends] == 0).all() and (np.abs(offset) <= 0.5).all()


def test_hypothesis_fields_take_the_lowest_highest_and_nearest_good_parallax():
    """Good pixels: a ground at 2 px, a roof at 9 px and the ground again at
    3 px, between rejected bands. Each column against a direct count over
    its 11 px square: ``lowest`` and ``highest`` take the extreme good value
    there, the nearest good one where the square holds none."""
    t = np.full((40, 120), 50.0, np.float32)  # the rejected pixels' own answers, never used
    good = np.zeros(t.shape, bool)
    for c0, c1, value in ((0, 30, 2.0), (45, 60, 9.0), (85, 100, 3.0)):
        good[:, c0:c1], t[:, c0:c1] = True, value
    row, ok = t[0], good[0]
    cols = np.arange(t.shape[1])
    nearest = row[ok][np.abs(cols[:, None] - cols[ok][None, :]).argmin(axis=1)]
    for which, pick in (("lowest", np.min), ("highest", np.max)):
        expected = np.array([pick(row[max(0, c - 5):c + 6][ok[max(0, c - 5):c + 6]])
                             if ok[max(0, c - 5):c + 6].any() else nearest[c] for c in cols])
        field = hypothesis_field(t, good, which, size=11)
        assert np.array_equal(field, np.broadcast_to(expected, t.shape)), which
    assert np.array_equal(hypothesis_field(t, good, "nearest")[20], nearest)
    with pytest.raises(ValueError):
        hypothesis_field(t, good, "median")


@pytest.mark.parametrize("offset", [(0, 0), (12, -7)])
def test_a_crossed_field_closes_the_round_trip_of_the_matches_it_comes_from(offset):
    """A slanted forward field ``t`` (3 to 17 px) towards an epipole off the
    image: the other search's field predicted from its good matches, on a
    grid shifted by ``offset``, takes every good pixel back to within half
    a pixel (the landing spots are rounded to whole pixels) and reads
    ``-t`` at the matches; the rejected pixels' answers are left out."""
    h, w = 60, 90
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    t = (3.0 + 0.1 * u + 0.05 * v).astype(np.float32)
    good = np.ones(t.shape, bool)
    good[20:30, 40:50] = False
    t[20:30, 40:50] = 40.0  # a wrong answer, which must not land anywhere
    d = direction_field(t.shape, np.array([900.0, 200.0, 1.0]))
    shape = (h + 20, w + 40)
    s = crossed_field(t, good, d, shape, offset)
    frame = type("Frame", (), {"left": -offset[0], "top": -offset[1], "direction": direction_field(
        shape, np.array([900.0 - offset[0], 200.0 - offset[1], 1.0]))})
    err, s_back = round_trip(t, s, d, frame)
    wu, wv = u + t * d[..., 0] - offset[0], v + t * d[..., 1] - offset[1]
    ok = good & (wu >= 1) & (wu <= shape[1] - 2) & (wv >= 1) & (wv <= shape[0] - 2)  # landing inside the grid
    assert ok.mean() > 0.6
    assert np.max(err[ok]) < 0.5
    assert np.max(np.abs(s_back[ok] + t[ok])) < 0.5
    assert np.min(s) > -17.5  # the wrong answers' -40 is nowhere


def test_a_retry_from_the_crossed_fields_passes_a_right_match_whose_round_trip_ended_wrong():
    """Every first-image pixel's match is right (4 px along the lines); the
    second image's field is wrong (+6) over a band 60 px wide, wider than
    the retries' neighbourhood, and over a narrow one, so the matches that
    end there fail the round trip. The neighbours' hypotheses hold only the
    wrong +6 in the wide band's middle; the last retry predicts the second
    field from the first's matches, its search finds -4 there with a score
    of 0.9, which replaces the band that scored 0.7, so those matches pass.
    The narrow band scored 0.95, more than any retry's match, and stays."""
    assert RETRY_HYPOTHESES[-1] == "crossed" and RETRY_NEIGHBOURHOOD < 45
    shape = (30, 160)
    d = direction_field(shape, np.array([1.0, 0.0, 0.0]))
    t = np.full(shape, 4.0, np.float32)
    s = np.full(shape, -4.0, np.float32)
    score_b = np.full(shape, 0.8, np.float32)
    s[:, 30:90], score_b[:, 30:90] = 6.0, 0.7
    s[:, 120:130], score_b[:, 120:130] = 6.0, 0.95
    ones = np.ones(shape, bool)

    def search(t0, s0):
        def one(p0, truth):  # finds the truth within 3 px of the prediction
            hit = np.abs(p0 - truth) <= 3
            found = np.where(hit, truth, p0).astype(np.float32)
            return found, np.where(hit, 0.9, 0.2).astype(np.float32), ones, ones, ones, np.zeros(shape, np.float32)
        return one(t0, 4.0), one(s0, -4.0)

    lr, _ = round_trip(t, s, d)
    good = lr <= 1.0
    assert not good[:, 27:85].any() and not good[:, 117:125].any()
    answer = _Answer(t, np.full(shape, 0.9, np.float32), np.zeros(shape, np.float32), lr, good)
    middle = slice(45, 70)  # whose matches lie over 15 px inside the wide band
    figures = []
    for retries in (len(RETRY_HYPOTHESES) - 1, len(RETRY_HYPOTHESES)):
        again, s_new = retry_rejected(search, answer, s, score_b, ones, d, None, ones, ones,
                                      MatchingConfig(retries=retries))
        # (the last row's round trip reads the field's edge, NaN beyond it, as every round trip there does)
        figures.append(again.good[:-1, middle].mean())
        assert np.allclose(again.t, 4.0) and not again.good[:, 117:125].any() and np.allclose(s_new[:, 120:130], 6.0)
    assert figures[0] == 0.0 and figures[1] == 1.0
    assert np.allclose(s_new[:, 31:90], -4.0)


def test_landed_on_marks_the_pixels_round_trips_read():
    """Matches 2.5 px to the right of the good pixels of one row: their round
    trips read the pixels 2 and 3 px on, in that row only; none of the
    rejected pixels' matches."""
    t = np.full((6, 12), 2.5, np.float32)
    good = np.zeros(t.shape, bool)
    good[2, 1:4] = True
    d = direction_field(t.shape, np.array([1.0, 0.0, 0.0]))
    expected = np.zeros(t.shape, bool)
    expected[2, 3:7] = True
    assert np.array_equal(landed_on(t, good, d, t.shape), expected)


def test_matches_taken_past_the_first_images_edge_pass_the_left_right_check():
    """The second image extends past the first's right edge, where ``M_I``
    takes it: its content is the first's 18 px on, ``M_I`` a shift of 30, so
    every pixel's match lies 12 px along the lines, and for the last 12
    columns outside the first image's grid. The second image's search runs
    on a frame widened to there (:func:`backward_frame`), so they are checked
    both ways and accepted like the rest; the first 18 columns, whose matches
    leave the second image, are not."""
    tex = texture(200, 7)
    image1, image2 = tex[20:180, :160], tex[20:180, 18:178]
    M_I = np.array([[1.0, 0.0, -30.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    ones = np.ones(image1.shape, bool)
    fields = match_fields([image1], [ones], [image2], [ones], M_I, np.array([1.0, 0.0, 0.0]),
                          np.zeros(image1.shape, np.float32), MatchingConfig(), 16)
    half = MatchingConfig().window // 2
    rows = slice(2 * half, -2 * half)
    past = fields.reason[rows, 148:160 - half] == 0
    assert past.mean() > 0.95
    error = np.abs(fields.parallax[rows, 148:160 - half][past] - 12.0)
    assert np.median(error) < 0.01 and np.percentile(error, 90) < 0.1 and error.max() < 0.2  # windows cut by the edge
    assert (fields.reason[rows, : 18 - half] != 0).all()
    inner = fields.reason[rows, 18 + half: 148] == 0
    assert inner.mean() > 0.98


def test_the_backward_frame_reaches_as_far_as_the_matches_and_no_further():
    """A field taking every pixel 12 px along +u, searched 5 px around that:
    the frame widens 17 px to the right only; a field taking them 1000 px
    stops at MAX_BACKWARD_MARGIN of the larger side."""
    d = direction_field((40, 100), np.array([1.0, 0.0, 0.0]))
    frame = backward_frame(np.full((40, 100), 12.0, np.float32), d, 5, np.array([1.0, 0.0, 0.0]))
    assert (frame.left, frame.top, frame.right, frame.bottom) == (0, 0, 17, 0)
    assert frame.shape == (40, 117) and frame.crop(np.zeros(frame.shape)).shape == (40, 100)
    far = backward_frame(np.full((40, 100), 1000.0, np.float32), d, 5, np.array([1.0, 0.0, 0.0]))
    assert far.right == int(np.ceil(MAX_BACKWARD_MARGIN * 100)) and far.left == 0
    # reframe: a field of 3 px on the first image's grid, on the frame of a level twice as fine.
    s = reframe(np.full((20, 50), 3.0, np.float32), None, frame, 2)
    assert s.shape == frame.shape and np.allclose(s, 6.0)
