"""Semi-global aggregation at discontinuities: the recursion against a direct
reading of its equation, the zones, and less fattening at a parallax step;
and the finest level's retries beside a tall step."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import yaml

from stereo.config import Config, MatchingConfig, load_config
from stereo.match.pipeline import match_pair
from stereo.match.sgm import aggregate, discontinuity_zone

from .synthetic import texture


def direct_aggregate(cost, t0, p1, p2):
    """Hirschmueller's eq. 13 pixel by pixel over four paths, with the
    labels of the previous pixel aligned by the rounded change of ``t0``."""
    K, h, w = cost.shape
    total = np.zeros_like(cost, dtype=float)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        L = np.zeros_like(total)
        ys = range(h) if dy >= 0 else range(h - 1, -1, -1)
        xs = range(w) if dx >= 0 else range(w - 1, -1, -1)
        for y in ys:
            for x in xs:
                py, px = y - dy, x - dx
                if not (0 <= py < h and 0 <= px < w):
                    L[:, y, x] = cost[:, y, x]
                    continue
                prev = L[:, py, px]
                shift = int(np.rint(t0[y, x] - t0[py, px]))
                aligned = [prev[k + shift] if 0 <= k + shift < K else 1e4 for k in range(K)]
                for k in range(K):
                    options = [aligned[k], prev.min() + p2]
                    if k > 0:
                        options.append(aligned[k - 1] + p1)
                    if k < K - 1:
                        options.append(aligned[k + 1] + p1)
                    L[k, y, x] = cost[k, y, x] + min(options) - prev.min()
        total += L
    return total


def test_aggregation_is_the_semi_global_recursion():
    rng = np.random.default_rng(0)
    cost = rng.random((5, 9, 11)).astype(np.float32)
    t0 = rng.normal(0, 1.2, (9, 11)).astype(np.float32)  # labels shift between neighbours
    S = aggregate(list(cost), t0, 0.3, 2.0)  # (h, K, w)
    np.testing.assert_allclose(S.transpose(1, 0, 2), direct_aggregate(cost, t0, 0.3, 2.0), rtol=1e-5, atol=1e-4)


def test_zones_are_the_window_around_a_jump_not_a_slope():
    h, w = 40, 60
    cols = np.tile(np.arange(w, dtype=np.float32), (h, 1))
    step = np.where(cols < 30, 2.0, 6.0).astype(np.float32) + 0.05 * cols  # a 4 px jump on a slope
    valid = np.ones((h, w), bool)
    zone = discontinuity_zone(step, valid, 11, 1.0)
    assert zone[:, 25:35].all() and not zone[:, :24].any() and not zone[:, 36:].any()
    assert not discontinuity_zone(0.05 * cols, valid, 11, 1.0).any()
    valid[:, 28:] = False  # the far side unseen: no jump among what is seen
    assert not discontinuity_zone(step, valid, 11, 1.0).any()


def step_pair(size=200, near=14.0, far=6.0):
    """A rectified pair (identity M_I plus a shift) of a near square in front
    of a far plane; the second image is rendered with the occlusion. Returns
    the images, the first image's disparity, the square, the plane's pixels
    that the square hides from the second image, and tie points."""
    rng = np.random.default_rng(5)
    back = texture(size + 64, 1)
    front = texture(size + 64, 2)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    square = (np.abs(xx - size / 2) < size / 5) & (np.abs(yy - size / 2) < size / 5)
    image1 = np.where(square, front[:size, :size], back[:size, :size])
    disp = np.where(square, near, far).astype(np.float32)
    # Second image: x2 = x1 - disp; the square's pixels hide the plane's.
    square2 = (np.abs(xx + near - size / 2) < size / 5) & (np.abs(yy - size / 2) < size / 5)
    from_back = cv2.remap(back, xx + far, yy, cv2.INTER_CUBIC)
    from_front = cv2.remap(front, xx + near, yy, cv2.INTER_CUBIC)
    image2 = np.where(square2, from_front, from_back) + rng.normal(0, 0.003, (size, size)).astype(np.float32)
    hidden = ~square & (np.abs(xx - far + near - size / 2) < size / 5) & (np.abs(yy - size / 2) < size / 5)
    tie1 = np.array([[20.0, 20.0], [180.0, 25.0], [25.0, 175.0], [175.0, 180.0], [100.0, 100.0]])
    tie2 = tie1 - [[far, 0], [far, 0], [far, 0], [far, 0], [near, 0]]
    to8 = lambda a: np.round(np.clip(a, 0, 1) * 200 + 20).astype(np.float32)  # noqa: E731
    return to8(image1), to8(image2), disp, square, hidden, tie1, tie2


def errors_near_the_edges(discontinuity_window, tmp_path, bin_px=500_000, cost="census", refine=9, window=None):
    image1, image2, disp, square, hidden, tie1, tie2 = step_pair()
    path = tmp_path / f"c{discontinuity_window}_{bin_px}_{cost}_{refine}_{window}.yaml"
    matching = {"discontinuity_window": discontinuity_window, "discontinuity_bin_px": bin_px, "grid_step": 1,
                "discontinuity_cost": cost, "discontinuity_refine_window": refine}
    if window is not None:
        matching["window"] = window
    path.write_text(yaml.safe_dump({"matching": matching}))
    result = match_pair(image1, image2, tie1, tie2, load_config(path))
    cols, rows = result.uv1[:, 0].astype(int), result.uv1[:, 1].astype(int)
    err = np.abs(result.uv1[:, 0] - result.uv2[:, 0] - disp[rows, cols])
    edge = cv2.dilate(cv2.morphologyEx(square.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3))), np.ones((13, 13)))
    near = edge[rows, cols] > 0
    seen = near & ~hidden[rows, cols]
    return np.mean(err[seen] > 1.0), np.mean(err[near & hidden[rows, cols]] > 1.0), near.sum()


def test_semi_global_choice_fattens_a_step_less(tmp_path):
    """Within 6 px of the square's edges, on the ground both images see, the
    share of matches off by more than 1 px falls by more than a third (0.19
    to 0.09 here; 0.13 on 2 x 2 bins), with as many matches accepted."""
    bad_window, _, n_window = errors_near_the_edges(0, tmp_path)
    bad_semi, _, n_semi = errors_near_the_edges(5, tmp_path)
    assert bad_semi < 0.8 * bad_window, (bad_semi, bad_window)
    assert n_semi > 0.95 * n_window
    bad_binned, _, n_binned = errors_near_the_edges(5, tmp_path, bin_px=1000)  # every level on 2 x 2 bins
    assert bad_binned < 0.9 * bad_window, (bad_binned, bad_window)
    assert n_binned > 0.95 * n_window


def test_census_costs_fatten_less_than_ncc_costs(tmp_path):
    """The zones' census costs against their NCC costs, all else equal, at
    the square's edges: 0.116 to 0.097 here, without the slanted refinement
    after them (with it, 0.109 to 0.094: it mends some of either's errors).
    With the 11 px window the choice was made with: the default's 9 px
    window spreads the square less far beyond its edges, which leaves the
    zones' cost less to mend (0.101 to 0.095)."""
    bad_ncc, _, n_ncc = errors_near_the_edges(5, tmp_path, cost="ncc", refine=0, window=11)
    bad_census, _, n_census = errors_near_the_edges(5, tmp_path, refine=0, window=11)
    assert bad_census < 0.9 * bad_ncc, (bad_census, bad_ncc)
    assert n_census > 0.95 * n_ncc


def test_retries_match_more_of_the_ground_beside_a_tall_step():
    """A square 24 px nearer than the plane: beside it the coarse levels'
    windows blend both and the finest search starts in the wrong basin.
    Searched again from the neighbours' lowest, highest and nearest
    parallax, then from the other search's matches (the default retries),
    more of the ground both images see is matched right (measured 84.9 % to
    87.3 %), with hardly more wrong matches among all (3.3 to 3.4 %)."""
    image1, image2, disp, _, hidden, tie1, tie2 = step_pair(near=30.0)
    seen = ~hidden
    figures = []
    for retries in (0, MatchingConfig().retries):
        matching = replace(MatchingConfig(), grid_step=1, retries=retries)
        result = match_pair(image1, image2, tie1, tie2, Config(matching=matching))
        cols, rows = result.uv1[:, 0].astype(int), result.uv1[:, 1].astype(int)
        err = np.abs(result.uv1[:, 0] - result.uv2[:, 0] - disp[rows, cols])
        right = np.zeros(seen.shape, bool)
        right[rows[err <= 1.0], cols[err <= 1.0]] = True
        figures.append(((right & seen).sum() / seen.sum(), np.mean(err > 1.0), int(result.retried.sum())))
    (right0, bad0, retried0), (right_n, bad_n, retried_n) = figures
    assert retried0 == 0 and retried_n > 300
    assert right_n > right0 + 0.01
    assert bad_n < bad0 + 0.003
