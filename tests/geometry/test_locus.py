"""The locus of the match of a point from seven matches (000 section 3, Theorem 3.3)."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.fundamental import epipolar_matrix, rank_deficient_members
from stereo.geometry.locus import match_locus
from stereo.geometry.normalize import normalize_points

# make_scene(n=8, views=2, seed=s): seeds 0-8 give three real roots, seed 9 one
# real root and a complex pair (found by scanning; asserted below).
REAL_SEEDS = (0, 1, 2, 3)
COMPLEX_SEED = 9


def eighth_match_det(uv1, uv2, u, up):
    """det of the Q fixed by the 7 matches plus (u, up), relative to |Q|^3 (normalised images)."""
    a = np.vstack([uv1, u])
    b = np.vstack([uv2, up])
    an, _ = normalize_points(a)
    bn, _ = normalize_points(b)
    q = np.linalg.svd(epipolar_matrix(an, bn))[2][-1].reshape(3, 3)
    return np.linalg.det(q) / np.linalg.norm(q) ** 3


def point_on(line, near):
    """The foot of the perpendicular from ``near`` to ``line`` (unit normal)."""
    return near - (line[:2] @ near + line[2]) * line[:2]


@pytest.mark.parametrize("seed", REAL_SEEDS)
def test_three_lines_contain_the_true_match(scene_factory, seed):
    sc = scene_factory(n=8, views=2, seed=seed)
    loc = match_locus(sc.uv[0][:7], sc.uv[1][:7], sc.uv[0][7])
    assert loc.lines.shape == (3, 3)
    assert len(loc.fundamentals) == 3
    dist = np.abs(loc.lines @ np.append(sc.uv[1][7], 1.0))
    assert dist.min() < 1e-6
    # Every point of every line completes the seven matches to a rank-2 Q
    # (det Q = 0 is the cubic locus); a point off the lines does not.
    for line in loc.lines:
        up = point_on(line, np.array([500.0, 500.0]))
        assert abs(eighth_match_det(sc.uv[0][:7], sc.uv[1][:7], sc.uv[0][7], up)) < 1e-9
    off = np.array([500.0, 500.0]) + 50.0 * loc.lines[0, :2]
    assert np.abs(loc.lines @ np.append(off, 1.0)).min() > 1.0
    assert abs(eighth_match_det(sc.uv[0][:7], sc.uv[1][:7], sc.uv[0][7], off)) > 1e-5


def test_the_three_lines_are_concurrent_at_the_apex(scene_factory):
    sc = scene_factory(n=8, views=2, seed=REAL_SEEDS[0])
    loc = match_locus(sc.uv[0][:7], sc.uv[1][:7], sc.uv[0][7])
    assert np.abs(loc.lines @ loc.apex).max() < 1e-8


def test_complex_case_one_line_and_its_real_point(scene_factory):
    # Theorem 3.3's "single isolated point" of the complex lines lies on the real line.
    sc = scene_factory(n=8, views=2, seed=COMPLEX_SEED)
    loc = match_locus(sc.uv[0][:7], sc.uv[1][:7], sc.uv[0][7])
    assert loc.lines.shape == (1, 3)
    assert abs(loc.lines[0] @ np.append(sc.uv[1][7], 1.0)) < 1e-6
    assert abs(loc.lines[0] @ loc.apex) < 1e-8
    # The apex is the one real point of the complex lines l = Re + i Im.
    an, T1 = normalize_points(sc.uv[0][:7])
    bn, T2 = normalize_points(sc.uv[1][:7])
    vt = np.linalg.svd(epipolar_matrix(an, bn))[2]
    real, cplx = rank_deficient_members(vt[-2].reshape(3, 3), vt[-1].reshape(3, 3))
    assert len(real) == 1 and len(cplx) == 2
    lc = T2.T @ cplx[0] @ T1 @ np.append(sc.uv[0][7], 1.0)
    assert abs(lc.real @ loc.apex) < 1e-8 * np.linalg.norm(lc.real) * np.linalg.norm(loc.apex)
    assert abs(lc.imag @ loc.apex) < 1e-8 * np.linalg.norm(lc.imag) * np.linalg.norm(loc.apex)


def test_rank_deficient_members_are_singular():
    rng = np.random.default_rng(0)
    F1, F2 = rng.normal(size=(2, 3, 3))
    real, cplx = rank_deficient_members(F1, F2)
    assert len(real) + len(cplx) == 3
    for Q in real + cplx:
        assert abs(np.linalg.det(Q)) < 1e-10 * np.linalg.norm(Q) ** 3


def test_locus_bad_input(scene_factory):
    sc = scene_factory(n=9, views=2, seed=0)
    with pytest.raises(NotEnoughMatchesError, match="at least 7"):
        match_locus(sc.uv[0][:6], sc.uv[1][:6], sc.uv[0][7])
    with pytest.raises(InputError, match="exactly 7"):
        match_locus(sc.uv[0][:8], sc.uv[1][:8], sc.uv[0][8])
    with pytest.raises(InputError, match="shape"):
        match_locus(sc.uv[0][:7], sc.uv[1][:7], sc.uv[0][7:9])
    line = np.column_stack([np.linspace(0, 600, 7), np.linspace(100, 400, 7)])
    with pytest.raises(DegenerateError, match="collinear"):
        match_locus(line, sc.uv[1][:7], sc.uv[0][7])
