"""Q from line correspondences in three views (000 section 8), against synthetic truth and the trifocal tensor."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.cameras import fundamental_from_cameras
from stereo.geometry.invariants import invariant_distance
from stereo.geometry.lines_fundamental import fundamental_from_lines, line_tensor
from stereo.geometry.residuals import epipolar_distance
from stereo.geometry.trifocal import fundamental_12, trifocal_from_cameras


def scene_lines(sc, n_lines, noise=0.0, seed=0):
    """Image lines (3 views) through pairs of scene points, endpoints perturbed by ``noise`` px."""
    rng = np.random.default_rng(seed)
    views = []
    for uv in sc.uv:
        a = uv[:n_lines] + rng.normal(0.0, noise, (n_lines, 2)) if noise else uv[:n_lines]
        b = uv[n_lines:2 * n_lines] + rng.normal(0.0, noise, (n_lines, 2)) if noise else uv[n_lines:2 * n_lines]
        views.append(np.cross(np.column_stack([a, np.ones(n_lines)]), np.column_stack([b, np.ones(n_lines)])))
    return views


def same_up_to_scale(A, B):
    return float(invariant_distance(np.ravel(A), np.ravel(B)))


@pytest.mark.parametrize("n_lines", [13, 30])
def test_q_from_lines_equals_the_true_q(scene_factory, n_lines):
    sc = scene_factory(n=2 * n_lines, views=3, seed=n_lines)
    n0, n1, n2 = scene_lines(sc, n_lines)
    assert same_up_to_scale(fundamental_from_lines(n0, n1, n2), fundamental_from_cameras(sc.P[0], sc.P[1])) < 1e-7
    assert same_up_to_scale(fundamental_from_lines(n0, n2, n1), fundamental_from_cameras(sc.P[0], sc.P[2])) < 1e-7
    assert same_up_to_scale(fundamental_from_lines(n1, n2, n0), fundamental_from_cameras(sc.P[1], sc.P[2])) < 1e-7


def test_line_tensor_is_the_trifocal_tensor_and_gives_the_same_q(scene_factory):
    # 000 eq. (32): E, F, G are T_1, T_2, T_3 of 001 (up to sign), view 0 the reference.
    sc = scene_factory(n=40, views=3, seed=3)
    n0, n1, n2 = scene_lines(sc, 20)
    T = trifocal_from_cameras(*sc.P)
    assert same_up_to_scale(line_tensor(n0, n1, n2), T) < 1e-7
    assert same_up_to_scale(fundamental_from_lines(n0, n1, n2), fundamental_12(T)) < 1e-7


def test_line_tensor_transfers_lines(scene_factory):
    sc = scene_factory(n=30, views=3, seed=4)
    n0, n1, n2 = scene_lines(sc, 15)
    T = line_tensor(n0, n1, n2)
    B = np.einsum("ni,kij,nj->nk", n1, T, n2)  # 000 eq. (33): n0 x B = 0
    B /= np.linalg.norm(B, axis=1, keepdims=True)
    assert np.abs(np.cross(B, n0 / np.linalg.norm(n0, axis=1, keepdims=True))).max() < 1e-9


def test_q_from_noisy_lines_is_close(scene_factory):
    sc = scene_factory(n=120, views=3, seed=5)
    n0, n1, n2 = scene_lines(sc, 60, noise=0.05, seed=5)
    Q = fundamental_from_lines(n0, n1, n2)
    assert np.median(epipolar_distance(Q, sc.uv[0], sc.uv[1])) < 1.5


def test_q_from_lines_bad_input(scene_factory):
    sc = scene_factory(n=26, views=3, seed=6)
    n0, n1, n2 = scene_lines(sc, 13)
    with pytest.raises(NotEnoughMatchesError, match="at least 13"):
        fundamental_from_lines(n0[:12], n1[:12], n2[:12])
    with pytest.raises(InputError, match="same number"):
        fundamental_from_lines(n0, n1[:12], n2)
    with pytest.raises(InputError, match=r"\(L, 3\)"):
        fundamental_from_lines(n0[:, :2], n1, n2)
    bad = n0.copy()
    bad[3] = [0.0, 0.0, 1.0]
    with pytest.raises(DegenerateError, match="a = b = 0"):
        fundamental_from_lines(bad, n1, n2)
    # 12 distinct lines and a repeat give 24 independent equations, not 26.
    rep = [np.vstack([n[:12], n[:1]]) for n in (n0, n1, n2)]
    with pytest.raises(DegenerateError, match="rank below 26"):
        fundamental_from_lines(*rep)
    with pytest.raises(DegenerateError, match="feet of the perpendiculars"):
        fundamental_from_lines(np.tile(n0[:1], (13, 1)), n1, n2)
