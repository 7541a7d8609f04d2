"""The trifocal tensor of 001 against synthetic truth: estimation from points,
lines and mixes, cameras, transfers, reconstruction, adaptive weights, the
paper's misprints, bad input, and a reduced Table 1."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from stereo.errors import (
    DegenerateError,
    InputError,
    NotEnoughMatchesError,
    StereoError,
)
from stereo.geometry.lines import line_from_points
from stereo.geometry.normalize import skew
from stereo.geometry.residuals import epipolar_distance
from stereo.geometry.trifocal import (
    transfer_line,
    transfer_point,
    trifocal_epipoles,
    trifocal_estimate_from_matches,
    trifocal_from_cameras,
    trifocal_from_matches,
)
from stereo.geometry.trifocal_cameras import (
    cameras_from_trifocal,
    fundamental_from_trifocal,
    refine_cameras,
)
from stereo.geometry.trifocal_reconstruction import (
    reconstruct_lines,
    reconstruct_points,
)

ROOT = Path(__file__).resolve().parents[2]


def segments(uv: np.ndarray) -> np.ndarray:
    """Lines joining points 2m and 2m + 1: (N // 2, 2, 2) end points."""
    return np.stack([uv[0::2], uv[1::2]], axis=1)


def lines_of(seg: np.ndarray) -> np.ndarray:
    """Normalised lines through (L, 2, 2) end points."""
    h = np.concatenate([seg, np.ones(seg.shape[:2] + (1,))], axis=2)
    lines = np.cross(h[:, 0], h[:, 1])
    return lines / np.hypot(lines[:, 0], lines[:, 1])[:, None]


def same_up_to_scale(a: np.ndarray, b: np.ndarray) -> float:
    """Largest entry of the difference of ``a`` and ``b``, both of unit norm,
    over the two signs."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return float(min(np.abs(a - b).max(), np.abs(a + b).max()))


def point_line_px(lines: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Distances (px) of (N, 2) points from normalised (N, 3) lines."""
    return np.abs(np.einsum("ni,ni->n", lines[:, :2], uv) + lines[:, 2])


@pytest.fixture
def scene(scene_factory):
    """40 points (so 20 lines) in three views of general projective cameras."""
    return scene_factory(n=40, views=3, seed=11)


# --- the tensor from exact matches -------------------------------------------------


@pytest.mark.parametrize(
    ("n_points", "n_lines", "options"),
    [
        (7, 0, {}),
        (0, 13, {}),
        (3, 7, {}),
        (5, 3, {"adaptive": False}),
        (20, 10, {"all_trilinearities": True}),
        (7, 0, {"recompute": False}),
        (0, 13, {"adaptive": False, "recompute": False}),
    ],
)
def test_tensor_from_exact_matches(scene, n_points, n_lines, options):
    T0 = trifocal_from_cameras(*scene.P)
    pts = tuple(u[:n_points] for u in scene.uv) if n_points else None
    seg = tuple(segments(u[n_points : n_points + 2 * n_lines]) for u in scene.uv) if n_lines else None
    est = trifocal_estimate_from_matches(pts, seg, **options)
    assert est.T.shape == (3, 3, 3)
    assert same_up_to_scale(est.T, T0) < 1e-8
    assert est.residual < 1e-6
    assert est.converged


def test_lines_from_many_points_appendix(scene_factory):
    """Lines fitted to several points each (001 appendix) give the tensor exactly,
    and the two weighted points reproduce the sum of squared distances."""
    sc = scene_factory(n=60, views=3, seed=5)
    rng = np.random.default_rng(0)
    ends = [np.zeros((15, 2, 3)) for _ in range(3)]
    for k, P in enumerate(sc.P):
        for m in range(15):
            t = rng.uniform(-0.5, 1.5, 5)
            X = np.outer(1 - t, sc.X[2 * m]) + np.outer(t, sc.X[2 * m + 1])
            x = np.hstack([X, np.ones((5, 1))]) @ P.T
            ends[k][m] = line_from_points(x[:, :2] / x[:, 2:], rng.uniform(0.5, 2.0, 5))
    T = trifocal_from_matches(lines=tuple(ends))
    assert same_up_to_scale(T, trifocal_from_cameras(*sc.P)) < 1e-8

    pts = rng.normal(size=(12, 2)) * [200.0, 3.0] + [400.0, 300.0]
    w = rng.uniform(0.1, 3.0, 12)
    p = line_from_points(pts, w)
    best = np.cross(p[0], p[1])
    best /= np.hypot(best[0], best[1])
    direction = np.array([1.0, 0.01])
    for line in (best, np.array([-0.01, 1.0, -300.0]) / np.hypot(0.01, 1.0)):
        total = np.sum(w * (pts @ line[:2] + line[2]) ** 2)
        d0 = np.sum(w * (pts @ best[:2] + best[2]) ** 2)
        assert total == pytest.approx(d0 + np.sum((p @ line) ** 2), rel=1e-9)
    assert abs(best[:2] @ direction) < 0.05  # the fitted line runs along the points


# --- the paper's misprints, checked against truth ----------------------------------------


def test_eq4_as_printed_fails_and_corrected_form_holds(scene):
    """001 eq. (4) prints a_1 b_4^T - a_4 b_1^T for every T_i; T_i = a_i b4^T - a4 b_i^T is meant."""
    G = np.linalg.inv(np.vstack([scene.P[0], np.linalg.svd(scene.P[0])[2][-1]]))
    M2, M3 = scene.P[1] @ G, scene.P[2] @ G
    A, a4, B, b4 = M2[:, :3], M2[:, 3], M3[:, :3], M3[:, 3]
    corrected = np.stack([np.outer(A[:, i], b4) - np.outer(a4, B[:, i]) for i in range(3)])
    printed = np.stack([np.outer(A[:, 0], b4) - np.outer(a4, B[:, 0])] * 3)
    seg = [segments(u) for u in scene.uv]
    for T, ok in ((corrected, True), (printed, False)):
        l1 = np.einsum("ijk,lj,lk->li", T, lines_of(seg[1]), lines_of(seg[2]))
        l1 /= np.hypot(l1[:, 0], l1[:, 1])[:, None]
        err = max(point_line_px(l1, seg[0][:, e]).max() for e in range(2))
        assert (err < 1e-8) if ok else (err > 10.0)
    assert same_up_to_scale(corrected, trifocal_from_cameras(*scene.P)) < 1e-12


def test_eq14_third_line_needs_its_trailing_u(scene):
    """With alpha_ijk = -T_kij (eq. (18)), the four trilinearities of eq. (14)
    hold; the third as printed (no trailing u on the right) does not."""
    alpha = -np.einsum("kij->ijk", trifocal_from_cameras(*scene.P))
    u, u1, u2 = (np.hstack([x, np.ones((len(x), 1))]) for x in scene.uv)

    def au(i, j):  # alpha_ij^T u for every point
        return u @ alpha[i - 1, j - 1]

    lhs = [
        u2[:, 0] * (u1[:, 0] * au(3, 3) - au(1, 3)) - (u1[:, 0] * au(3, 1) - au(1, 1)),
        u2[:, 1] * (u1[:, 0] * au(3, 3) - au(1, 3)) - (u1[:, 0] * au(3, 2) - au(1, 2)),
        u2[:, 0] * (u1[:, 1] * au(3, 3) - au(2, 3)) - (u1[:, 1] * au(3, 1) - au(2, 1)),
        u2[:, 1] * (u1[:, 1] * au(3, 3) - au(2, 3)) - (u1[:, 1] * au(3, 2) - au(2, 2)),
    ]
    scale = np.abs(u @ np.abs(alpha).reshape(9, 3).T).max()
    assert max(np.abs(e).max() for e in lhs) < 1e-12 * scale
    printed = u2[:, 0] * (u1[:, 1] * au(3, 3) - au(2, 3)) - (u1[:, 1] * alpha[2, 0].sum() - alpha[1, 0].sum())
    assert np.abs(printed).max() > 1e-3 * scale


def test_eq13_first_expression_fails_on_vertical_epipolar_lines(scene):
    """Turn image 2 so that the epipolar line of point 0 is vertical: the first
    expression of eq. (13) (the vertical line through u2) then transfers to
    nothing, while transfer_point (the perpendicular line) stays exact."""
    Q12 = fundamental_from_trifocal(trifocal_from_cameras(*scene.P))[0]
    epi = Q12 @ np.append(scene.uv[0][0], 1.0)
    angle = np.arctan2(epi[1], epi[0])  # turn the line's normal onto the u axis
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    P2 = R @ scene.P[1]
    T = trifocal_from_cameras(scene.P[0], P2, scene.P[2])
    x = np.hstack([scene.X, np.ones((len(scene.X), 1))]) @ P2.T
    uv2 = x[:, :2] / x[:, 2:]
    u1 = np.append(scene.uv[0][0], 1.0)
    vertical = np.array([1.0, 0.0, -uv2[0, 0]])  # eq. (13)'s first expression
    first = np.einsum("ijk,i,j->k", T, u1, vertical)
    proper = np.einsum("ijk,i,j->k", T, u1, np.array([0.0, 1.0, -uv2[0, 1]]))
    assert np.linalg.norm(first) < 1e-9 * np.linalg.norm(proper)
    assert np.abs(transfer_point(T, scene.uv[0], uv2) - scene.uv[2]).max() < 1e-8


# --- cameras, epipoles, fundamental matrices ---------------------------------------------


@pytest.mark.parametrize("method", ["linear", "closed_form"])
def test_cameras_recreate_the_tensor(scene, method):
    T = trifocal_from_cameras(*scene.P)
    P1, P2, P3 = cameras_from_trifocal(T, method=method)
    assert np.array_equal(P1, np.eye(3, 4))
    assert same_up_to_scale(trifocal_from_cameras(P1, P2, P3), T) < 1e-10
    # The true epipoles of the first centre, a projective invariant.
    centre = np.linalg.svd(scene.P[0])[2][-1]
    for P_true, P in ((scene.P[1], P2), (scene.P[2], P3)):
        assert same_up_to_scale(P[:, 3], P_true @ centre) < 1e-10
    a4, b4 = trifocal_epipoles(T)
    assert same_up_to_scale(a4, scene.P[1] @ centre) < 1e-10
    assert same_up_to_scale(b4, scene.P[2] @ centre) < 1e-10


def test_closed_form_equals_linear_and_recomputation_is_better(scene_factory):
    """001 section 9 calls eq. (21) unstable next to "solving directly for A and B".
    Checked: eq. (21) is exactly the least-squares solution of eq. (4) (the
    linear method) in the gauge a_i . a4 = 0, so on a noisy tensor both give the
    same cameras; what is far more stable is the recomputation method
    (re-solving the measured equations with the epipoles fixed)."""
    err = {"linear": [], "closed_form": [], "recompute": []}
    for seed in range(6):
        sc = scene_factory(n=80, views=3, seed=seed, noise=1.0)
        pts = tuple(u[:30] for u in sc.noisy)
        T = trifocal_from_matches(pts, recompute=False)
        tensors = {m: trifocal_from_cameras(*cameras_from_trifocal(T, method=m)) for m in ("linear", "closed_form")}
        assert same_up_to_scale(tensors["linear"], tensors["closed_form"]) < 1e-9
        tensors["recompute"] = trifocal_from_matches(pts)
        for method, Tc in tensors.items():
            d = transfer_point(Tc, sc.uv[0][30:], sc.uv[1][30:]) - sc.uv[2][30:]
            err[method].append(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    assert np.mean(err["recompute"]) < 0.5 * np.mean(err["linear"])
    assert max(err["recompute"]) < 3.0


def test_fundamental_matrices_from_the_tensor(scene):
    Q12, Q13, Q23 = fundamental_from_trifocal(trifocal_from_cameras(*scene.P))
    for Q, (i, j) in ((Q12, (0, 1)), (Q13, (0, 2)), (Q23, (1, 2))):
        assert epipolar_distance(Q, scene.uv[i], scene.uv[j]).max() < 1e-8
        # the project convention: Q_ij maps image i to image j
        assert epipolar_distance(Q.T, scene.uv[i], scene.uv[j]).max() > 1.0
        C = np.linalg.svd(scene.P[i])[2][-1]
        truth = skew(scene.P[j] @ C) @ scene.P[j] @ np.linalg.pinv(scene.P[i])
        assert same_up_to_scale(Q, truth) < 1e-8


# --- transfer and reconstruction -------------------------------------------------------------


def test_transfer_point_and_line_are_exact(scene):
    T = trifocal_from_matches(tuple(u[:10] for u in scene.uv), tuple(segments(u[10:]) for u in scene.uv))
    assert np.abs(transfer_point(T, scene.uv[0], scene.uv[1]) - scene.uv[2]).max() < 1e-8
    seg = [segments(u) for u in scene.uv]
    l1 = transfer_line(T, lines_of(seg[1]), seg[2])  # (L, 3) lines and (L, 2, 2) end points alike
    assert l1.shape == (20, 3)
    assert max(point_line_px(l1, seg[0][:, e]).max() for e in range(2)) < 1e-8


def test_reconstruction_reprojects_exactly(scene):
    T = trifocal_from_matches(tuple(u[:20] for u in scene.uv))
    cams = cameras_from_trifocal(T)
    X = reconstruct_points(*cams, *scene.uv)
    assert X.shape == (40, 4)
    for P, uv in zip(cams, scene.uv):
        x = X @ P.T
        assert np.abs(x[:, :2] / x[:, 2:] - uv).max() < 1e-8
    seg = [segments(u) for u in scene.uv]
    L = reconstruct_lines(*cams, *[lines_of(s) for s in seg])
    assert L.shape == (20, 2, 4)
    for P, s in zip(cams, seg):
        x = L @ P.T  # two image points of each reconstructed line
        line = np.cross(x[:, 0], x[:, 1])
        line /= np.hypot(line[:, 0], line[:, 1])[:, None]
        assert max(point_line_px(line, s[:, e]).max() for e in range(2)) < 1e-8


def test_reconstructed_lines_contain_the_space_points(scene):
    """With the true cameras the two points span the true space line."""
    L = reconstruct_lines(*scene.P, *[segments(u) for u in scene.uv])
    X = np.hstack([scene.X, np.ones((40, 1))])
    for m in range(20):
        for X_end in (X[2 * m], X[2 * m + 1]):
            sv = np.linalg.svd(np.vstack([L[m], X_end / np.linalg.norm(X_end)]), compute_uv=False)
            assert sv[2] < 1e-10


# --- noise: adaptive weights, refinement, the three-way check ------------------------------------


def test_adaptive_weights_converge_by_the_paper_rule(scene_factory):
    sc = scene_factory(n=60, views=3, seed=2, noise=0.5)
    est = trifocal_estimate_from_matches(tuple(u[:20] for u in sc.noisy), tuple(segments(u[20:]) for u in sc.noisy))
    assert est.converged
    assert 1 <= est.iterations <= 10
    assert est.criterion < 1e-8


@pytest.mark.parametrize("recompute", [False, True])
def test_weighted_lines_fit_no_worse_than_unweighted(scene_factory, recompute):
    """The weights of eq. (19) turn the algebraic equations into distances: the
    weighted solution's geometric residual is no larger."""
    for seed in range(3):
        sc = scene_factory(n=60, views=3, seed=seed, noise=1.0)
        seg = tuple(segments(u) for u in sc.noisy)
        weighted = trifocal_estimate_from_matches(lines=seg, recompute=recompute)
        plain = trifocal_estimate_from_matches(lines=seg, adaptive=False, recompute=recompute)
        assert weighted.residual <= plain.residual * 1.001


def test_weights_balance_points_against_lines(scene_factory):
    """001 section 8: weighted, line and point equations get their right
    relative weights; unweighted, a mix fits far worse. For points alone the
    weights change little (measured: within 3 % either way)."""
    for seed in range(3):
        sc = scene_factory(n=80, views=3, seed=seed, noise=0.5)
        pts = tuple(u[:20] for u in sc.noisy)
        seg = tuple(segments(u[20:]) for u in sc.noisy)
        for recompute in (False, True):
            weighted = trifocal_estimate_from_matches(pts, seg, recompute=recompute).residual
            plain = trifocal_estimate_from_matches(pts, seg, adaptive=False, recompute=recompute).residual
            assert weighted < 0.97 * plain
            weighted = trifocal_estimate_from_matches(pts, recompute=recompute).residual
            plain = trifocal_estimate_from_matches(pts, adaptive=False, recompute=recompute).residual
            assert weighted < 1.05 * plain


def test_point_transfer_with_noise(scene_factory):
    """0.5 px noise on 20 points: transfer of the other (exact) points within 1.5 px RMS."""
    for seed in (3, 4, 6):
        sc = scene_factory(n=120, views=3, seed=seed, noise=0.5)
        T = trifocal_from_matches(tuple(u[:20] for u in sc.noisy))
        d = transfer_point(T, sc.uv[0][20:], sc.uv[1][20:]) - sc.uv[2][20:]
        assert np.sqrt(np.mean(np.sum(d**2, axis=1))) < 1.5


def test_refinement_reduces_the_transfer_error(scene_factory):
    rms = {"linear": [], "lm": []}
    for seed in range(4):
        sc = scene_factory(n=80, views=3, seed=seed, noise=0.5)
        pts = tuple(u[:20] for u in sc.noisy)
        seg = tuple(segments(u[20:50]) for u in sc.noisy)
        cams = cameras_from_trifocal(trifocal_from_matches(pts, seg))
        refined = refine_cameras(cams, pts, seg)
        assert np.array_equal(refined[0], np.eye(3, 4))
        for name, c in (("linear", cams), ("lm", refined)):
            d = transfer_point(trifocal_from_cameras(*c), sc.uv[0][50:], sc.uv[1][50:]) - sc.uv[2][50:]
            rms[name].append(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    assert np.mean(rms["lm"]) < np.mean(rms["linear"])
    assert max(rms["lm"]) < 1.5


def test_three_way_check_finds_a_planted_wrong_match(scene_factory):
    sc = scene_factory(n=30, views=3, seed=8, noise=0.5)
    uv3 = sc.noisy[2].copy()
    uv3[[4, 17]] = uv3[[17, 4]]  # two wrong matches in the third image
    T = trifocal_from_matches(tuple(u[:20] for u in (sc.noisy[0], sc.noisy[1], sc.noisy[2])))
    d = np.linalg.norm(transfer_point(T, sc.noisy[0], sc.noisy[1]) - uv3, axis=1)
    assert d[4] > 10.0 and d[17] > 10.0
    good = np.delete(d, [4, 17])
    assert good.max() < 5.0
    assert np.sqrt(np.mean(good**2)) < 1.5


# --- bad input ------------------------------------------------------------------------------------


def test_too_few_correspondences(scene):
    with pytest.raises(NotEnoughMatchesError, match=r"2 #lines \+ 4 #points >= 26.*got 2\*0 \+ 4\*6 = 24"):
        trifocal_from_matches(tuple(u[:6] for u in scene.uv))
    with pytest.raises(NotEnoughMatchesError, match="= 24"):
        trifocal_from_matches(lines=tuple(segments(u[:24]) for u in scene.uv))
    with pytest.raises(NotEnoughMatchesError):
        trifocal_from_matches(tuple(u[:3] for u in scene.uv), tuple(segments(u[3:15]) for u in scene.uv))
    with pytest.raises(NotEnoughMatchesError):
        trifocal_from_matches(None, None)


def test_coincident_end_points(scene):
    seg = [segments(u[:26]) for u in scene.uv]
    seg[1][5, 1] = seg[1][5, 0]
    with pytest.raises(DegenerateError, match=r"seg2: lines \[5\] have coincident end points"):
        trifocal_from_matches(lines=tuple(seg))
    seg = [segments(u[:26]) for u in scene.uv]
    seg[0][2, 1] = seg[0][2, 0]
    with pytest.raises(DegenerateError, match=r"seg1: lines \[2\]"):
        trifocal_from_matches(lines=tuple(seg))


def test_degenerate_tensor(scene):
    """All T_i sharing a left null vector: a4 is undetermined (section 9)."""
    rng = np.random.default_rng(1)
    n = np.array([0.2, -0.5, 1.0])
    basis = np.linalg.svd(n[None])[2][1:]  # two vectors orthogonal to n
    T = np.stack([basis.T @ rng.normal(size=(2, 3)) for _ in range(3)])
    with pytest.raises(DegenerateError, match="epipole is undetermined"):
        cameras_from_trifocal(T)
    with pytest.raises(DegenerateError, match="zero tensor"):
        cameras_from_trifocal(np.zeros((3, 3, 3)))


def test_coplanar_points_are_refused(scene_factory):
    sc = scene_factory(n=20, views=3, seed=4, relief=0.0)
    with pytest.raises(DegenerateError, match="rank below 26"):
        trifocal_from_matches(tuple(sc.uv))


def test_malformed_input(scene):
    with pytest.raises(InputError, match="same number of points"):
        trifocal_from_matches((scene.uv[0][:10], scene.uv[1][:10], scene.uv[2][:9]))
    with pytest.raises(InputError, match=r"seg2: expected \(L, 2, 2\)"):
        trifocal_from_matches(lines=(segments(scene.uv[0]), scene.uv[1], segments(scene.uv[2])))
    bad = [u[:10].copy() for u in scene.uv]
    bad[2][3, 0] = np.nan
    with pytest.raises(InputError, match="uv3: 1 of 10 points have NaN"):
        trifocal_from_matches(tuple(bad))
    with pytest.raises(InputError, match=r"\(3, 3, 3\)"):
        transfer_point(np.eye(3), scene.uv[0], scene.uv[1])
    with pytest.raises(InputError, match="multiple of \\(I \\| 0\\)"):
        refine_cameras(tuple(scene.P), tuple(u[:10] for u in scene.uv))
    with pytest.raises(StereoError):
        cameras_from_trifocal(trifocal_from_cameras(*scene.P), method="eq21")


# --- 001 Table 1, reduced ------------------------------------------------------------------------


def _table1_script():
    spec = importlib.util.spec_from_file_location("trifocal_table1", ROOT / "scripts" / "trifocal_table1.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_table1_reduced():
    """10 trials at 0.5 and 1 px: with the section 11.1 refinement the epipolar
    errors are at most 0.8 times the paper's (at 2 px, where 10 trials give too
    heavy-tailed a mean to test, the script's 100 trials show them below it).
    The paper's residual (0.18 sigma) lies below what any estimate can reach
    (an optimal fit leaves sqrt(12 / 90) sigma = 0.37 sigma, see the script);
    the residual is held between 0.37 and 0.6 sigma."""
    t1 = _table1_script()
    result = t1.table(10, [0.5, 1.0], seed=1)
    for sigma, row in result.items():
        assert row["failed"] == 0
        paper = t1.PAPER_TABLE1[sigma]
        residual, epi1, epi2 = row["lm"]
        assert epi1 <= 0.8 * paper[1] and epi2 <= 0.8 * paper[2]
        assert t1.OPTIMAL_RESIDUAL * sigma < residual < 0.6 * sigma
