"""A run's self-assessment (:mod:`stereo.quality`): good on the quick sample
pair, suspect or failed where the pair is broken in a known way."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tifffile

from stereo.cli.main import main
from stereo.errors import QualityError
from stereo.quality import (
    FAILED,
    GOOD,
    Q_HALVES_SUSPECT_PX,
    ROUGHNESS_NEIGHBOURS,
    ROUGHNESS_SUSPECT_PX,
    SUSPECT,
    TIEPOINT_FAILED_PX,
    Quality,
    assess_run,
    matched_shares,
    parallax_per_metre,
    q_halves_distance,
    roughness_px,
)
from stereo.run import ground_observations, run_pair

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"
URBAN = ROOT / "sample_pairs" / "urban"


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """The quick pair's run, in memory."""
    return run_pair(QUICK, tmp_path_factory.mktemp("quality") / "quick", write_report_html=False)


def edited_pair(tmp_path: Path, edit) -> Path:
    """A copy of the quick pair whose gcps.csv rows (dicts) pass through ``edit``."""
    pair = tmp_path / "pair"
    shutil.copytree(QUICK, pair)
    with open(pair / "gcps.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    fields = list(rows[0])
    with open(pair / "gcps.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        writer.writerows(edit(row) for row in rows)
    return pair


def shift_right_clicks(row: dict) -> dict:
    """Every click of the right image 5 px down: consistent, so the orientation still runs."""
    if row["image"] == "right":
        row["v"] = f"{float(row['v']) + 5.0:.6f}"
    return row


def raise_some_heights(row: dict) -> dict:
    """Three GCPs 20 m (ten ground sample distances) higher than they are."""
    if row["id"] in ("G01", "G05", "G09"):
        row["z"] = f"{float(row['z']) + 20.0:.4f}"
    return row


def verdict(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())["quality"]


def assess(result, pairs=None):
    views = ("left", "right")
    gcps = ground_observations(result.pair, views)
    return assess_run(pairs or {"left_right": result.match}, views, gcps, result.orientation, result.points,
                      measured=result.match.measured, seed=0)


def test_the_quick_pair_is_good(quick):
    q = quick.report["quality"]
    assert q["verdict"] == GOOD and q["reasons"] == []
    f = q["figures"]
    assert f["click_noise_px"] < 0.5 and f["gcp_rms_px"] < f["gcp_residual_allowed_px"]
    assert f["tiepoint_median_px"] < 5 and f["matched_share"] > 0.9 and f["left_right_rejected_share"] < 0.1
    assert f["q_halves_rms_px"] < Q_HALVES_SUSPECT_PX / 10
    assert quick.verdict == GOOD


def test_the_assessment_is_a_pure_function_of_the_run(quick):
    assert assess(quick) == assess(quick)
    assert assess(quick).as_dict() == quick.report["quality"]


def test_clicks_shifted_in_one_image_are_suspect_and_strict_exits_1(capsys, tmp_path):
    pair = edited_pair(tmp_path, shift_right_clicks)
    out = tmp_path / "out"
    assert main(["run", str(pair), "--out", str(out), "--strict"]) == 1
    q = verdict(out)
    assert q["verdict"] == SUSPECT and len(q["reasons"]) == 1
    assert "GCP clicks lie" in q["reasons"][0] and q["figures"]["click_noise_px"] > 2.0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "self-check says suspect" in line]
    assert len(warnings) == 1 and "GCP clicks" in warnings[0]
    page = (out / "report.html").read_text()
    assert 'class="verdict suspect"' in page and "GCP clicks lie" in page
    assert page.index("verdict suspect") < page.index("<h2>Matches</h2>")
    assert (out / "dem.tif").is_file()  # suspect still writes the output


def test_wrong_gcp_heights_are_suspect_with_the_gcp_reason(capsys, tmp_path):
    pair = edited_pair(tmp_path, raise_some_heights)
    out = tmp_path / "out"
    assert main(["run", str(pair), "--out", str(out), "--no-report"]) == 0  # not --strict: a warning only
    q = verdict(out)
    assert q["verdict"] == SUSPECT
    assert any("GCPs' RMS residual" in r for r in q["reasons"])
    assert q["figures"]["gcp_rms_px"] > q["figures"]["gcp_residual_allowed_px"]
    assert "warning: the run's self-check says suspect" in capsys.readouterr().err


def test_a_good_run_has_no_banner(tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(QUICK), "--out", str(out), "--strict", "--quiet"]) == 0
    assert 'class="verdict' not in (out / "report.html").read_text()


def test_a_perturbed_q_fails_on_the_tie_points(quick):
    # The right image's epipolar lines turned 20 degrees about its centre:
    # the tie points fall tens of pixels off them.
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    centre = np.array([128.0, 128.0])
    turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    move = np.array([[1, 0, centre[0]], [0, 1, centre[1]], [0, 0, 1]]) @ turn @ \
        np.array([[1, 0, -centre[0]], [0, 1, -centre[1]], [0, 0, 1]])
    bad = replace(quick.match, Q=move.T @ quick.match.Q)
    q = assess(quick, {"left_right": bad})
    assert q.verdict == FAILED
    assert "tie points" in q.reasons[0] and q.figures["tiepoint_median_px"] > TIEPOINT_FAILED_PX
    assert any("GCP clicks lie" in r for r in q.reasons)


def test_a_q_the_matches_do_not_pin_down_is_unstable(quick):
    m = quick.match
    assert q_halves_distance(m, seed=0) < Q_HALVES_SUSPECT_PX / 10
    # Forty matches with a pixel of noise across the lines, in one corner of the image.
    rng = np.random.default_rng(3)
    corner = np.flatnonzero(np.all(m.uv1 < 90, axis=1))
    pick = rng.choice(corner, 40, replace=False)
    few = replace(m, uv1=m.uv1[pick], uv2=m.uv2[pick], across=m.uv2[pick] + rng.normal(0, 1.0, (40, 2)))
    assert q_halves_distance(few, seed=0) > Q_HALVES_SUSPECT_PX
    q = assess(quick, {"left_right": few})
    assert q.verdict in (SUSPECT, FAILED) and any("halves" in r or "half of the matches" in r for r in q.reasons)


def test_the_parallax_of_a_metre_is_base_over_height_per_gsd():
    # Two nadir cameras 1000 m up, 300 m apart, focal 2000 px: a GSD of 0.5 m
    # and a base-to-height ratio of 0.3, so 0.6 px of parallax per metre.
    K = np.array([[2000.0, 0, 500], [0, -2000.0, 500], [0, 0, 1]])
    down = np.diag([1.0, 1.0, -1.0])  # looking down the z axis

    def camera(x):
        return K @ down @ np.hstack([np.eye(3), -np.array([[x], [0.0], [1000.0]])])

    ground = np.array([[150.0, 0.0, 0.0], [100.0, 50.0, 0.0]])
    got = parallax_per_metre(camera(300.0), camera(0.0), ground)
    assert got == pytest.approx(0.6, rel=0.01)


def noisy_points(quick, sigma_px: float, seed: int = 0):
    """The quick run's points with their heights scattered by ``sigma_px``
    parallax pixels more (normal): the roughness figure of a matcher of that
    precision (the run's own is far smaller)."""
    ppm = np.median(parallax_per_metre(quick.orientation.A2, quick.orientation.A1, quick.points.xyz[quick.points.keep]))
    xyz = quick.points.xyz.copy()
    # h minus the mean of k neighbours has the variance (1 + 1/k) sigma^2.
    sigma_m = sigma_px / ppm / np.sqrt(1.0 + 1.0 / ROUGHNESS_NEIGHBOURS)
    xyz[:, 2] += np.random.default_rng(seed).normal(0.0, sigma_m, len(xyz))
    return replace(quick.points, xyz=xyz)


def test_heights_that_scatter_by_more_than_the_threshold_are_suspect(quick):
    for factor, expected in ((0.7, GOOD), (1.4, SUSPECT)):
        q = assess(replace(quick, points=noisy_points(quick, factor * ROUGHNESS_SUSPECT_PX)))
        assert q.figures["roughness_px"] == pytest.approx(factor * ROUGHNESS_SUSPECT_PX, rel=0.15)
        assert q.verdict == expected
        assert any("heights scatter" in r for r in q.reasons) == (expected == SUSPECT)
    assert quick.report["quality"]["figures"]["roughness_px"] < ROUGHNESS_SUSPECT_PX / 3
    assert roughness_px(np.zeros((ROUGHNESS_NEIGHBOURS, 3)), 1.0) is None


def test_matched_shares_read_the_counts():
    counts = {"grid_points": 100, "accepted": 60,
              "rejected": {"outside_second_image": 20, "left_right_failure": 15, "low_score": 5}}
    assert matched_shares(counts) == (60 / 80, 15 / 75)
    assert matched_shares({}) == (None, None)
    with pytest.raises(ValueError, match="expected one of good, suspect, failed"):
        Quality("fine")


def test_a_different_scene_is_a_one_line_error(capsys, tmp_path):
    pair = tmp_path / "pair"
    shutil.copytree(QUICK, pair)
    right = tifffile.imread(pair / "right.tif")
    tifffile.imwrite(pair / "right.tif", tifffile.imread(URBAN / "right.tif")[: right.shape[0], : right.shape[1]])
    assert main(["run", str(pair), "--out", str(tmp_path / "out"), "--no-report"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sparse matching: " in err[0] and "px from their lines" in err[0]
    assert "may not overlap or show the same ground" in err[0]
    assert not (tmp_path / "out").exists()


def failed_quality(*_args, **_kwargs) -> Quality:
    reason = "Q puts the tie points 64-107 px from their epipolar lines: Q or the tie points are wrong"
    return Quality(FAILED, [reason], {"tiepoint_median_px": 80.0})


def test_a_failed_run_writes_nothing_unless_kept(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr("stereo.run.assess_run", failed_quality)
    out = tmp_path / "out"
    assert main(["run", str(QUICK), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fails its self-check: Q puts the tie points 64-107 px" in err[0]
    assert "--keep-failed" in err[0] and not out.exists()
    with pytest.raises(QualityError):
        run_pair(QUICK, out, write_report_html=False)

    assert main(["run", str(QUICK), "--out", str(out), "--keep-failed"]) == 1
    assert verdict(out)["verdict"] == FAILED
    assert "warning: the run's self-check says failed (do not trust the DEM)" in capsys.readouterr().err
    assert 'class="verdict failed"' in (out / "report.html").read_text()


def test_a_batch_records_and_counts_the_verdicts(capsys, tmp_path, monkeypatch):
    pairs = tmp_path / "pairs"
    shutil.copytree(QUICK, pairs / "good")
    edited_pair(tmp_path, shift_right_clicks).rename(pairs / "shifted")
    batch = tmp_path / "batch"
    assert main(["batch", str(pairs), "--out", str(batch), "--workers", "1", "--no-report"]) == 0
    document = json.loads((batch / "batch.json").read_text())
    records = {r["name"]: r for r in document["pairs"]}
    assert records["good"]["verdict"] == GOOD and records["shifted"]["verdict"] == SUSPECT
    assert "GCP clicks lie" in records["shifted"]["quality_reasons"][0]
    assert document["verdicts"] == {"good": 1, "suspect": 1, "failed": 0}
    with open(batch / "batch.csv", newline="") as f:
        assert {r["name"]: r["verdict"] for r in csv.DictReader(f)} == {"good": GOOD, "shifted": SUSPECT}
    printed = capsys.readouterr().out
    assert "verdict" in printed.splitlines()[0]
    assert "2 ok, 0 failed, 0 skipped (1 good, 1 suspect, 0 failed by their self-check)" in printed


def test_fill_points_stay_out_of_the_heights_scatter(quick):
    # Every other point taken as a fill point, and those scattered far beyond the threshold: the figures are the
    # grid points' alone.
    fill = np.arange(len(quick.points.keep)) % 2 == 1
    scattered = noisy_points(quick, 5 * ROUGHNESS_SUSPECT_PX)
    mixed = replace(quick.points, xyz=np.where(fill[:, None], scattered.xyz, quick.points.xyz))
    views = ("left", "right")
    gcps = ground_observations(quick.pair, views)

    def figures(points, measured):
        return assess_run({"left_right": quick.match}, views, gcps, quick.orientation, points, measured=measured,
                          seed=0)

    clean = figures(quick.points, ~fill)
    q = figures(mixed, ~fill)
    assert q.verdict == GOOD and q.figures == clean.figures
    assert figures(mixed, None).verdict == SUSPECT
