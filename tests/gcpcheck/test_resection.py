"""The resection opinion of ``stereo check-gcps`` against synthetic truth.

The GCP sets are the exact world points of ``sample_pairs/hills`` (a 1024 px
``stereo synth`` hills pair, 12 GCPs) projected through its true cameras
(``truth/cameras.json``) with Gaussian click noise of 0.3 px from a seed per
test; no image is read or matched. The blunders of every size are put into
each sample pair's own ``gcps.csv`` observations, as read (no matching).
"""

from __future__ import annotations

import numpy as np
import pytest

from stereo.cli.main import main
from stereo.errors import DegenerateError, NotEnoughMatchesError
from stereo.gcpcheck import check_gcps, resection_opinion
from stereo.geometry.projection import project
from stereo.geometry.resection import camera_from_gcps
from stereo.io.pairfolder import GroundControl, read_pair
from tests.gcpcheck.test_check import SAMPLES, copy_pair, edit_gcps

VIEWS = ("left", "right")
NOISE_PX = 0.3
BLUNDER_PX = 10.0
BLUNDER_M = 30.0


@pytest.fixture(scope="module")
def truth():
    """``(ids, world (K, 3), cameras {view: P})`` of the hills pair."""
    pair = read_pair(SAMPLES / "hills", views=VIEWS)
    ids, world, _ = pair.gcps.by_point(VIEWS)
    return ids, world, {view: pair.truth_cameras[view] for view in VIEWS}


def observations(truth, seed: int, world=None) -> np.ndarray:
    """``uv`` (K, 2, 2): the true projections with click noise of ``seed``."""
    ids, exact, cameras = truth
    rng = np.random.default_rng(seed)
    return np.stack([project(cameras[v], exact) + rng.normal(0.0, NOISE_PX, (len(ids), 2)) for v in VIEWS], axis=1)


def as_control(ids, world, uv) -> GroundControl:
    k = len(ids)
    return GroundControl(np.concatenate([ids, ids]), np.concatenate([world, world]),
                         np.repeat(np.array(VIEWS), k), np.concatenate([uv[:, 0], uv[:, 1]]))


# ------------------------------------------------------------------ the DLT


def test_camera_from_gcps_recovers_the_camera_up_to_scale(truth):
    ids, world, cameras = truth
    for view in VIEWS:
        P_true = cameras[view] / np.linalg.norm(cameras[view])
        P = camera_from_gcps(world, project(cameras[view], world))
        P = P * np.sign(np.sum(P * P_true))
        # Entries of a unit-norm camera in UTM units span many orders: compare each
        # row's direction and the re-projection of points off the GCPs.
        assert np.max(np.abs(P - P_true)) < 1e-9
        off = world.mean(axis=0) + np.array([[300.0, -200.0, 60.0], [-250.0, 150.0, -40.0]])
        np.testing.assert_allclose(project(P, off), project(cameras[view], off), atol=1e-6)


def test_camera_from_gcps_with_noise_predicts_within_the_noise(truth):
    ids, world, cameras = truth
    uv = observations(truth, seed=5)
    for v, view in enumerate(VIEWS):
        P = camera_from_gcps(world, uv[:, v])
        err = np.linalg.norm(project(P, world) - project(cameras[view], world), axis=1)
        assert np.sqrt(np.mean(err**2)) < 2 * NOISE_PX


def test_camera_from_gcps_refuses_coplanar_and_too_few_points(truth):
    ids, world, cameras = truth
    flat = world.copy()
    flat[:, 2] = 400.0
    with pytest.raises(DegenerateError, match="resection from ground control"):
        camera_from_gcps(flat, project(cameras["left"], flat))
    with pytest.raises(NotEnoughMatchesError, match="at least 6"):
        camera_from_gcps(world[:5], project(cameras["left"], world[:5]))


# ------------------------------------------------------------------ the opinion


@pytest.mark.parametrize("seed", range(6))
def test_clean_sets_flag_nothing(truth, seed):
    ids, world, _ = truth
    op = resection_opinion(observations(truth, 100 + seed), world, ids)
    assert not op.flagged.any()
    assert np.all(np.isfinite(op.score)) and np.all(np.isfinite(op.height_score))
    # The scale is the click noise (a median of each image's 24 coordinates: within a factor 2).
    assert np.all((op.sigma_px > NOISE_PX / 2) & (op.sigma_px < 2 * NOISE_PX))
    # Heights from the two leave-one-out cameras: metre-sized errors (the GCP spacing is in hundreds of metres).
    assert np.median(np.abs(op.height_error_m)) < 1.0 and np.max(np.abs(op.height_error_m)) < 5.0


@pytest.mark.parametrize("gcp, view, axis", [(0, 0, 0), (3, 0, 1), (6, 1, 0), (11, 1, 1), (8, 0, 0), (2, 1, 1)])
def test_10px_image_blunder_is_flagged_and_named(truth, gcp, view, axis):
    ids, world, _ = truth
    uv = observations(truth, 200 + gcp)
    uv[gcp, view, axis] += BLUNDER_PX
    op = resection_opinion(uv, world, ids)
    assert list(ids[op.flagged]) == [ids[gcp]]
    assert abs(op.residual_px[gcp, view] - BLUNDER_PX) < 2.0
    assert op.score[gcp, view] > 1.5 * op.threshold
    assert f"in the {VIEWS[view]} image it is" in op.reason[gcp]


@pytest.mark.parametrize("gcp", [1, 6, 10])
def test_30m_z_blunder_is_named_by_its_height(truth, gcp):
    ids, world, _ = truth
    wrong = world.copy()
    wrong[gcp, 2] += BLUNDER_M
    op = resection_opinion(observations(truth, 300 + gcp), wrong, ids)
    assert list(ids[op.flagged]) == [ids[gcp]]
    assert abs(op.height_error_m[gcp] - BLUNDER_M) < 2.0
    assert op.height_score[gcp] > 2 * op.height_threshold
    assert op.reason[gcp].startswith("its z looks wrong: +")


# A blunder of any size on each sample pair's own gcps.csv (12 GCPs, click noise of 0.3 px), read
# without its images: a larger error must never hide better. A z blunder far outside the other
# GCPs' heights (beyond the cameras, for the largest) is where the leave-one-out cameras extrapolate
# at the surveyed point; the height the images give is still where they see the point, and its
# spread is taken there.
PAIRS = ("quick", "hills", "urban")
IMAGE_SIZES_PX = (10.0, 30.0, 100.0, 1000.0)
Z_SIZES_M = (30.0, 100.0, 300.0, 3000.0)


@pytest.fixture(scope="module")
def sample_gcps():
    """``name -> (ids, world (K, 3), uv (K, 2, 2))`` of each sample pair's gcps.csv."""
    return {name: read_pair(SAMPLES / name, views=VIEWS).gcps.by_point(VIEWS) for name in PAIRS}


def _cases(sizes, kinds):
    """One case per pair, size and kind (``kinds[s % len(kinds)]`` for the size ``sizes[s]``), each on
    another GCP (spread over all twelve)."""
    cases = []
    for p, name in enumerate(PAIRS):
        for s, size in enumerate(sizes):
            for kind in kinds[s % len(kinds)]:
                n = len(cases)
                cases.append(pytest.param(name, (5 * n + p) % 12, size, kind, id=f"{name}-{size:g}-{kind}"))
    return cases


@pytest.mark.parametrize("name, gcp, size, axis",
                         _cases(IMAGE_SIZES_PX, [("u+", "v-"), ("u-", "v+")]))
def test_image_blunder_of_any_size_is_flagged_and_named(sample_gcps, name, gcp, size, axis):
    ids, world, uv = sample_gcps[name]
    view = gcp % 2
    uv = uv.copy()
    uv[gcp, view, "uv".index(axis[0])] += size if axis[1] == "+" else -size
    op = resection_opinion(uv, world, ids)
    assert list(ids[op.flagged]) == [ids[gcp]]
    assert abs(op.residual_px[gcp, view] - size) < 2.0
    assert f"in the {VIEWS[view]} image it is" in op.reason[gcp]


@pytest.mark.parametrize("name, gcp, size, sign", _cases(Z_SIZES_M, [("+", "-")]))
def test_z_blunder_of_any_size_is_flagged_and_named_by_its_height(sample_gcps, name, gcp, size, sign):
    ids, world, uv = sample_gcps[name]
    wrong = world.copy()
    wrong[gcp, 2] += size if sign == "+" else -size
    op = resection_opinion(uv, wrong, ids)
    assert list(ids[op.flagged]) == [ids[gcp]]
    assert abs(abs(op.height_error_m[gcp]) - size) < 2.0
    assert op.reason[gcp].startswith(f"its z looks wrong: {sign}")


def test_a_larger_z_blunder_scores_higher(sample_gcps):
    # The spread of the height is that of the cameras where the images put the point, so it does not
    # grow with the blunder: the score grows about in proportion.
    ids, world, uv = sample_gcps["quick"]
    scores = []
    for size in Z_SIZES_M:
        wrong = world.copy()
        wrong[4, 2] += size
        scores.append(resection_opinion(uv, wrong, ids).height_score[4])
    assert all(b > 2 * a for a, b in zip(scores, scores[1:]))


def test_check_gcps_names_a_300m_z_blunder(sample_gcps, tmp_path, capsys):
    # The case of the report: a wrong elevation ten times the one the thresholds were chosen on.
    folder = copy_pair(SAMPLES / "quick", tmp_path / "quick")
    edit_gcps(folder, "G05", dz=300.0)
    status = main(["check-gcps", str(folder)])
    out = capsys.readouterr().out
    assert status == 1
    assert "result: 1 blunder(s): G05" in out.splitlines()[-1]
    assert "its z looks wrong: +300." in out


def test_two_blunders_are_both_named(truth):
    ids, world, _ = truth
    uv = observations(truth, 400)
    uv[2, 0, 0] += BLUNDER_PX
    uv[9, 1, 1] -= BLUNDER_PX
    op = resection_opinion(uv, world, ids)
    assert set(ids[op.flagged]) == {ids[2], ids[9]}
    assert op.set_aside[2, 0] and op.set_aside[9, 1]


def test_check_gcps_names_the_blunder_and_nothing_when_clean(truth):
    ids, world, _ = truth
    clean = check_gcps(as_control(ids, world, observations(truth, 500)))
    assert clean.blunders == () and clean.resection_flags == ()
    wrong = world.copy()
    wrong[4, 2] += BLUNDER_M
    result = check_gcps(as_control(ids, wrong, observations(truth, 501)))
    assert ids[4] in result.blunders and result.resection_flags == (ids[4],)
    assert dict(result.reasons())[ids[4]].count("its z looks wrong") == 1


# ------------------------------------------------------------------ command line


def test_cli_names_an_image_blunder_in_v_exit_1(tmp_path, capsys):
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    edit_gcps(folder, "G04", "left", dv=-BLUNDER_PX)
    status = main(["check-gcps", str(folder)])
    out = capsys.readouterr().out
    assert status == 1
    assert "result: 1 blunder(s): G04" in out.splitlines()[-1]
    assert "blunder G04: " in out and "in the left image it is 10." in out


def test_cli_names_a_z_blunder_exit_1(tmp_path, capsys):
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    edit_gcps(folder, "G11", dz=BLUNDER_M)
    report = tmp_path / "check.json"
    status = main(["check-gcps", str(folder), "--json", str(report)])
    out = capsys.readouterr().out
    assert status == 1
    assert "G11" in out.splitlines()[-1]
    assert "blunder G11: " in out and "its z looks wrong: +30." in out
    assert "need relief" not in out


def test_cli_resection_threshold_option(capsys):
    # Clean hills scores stay far below 6; a threshold just above 1 flags some.
    status = main(["check-gcps", str(SAMPLES / "hills"), "--resection-threshold", "1.01"])
    assert status == 1 and "resection image score > 1.01" in capsys.readouterr().out
