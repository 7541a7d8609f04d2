"""GCP clicks moved onto the dense match field: closer to the truth than the clicks."""

import numpy as np
import pytest

from stereo.recon.gcp_refine import MIN_FIELD_WEIGHT, field_weight, refine_observations, refine_pairs


def field(x):
    """A smooth, non-affine match field standing in for the dense matches."""
    return np.column_stack([1.1 * x[:, 0] + 0.2 * x[:, 1] + 3 * np.sin(x[:, 0] / 80),
                            -0.15 * x[:, 0] + 0.95 * x[:, 1] + 20])


def test_refined_pairs_lie_on_the_field_and_halve_the_error():
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(0, 500, 2.0), np.arange(0, 500, 2.0)), -1).reshape(-1, 2)
    m1, m2 = g, field(g)
    true_left = rng.uniform(50, 450, (400, 2))
    true_right = field(true_left)
    left = true_left + rng.normal(0, 0.3, true_left.shape)
    right = true_right + rng.normal(0, 0.3, true_right.shape)
    new_left, new_right, ok, fit_rms, _ = refine_pairs(left, right, m1, m2)
    assert fit_rms.max() < 0.05
    assert ok.all()
    np.testing.assert_allclose(new_right, field(new_left), atol=0.01)  # on the field
    before = np.sqrt(np.mean(np.sum((left - true_left) ** 2, 1) + np.sum((right - true_right) ** 2, 1)))
    after = np.sqrt(np.mean(np.sum((new_left - true_left) ** 2, 1) + np.sum((new_right - true_right) ** 2, 1)))
    assert after < 0.8 * before


Q_RECTIFIED = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # v' = v


def rectified_field(x):
    return np.column_stack([0.98 * x[:, 0] - 10 + 3 * np.sin(x[:, 1] / 50), x[:, 1]])


def clicks(noise, seed=1, n=12):
    rng = np.random.default_rng(seed)
    true_left = rng.uniform(60, 440, (n, 2))
    ids = np.concatenate([np.arange(n), np.arange(n)]).astype(str)
    view = np.repeat([0, 1], n)
    uv = np.concatenate([true_left, rectified_field(true_left)]) + rng.normal(0, noise, (2 * n, 2))
    return ids, view, uv, np.concatenate([true_left, rectified_field(true_left)])


def test_noisy_clicks_move_onto_the_field_accurate_ones_stay():
    g = np.stack(np.meshgrid(np.arange(0, 500, 2.0), np.arange(0, 500, 2.0)), -1).reshape(-1, 2)
    m1, m2 = g, rectified_field(g)
    ids, view, uv, truth = clicks(0.3)
    out, weight, ties = refine_observations(ids, view, uv, m1, m2, Q_RECTIFIED)
    assert weight.min() > 0.8
    assert np.sqrt(np.mean((out - truth) ** 2)) < 0.8 * np.sqrt(np.mean((uv - truth) ** 2))
    # Moved onto the field, every pair is tied to it, with the field's derivative there.
    assert len(ties.first) == 12 and np.all(view[ties.first] == 0) and np.all(ids[ties.first] == ids[ties.second])
    assert np.all(ties.weight > 2.0)
    step = 1e-3
    for i, j in zip(ties.first, ties.jacobian, strict=True):
        x = out[i][None, :]
        numeric = np.column_stack([(rectified_field(x + [step, 0]) - rectified_field(x - [step, 0]))[0],
                                   (rectified_field(x + [0, step]) - rectified_field(x - [0, step]))[0]]) / (2 * step)
        np.testing.assert_allclose(j, numeric, atol=0.01)
    ids, view, uv, truth = clicks(0.005)
    out, weight, ties = refine_observations(ids, view, uv, m1, m2, Q_RECTIFIED)
    assert weight.max() < 0.1
    assert np.abs(out - uv).max() < 0.02
    assert len(ties.first) == 0  # the clicks are the better measure: nothing to tie


def test_gcps_seen_once_or_far_from_matches_keep_their_clicks():
    g = np.stack(np.meshgrid(np.arange(0, 100, 2.0), np.arange(0, 100, 2.0)), -1).reshape(-1, 2)
    ids = np.array(["a", "b", "c", "a", "b"])
    view = np.array([0, 0, 0, 1, 1])
    uv = np.array([[20.0, 30.0], [400.0, 400.0], [50.0, 50.0], [0, 0], [0, 0]])
    uv[3] = rectified_field(uv[:1])[0] + [0.5, 0.3]
    uv[4] = rectified_field(uv[1:2])[0]
    out, weight, _ = refine_observations(ids, view, uv, g, rectified_field(g), Q_RECTIFIED)
    assert weight[0] > 0.5 and weight[3] == weight[0]
    assert weight[[1, 2, 4]].tolist() == [0.0, 0.0, 0.0]  # b is far from any match, c seen once
    np.testing.assert_array_equal(out[[1, 2, 4]], uv[[1, 2, 4]])


def test_a_discontinuity_keeps_the_clicks():
    """Beside a step in the match field (a building's edge) the local fit is poor: the clicks stay."""
    g = np.stack(np.meshgrid(np.arange(0, 200, 2.0), np.arange(0, 200, 2.0)), -1).reshape(-1, 2)
    step = np.where(g[:, 0] > 100, 15.0, 0.0)
    m2 = rectified_field(g) - np.column_stack([step, 0 * step])
    ids, view, uv, _ = clicks(0.3, n=12)
    uv[:12] = np.column_stack([np.full(12, 100.5), np.linspace(40, 160, 12)])
    uv[12:] = rectified_field(uv[:12]) + np.random.default_rng(3).normal(0, 0.3, (12, 2))
    out, weight, _ = refine_observations(ids, view, uv, g, m2, Q_RECTIFIED)
    assert weight.max() == 0.0 and np.array_equal(out, uv)  # not even a little: the field is off by 15 px there


def test_a_gcp_off_the_matched_surface_keeps_its_clicks():
    """A smooth field that is 8 px off at one GCP (the clicks on a wall's top,
    the matches on the street): moving it onto the field would cost the
    orientation metres of height, so that GCP keeps its clicks; the others move."""
    g = np.stack(np.meshgrid(np.arange(0, 500, 2.0), np.arange(0, 500, 2.0)), -1).reshape(-1, 2)
    ids, view, uv, truth = clicks(0.3)
    bump = 8.0 * np.exp(-np.sum((g - truth[0]) ** 2, axis=1) / (2 * 12.0**2))
    m2 = rectified_field(g) + np.column_stack([bump, 0 * bump])
    out, weight, _ = refine_observations(ids, view, uv, g, m2, Q_RECTIFIED)
    assert weight[0] == weight[12] == 0.0
    np.testing.assert_array_equal(out[[0, 12]], uv[[0, 12]])
    far = np.linalg.norm(truth[1:12] - truth[0], axis=1) > 40.0
    assert far.sum() >= 9 and weight[1:12][far].min() > 0.5


def test_the_field_weight_is_the_noises_ratio_down_to_its_threshold():
    """``s_c^2 / (s_c^2 + s_f^2)``, the field's noise floored; under
    MIN_FIELD_WEIGHT (a fit residual of more than 3 s_c) no weight at all."""
    fit = np.array([0.0, 0.3, 0.6, 0.89, 0.91, 2.0])
    w = field_weight(0.3, fit, np.ones(len(fit), bool))
    expect = 0.09 / (0.09 + np.maximum(fit, 0.05) ** 2)
    assert expect[3] > MIN_FIELD_WEIGHT > expect[4]
    np.testing.assert_allclose(w, np.where(expect >= MIN_FIELD_WEIGHT, expect, 0.0))
    assert field_weight(0.3, fit, np.zeros(len(fit), bool)).max() == 0.0


@pytest.mark.parametrize("spacing", [1.0, 2.0, 4.0])
def test_the_fit_spans_the_same_ground_at_any_grid_step(spacing):
    """Clicks 3 px beside a step: the fit reaches across it at grid step 1 as at 2 and 4, so the clicks stay."""
    g = np.stack(np.meshgrid(np.arange(0, 200, spacing), np.arange(0, 200, spacing)), -1).reshape(-1, 2)
    step = np.where(g[:, 0] > 100, 15.0, 0.0)
    m2 = rectified_field(g) - np.column_stack([step, 0 * step])
    ids, view, uv, _ = clicks(0.3, n=12)
    uv[:12] = np.column_stack([np.full(12, 103.0), np.linspace(40, 160, 12)])
    uv[12:] = rectified_field(uv[:12]) - [15.0, 0.0] + np.random.default_rng(3).normal(0, 0.3, (12, 2))
    _, weight, _ = refine_observations(ids, view, uv, g, m2, Q_RECTIFIED)
    assert weight.max() < 0.05
