"""Matches measured across Q's lines, and Q polished from them, against pairs whose true lines are known."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.config import Config
from stereo.geometry.residuals import epipolar_distance, onto_epipolar_lines
from scipy.spatial import cKDTree

from stereo.match.across import match_affines, remeasured_at, polish_geometry

from .synthetic import skew, translated_pair


@pytest.mark.parametrize("across, along", [(-1.3, 0.0), (-0.4, 0.3), (0.3, -0.3), (1.2, 0.2)])
def test_remeasured_at_finds_matches_a_pixel_or_more_off_their_lines(across, along):
    """The matches given lie on lines ``across`` px off the true ones (a ``Q``
    translated across them) and ``along`` px off their true places along
    them (less than half a pixel: their search found them there); moved by
    their measured offsets, they land within a tenth of a pixel of the true
    matches across the lines (median) and along them within half their
    offset: the three candidates' parabola pulls towards the middle one, and
    the polish's rounds, each measuring from where the last one moved the
    matches, take the rest (test_polish_geometry_brings_a_wrong_q_onto_the_true_lines)."""
    image1, image2, Q, match, affine = translated_pair(260, 0.0, seed=3)
    rng = np.random.default_rng(0)
    uv1 = rng.uniform(40, 160, (400, 2))
    truth = match(uv1)
    off = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, -across], [0.0, 0.0, 1.0]])
    Q_off = off.T @ Q  # its lines are the true ones moved by +across in v
    uv2 = onto_epipolar_lines(Q_off, uv1, truth) + [along, 0.0]  # the lines run along u
    assert np.allclose(uv2[:, 1] - truth[:, 1], across, atol=1e-6)
    ones = np.ones_like(image1)
    moved, measured = remeasured_at(image1, ones, image2, ones, uv1, uv2, affine(uv1), Q_off, 9, 0.6)
    assert measured.mean() > 0.95
    err = moved[measured] - truth[measured]
    assert abs(np.median(err[:, 1])) < 0.1
    assert np.median(np.abs(err[:, 1])) < 0.12
    assert np.percentile(np.abs(err[:, 1]), 90) < 0.25
    assert np.median(np.abs(err[:, 0])) < 0.5 * abs(along) + 0.08


def test_match_affines_follow_the_field_along_the_lines_and_keep_m_i_across():
    """On matches a pixel off their lines, the local maps are the true ones
    (I plus the field's shear along the lines) to a few hundredths, fitted
    from the matches' offsets along the lines; across them they keep ``M_I``'s
    shape (here the identity), whatever the lines the matches lie on."""
    image1, _, Q, match, affine = translated_pair(260, 0.3, seed=6)
    v, u = np.mgrid[30:200:2, 30:200:2]
    uv1 = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    turned = 0.3 + np.radians(1.5)
    Q_wrong = skew(np.array([np.cos(turned), np.sin(turned), 0.0]))
    uv2 = onto_epipolar_lines(Q_wrong, uv1, match(uv1))
    at = np.flatnonzero((uv1 > 60).all(axis=1) & (uv1 < 170).all(axis=1))
    A = match_affines(uv1, uv2, at, Q_wrong, np.eye(3), cKDTree(uv1))
    truth = affine(uv1[at])
    lines = np.column_stack([uv1[at], np.ones(len(at))]) @ Q_wrong.T
    normal = lines[:, :2] / np.hypot(lines[:, 0], lines[:, 1])[:, None]
    assert np.median(np.abs(A - truth)) < 0.03
    assert np.allclose(np.einsum("pi,pij->pj", normal, A), normal, atol=1e-9)  # n^T A = n^T M_I's derivative


def test_polish_geometry_brings_a_wrong_q_onto_the_true_lines():
    """A ``Q`` whose lines are turned by 1.5 degrees against the true ones
    (1 px or more off at the matches' parallax of 40 px): the polished ``Q``
    puts the true matches within a tenth of a pixel of its lines, and the
    matches given (on the wrong lines) keep their place along them."""
    angle = 0.2
    image1, image2, Q, match, _ = translated_pair(300, angle, seed=4)
    rng = np.random.default_rng(1)
    uv1 = rng.uniform(50, 200, (3000, 2))
    truth = match(uv1)
    turned = angle + np.radians(1.5)
    Q_wrong = skew(np.array([np.cos(turned), np.sin(turned), 0.0]))
    uv2 = onto_epipolar_lines(Q_wrong, uv1, truth)
    assert np.sqrt(np.mean(epipolar_distance(Q_wrong, uv1, truth) ** 2)) > 0.9
    ones = np.ones_like(image1)
    polished, M_I = polish_geometry(image1, ones, image2, ones, uv1, uv2, np.ones(len(uv1), bool), Q_wrong,
                                    np.eye(3), Config())
    assert np.sqrt(np.mean(epipolar_distance(polished, uv1, truth) ** 2)) < 0.1
    S = M_I.T @ polished
    assert np.abs(S + S.T).max() < 1e-6 * np.abs(S).max()  # M_I compatible with Q (002 eq. (11))


def test_polish_geometry_leaves_a_right_q_where_it_is():
    """Started from the true ``Q``, the polish would move its lines by the
    measurement's noise only, which is not a significant change: the ``Q``
    given comes back as it was."""
    image1, image2, Q, match, _ = translated_pair(300, -0.4, seed=5)
    rng = np.random.default_rng(2)
    uv1 = rng.uniform(50, 200, (3000, 2))
    truth = match(uv1)
    ones = np.ones_like(image1)
    polished, _ = polish_geometry(image1, ones, image2, ones, uv1, truth, np.ones(len(uv1), bool), Q, np.eye(3),
                                  Config())
    assert np.array_equal(polished, Q)


def test_match_affines_keep_m_i_where_the_field_would_fold_the_window():
    """Where the second image is half the first's scale along the lines and
    the matches' offsets fall by 0.6 px per px (the window would shrink to
    nothing along the line), the shape is ``M_I``'s and can be inverted."""
    v, u = np.mgrid[0:60:2, 0:60:2]
    uv1 = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    M_I = np.diag([0.5, 0.5, 1.0])
    uv2 = 0.5 * uv1 - np.column_stack([0.6 * uv1[:, 0], np.zeros(len(uv1))])
    Q = skew(np.array([1.0, 0.0, 0.0]))  # lines along u
    at = np.arange(len(uv1))
    A = match_affines(uv1, uv2, at, Q, M_I, cKDTree(uv1))
    assert np.allclose(A, np.diag([0.5, 0.5])[None])
    assert np.all(np.abs(np.linalg.det(A)) > 0.2)
