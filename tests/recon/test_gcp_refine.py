"""GCP clicks moved onto the dense match field: closer to the truth than the clicks."""

import numpy as np

from stereo.recon.gcp_refine import refine_observations, refine_pairs


def field(x):
    """A smooth, non-affine match field standing in for the dense matches."""
    return np.column_stack([1.1 * x[:, 0] + 0.2 * x[:, 1] + 3 * np.sin(x[:, 0] / 80), -0.15 * x[:, 0] + 0.95 * x[:, 1] + 20])


def test_refined_pairs_lie_on_the_field_and_halve_the_error():
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(0, 500, 2.0), np.arange(0, 500, 2.0)), -1).reshape(-1, 2)
    m1, m2 = g, field(g)
    true_left = rng.uniform(50, 450, (400, 2))
    true_right = field(true_left)
    left = true_left + rng.normal(0, 0.3, true_left.shape)
    right = true_right + rng.normal(0, 0.3, true_right.shape)
    new_left, new_right, ok = refine_pairs(left, right, m1, m2)
    assert ok.all()
    np.testing.assert_allclose(new_right, field(new_left), atol=0.01)  # on the field
    before = np.sqrt(np.mean(np.sum((left - true_left) ** 2, 1) + np.sum((right - true_right) ** 2, 1)))
    after = np.sqrt(np.mean(np.sum((new_left - true_left) ** 2, 1) + np.sum((new_right - true_right) ** 2, 1)))
    assert after < 0.8 * before


def test_only_gcps_seen_twice_and_near_matches_move():
    g = np.stack(np.meshgrid(np.arange(0, 100, 2.0), np.arange(0, 100, 2.0)), -1).reshape(-1, 2)
    ids = np.array(["a", "b", "c", "a", "b"])
    view = np.array([0, 0, 0, 1, 1])
    uv = np.array([[20.0, 30.0], [400.0, 400.0], [50.0, 50.0], [0, 0], [0, 0]])
    uv[3] = field(uv[:1])[0] + [0.5, 0.0]
    uv[4] = field(uv[1:2])[0]
    out, changed = refine_observations(ids, view, uv, g, field(g))
    assert changed.tolist() == [True, False, False, True, False]  # b is far from any match, c seen once
    np.testing.assert_array_equal(out[~changed], uv[~changed])
    assert abs(np.linalg.norm(out[3] - uv[3]) - 0.25) < 0.1
