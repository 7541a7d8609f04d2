"""``stereo check-gcps``: blundered ground control found from the GCP observations alone.

The blunders are put into copies of the sample pairs and of the Pleiades pair
by editing ``gcps.csv``; the expected ids are the ones edited. The figures in
the comments were measured with the default thresholds (invariant 5, residual
4 x median, resection 6 and 6). ``tests/gcpcheck/test_resection.py`` tests
the resection opinion on its own.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from stereo.cli.main import main
from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.gcpcheck import INVARIANT_THRESHOLD, check_gcps, read_run_fundamental
from stereo.gcpcheck.invariant_opinion import invariant_opinion, six_point_subsets
from stereo.io.pairfolder import GroundControl, read_pair
from tests.truth import true_fundamental

SAMPLES = Path(__file__).resolve().parents[2] / "sample_pairs"


def copy_pair(src: Path, dst: Path) -> Path:
    return Path(shutil.copytree(src, dst, ignore=shutil.ignore_patterns("truth")))


def edit_gcps(folder: Path, gcp: str, image: str | None = None, du: float = 0.0, dz: float = 0.0,
              drop: bool = False, dv: float = 0.0) -> None:
    """Move ``gcp``'s observation in ``image`` by ``du``, ``dv`` pixels (or drop it), or its z by ``dz`` metres."""
    path = folder / "gcps.csv"
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    hit = [r for r in rows if r["id"] == gcp and (image is None or r["image"] == image)]
    assert hit, f"{gcp} {image} not in {path}"
    for r in hit:
        r["u"] = f"{float(r['u']) + du:.6f}"
        r["v"] = f"{float(r['v']) + dv:.6f}"
        r["z"] = f"{float(r['z']) + dz:.4f}"
    if drop:
        rows = [r for r in rows if r not in hit]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["id", "x", "y", "z", "image", "u", "v"], lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


def run(capsys, *args) -> tuple[int, str, str]:
    status = main(["check-gcps", *map(str, args)])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def check(folder, **kwargs):
    return check_gcps(read_pair(folder, views=("left", "right")), **kwargs)


def margin(scores: np.ndarray, index: int) -> float:
    """The blunder's score over the largest score of the other GCPs."""
    return float(scores[index] / np.nanmax(np.delete(scores, index)))


# ------------------------------------------------------------------ clean sets


@pytest.mark.parametrize("name", ["hills", "urban"])
def test_clean_sample_pair_passes(capsys, name):
    status, out, err = run(capsys, SAMPLES / name)
    assert status == 0 and err == ""
    assert "result: no blunder" in out
    result = check(SAMPLES / name)
    assert result.blunders == () and result.residual_flags == ()
    # A clean GCP scores about 1: the sets containing it agree as well as the others.
    assert np.nanmax(result.invariant_score) < 2.5
    assert np.all(result.residual_px < 1.0)


def test_quick_is_too_noisy_for_the_invariants_and_says_so(capsys):
    # 0.3 px of noise on 6 px of parallax: image and world sets already differ by
    # an eq. (34) distance of 0.4 (unrelated invariants: 0.77), so no blunder could
    # reach the threshold; the invariants leave every GCP unchecked, the resection
    # (a camera per image, which needs no parallax) judges them all "ok".
    status, out, _ = run(capsys, SAMPLES / "quick")
    assert status == 0
    result = check(SAMPLES / "quick")
    assert set(result.verdict) == {"ok"} and result.resection_flags == ()
    assert np.all(np.isfinite(result.resection_score))
    assert np.all(result.score_ceiling < INVARIANT_THRESHOLD)
    assert np.all(result.distance_without > 0.3)
    assert result.residual_flags == () and np.all(result.residual_px < 1.0)
    assert "no error could raise a score above 5" in out


def test_quick_with_a_blunder_is_named_by_the_resection(tmp_path, capsys):
    # The invariants cannot judge quick and with the blunder the GCPs do not
    # determine H; the resection names G07, and H is fitted without it.
    folder = copy_pair(SAMPLES / "quick", tmp_path / "quick")
    edit_gcps(folder, "G07", "right", du=10.0)
    status, out, err = run(capsys, folder)
    assert status == 1 and err == ""
    assert "result: 1 blunder(s): G07" in out
    assert "blunder G07: in the right image it is 10." in out
    assert "do not determine H with G07 (a blunder by the resection opinion" in out
    assert "need relief" not in out
    result = check(folder)
    k = list(result.ids).index("G07")
    assert result.residual_flag[k] and result.residual_px[k] > 5.0


def test_pleiades_pair_passes(shared_data, capsys):
    status, out, _ = run(capsys, shared_data / "pleiades_pair")
    assert status == 0 and "result: no blunder" in out
    result = check(shared_data / "pleiades_pair")
    assert set(result.verdict) == {"ok"}
    assert np.nanmax(result.invariant_score) < 2.5
    assert result.residual_flags == ()


# ------------------------------------------------------------------ blunders


def test_hills_gcp_moved_10px_in_one_image_is_singled_out(tmp_path, capsys):
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    edit_gcps(folder, "G07", "right", du=10.0)
    status, out, _ = run(capsys, folder)
    assert status == 1
    assert "result: 1 blunder(s): G07" in out
    result = check(folder)
    assert result.blunders == ("G07",)
    k = list(result.ids).index("G07")
    assert result.invariant_score[k] > 2 * INVARIANT_THRESHOLD  # measured 10.0
    assert margin(result.invariant_score, k) > 4.0  # measured 5.8 (largest clean score 1.7)
    assert set(np.delete(result.verdict, k)) == {"ok"}


def test_hills_gcp_with_wrong_z_is_singled_out(tmp_path):
    # 30 m of elevation (of 82 m relief) on one GCP: every set containing it
    # disagrees (score 10); H absorbs it into its weakly determined out-of-plane
    # part, so the residual opinion sees nothing (the README explains).
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    edit_gcps(folder, "G07", dz=30.0)
    result = check(folder)
    assert result.blunders == ("G07",)
    assert margin(result.invariant_score, list(result.ids).index("G07")) > 4.0
    assert result.residual_flags == ()


def test_hills_blunder_across_the_epipolar_line_is_seen_by_the_residuals_only(tmp_path):
    # Across its epipolar line a blunder is mostly removed by triangulation (the
    # point moves half of it sideways), which the invariants of nearly coplanar,
    # noisy GCPs do not resolve; the residual of H shows it in full.
    pair = read_pair(SAMPLES / "hills", views=("left", "right"))
    ids, _, uv = pair.gcps.by_point()
    k = list(ids).index("G10")
    Q = true_fundamental(pair.truth_cameras["left"], pair.truth_cameras["right"])
    line = Q @ np.append(uv[k, 0], 1.0)  # G10's epipolar line in the right image
    across = line[:2] / np.hypot(*line[:2])
    moved = pair.gcps.uv.copy()
    moved[(pair.gcps.ids == "G10") & (pair.gcps.image == "right")] += 10.0 * across
    result = check_gcps(GroundControl(pair.gcps.ids, pair.gcps.world_xyz, pair.gcps.image, moved))
    assert result.invariant_score[k] < 2.0  # measured 1.0
    assert result.residual_flags == ("G10",)
    assert margin(result.residual_score, k) > 3.0  # measured 5.7
    # The camera resected from the other GCPs sees the whole 10 px.
    assert result.blunders == ("G10",) and result.resection_flags == ("G10",)
    assert abs(result.resection_px[k, 1] - 10.0) < 1.5


def test_pleiades_gcp_moved_10px_is_singled_out(tmp_path, shared_data, capsys):
    folder = copy_pair(shared_data / "pleiades_pair", tmp_path / "pleiades")
    edit_gcps(folder, "5", "right", du=10.0)
    status, out, _ = run(capsys, folder)
    assert status == 1 and "result: 1 blunder(s): 5" in out
    result = check(folder)
    assert result.blunders == ("5",)
    assert margin(result.invariant_score, list(result.ids).index("5")) > 50.0  # measured 230


def test_pleiades_gcp_with_wrong_z_is_singled_out(tmp_path, shared_data):
    folder = copy_pair(shared_data / "pleiades_pair", tmp_path / "pleiades")
    edit_gcps(folder, "3", dz=30.0)
    result = check(folder)
    assert result.blunders == ("3",)
    assert margin(result.invariant_score, list(result.ids).index("3")) > 100.0  # measured 1700


def test_gcp_seen_in_one_image_is_unchecked(tmp_path):
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    edit_gcps(folder, "G03", "right", drop=True)
    result = check(folder)
    k = list(result.ids).index("G03")
    assert not result.in_right[k]
    assert math.isnan(result.invariant_score[k]) and math.isnan(result.height_score[k])
    assert math.isfinite(result.residual_px[k])  # the residual opinion still sees it
    # ... and the left image's resection judges it.
    assert result.verdict[k] == "ok" and math.isfinite(result.resection_score[k, 0])
    assert math.isnan(result.resection_px[k, 1])
    assert result.blunders == ()


# ------------------------------------------------------------------ synthetic scene


def test_exact_scene_scores_and_blunder(scene_factory):
    # Well-conditioned scene (30 % relief): a 10 px error among 12 exact GCPs.
    scene = scene_factory(n=12, noise=0.05, seed=3)
    left, right = scene.noisy
    ids = np.array([f"P{i}" for i in range(12)])
    clean = invariant_opinion(left, right, scene.X, ids)
    assert np.nanmax(clean.score) < 2.5 and np.all(clean.left_out)
    moved = right.copy()
    moved[4, 0] += 10.0
    bad = invariant_opinion(left, moved, scene.X, ids)
    assert int(np.nanargmax(bad.score)) == 4
    assert margin(bad.score, 4) > 20.0


def test_six_point_subsets_all_or_a_distinct_sample():
    assert len(six_point_subsets(12)) == 924
    sample = six_point_subsets(20, max_subsets=500, seed=1)
    assert sample.shape == (500, 6)
    assert len(np.unique(sample, axis=0)) == 500
    assert np.all(np.diff(sample, axis=1) > 0)
    assert np.array_equal(sample, six_point_subsets(20, max_subsets=500, seed=1))


# ------------------------------------------------------------------ --out, --json


def write_geometry(out: Path, Q) -> Path:
    out.mkdir()
    (out / "geometry.json").write_text(json.dumps({"Q": np.asarray(Q).tolist(), "H": np.eye(4).tolist()}))
    return out


def test_out_uses_the_runs_q(tmp_path, capsys):
    truth = read_pair(SAMPLES / "hills").truth_cameras
    out = write_geometry(tmp_path / "run", true_fundamental(truth["left"], truth["right"]))
    status, text, _ = run(capsys, SAMPLES / "hills", "--run", out)
    assert status == 0 and "the run's Q" in text
    assert np.allclose(read_run_fundamental(out), true_fundamental(truth["left"], truth["right"]))
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    edit_gcps(folder, "G07", "right", du=10.0)
    result = check(folder, Q=read_run_fundamental(out))
    assert result.q_source == "run" and result.blunders == ("G07",)
    assert margin(result.invariant_score, list(result.ids).index("G07")) > 4.0


def test_out_is_a_deprecated_name_of_run_and_quiet_verbose_json(tmp_path, capsys):
    truth = read_pair(SAMPLES / "hills").truth_cameras
    out = write_geometry(tmp_path / "run", true_fundamental(truth["left"], truth["right"]))
    status, text, err = run(capsys, SAMPLES / "hills", "--run", out)
    old_status, old_text, old_err = run(capsys, SAMPLES / "hills", "--out", out)
    assert (old_status, old_text) == (status, text) == (0, text) and err == ""
    assert old_err == ("stereo: warning: check-gcps --out is deprecated (it names the run folder read); "
                       f"use --run {out}\n")
    status, _, err = run(capsys, SAMPLES / "hills", "--out", out, "--run", out)
    assert status == 2 and "give only --run" in err
    figures = tmp_path / "gcps.json"
    status, text, err = run(capsys, SAMPLES / "hills", "--json", figures, "--quiet")
    assert (status, text, err) == (0, "", "") and json.loads(figures.read_text())["blunders"] == []
    status, text, err = run(capsys, SAMPLES / "hills", "--json", figures, "--verbose")  # its own file: replaced
    assert status == 0 and "result: no blunder" in text and "stereo: Q: from the GCPs; thresholds:" in err
    other = tmp_path / "other.json"
    other.write_text("[]")
    status, _, err = run(capsys, SAMPLES / "hills", "--json", other)
    assert status == 2 and "not an earlier `stereo check-gcps --json` output" in err and other.read_text() == "[]"
    assert run(capsys, SAMPLES / "hills", "--json", other, "--force")[0] == 0
    assert "gcps" in json.loads(other.read_text())


def test_out_with_six_gcps_in_both_images_runs_the_residuals_only(tmp_path, capsys):
    truth = read_pair(SAMPLES / "hills").truth_cameras
    out = write_geometry(tmp_path / "run", true_fundamental(truth["left"], truth["right"]))
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    for gcp in ("G01", "G02", "G03", "G04", "G05", "G06"):
        edit_gcps(folder, gcp, "right", drop=True)
    status, text, _ = run(capsys, folder, "--run", out)
    assert status == 0
    assert "invariant check not run: invariant check: at least 7 GCPs seen in both images are needed" in text
    assert "resection: the right image sees 6 GCPs, 8 are needed" in text
    result = check(folder, Q=read_run_fundamental(out))
    # The left image's 12 GCPs are judged by its resection, the right image's by none.
    assert set(result.verdict) == {"ok"}
    assert np.all(np.isfinite(result.resection_score[:, 0])) and np.all(np.isnan(result.resection_score[:, 1]))
    assert np.all(np.isfinite(result.residual_px)) and np.all(result.residual_px < 1.0)


def test_json_holds_the_figures(tmp_path, capsys):
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    edit_gcps(folder, "G07", "right", du=10.0)
    report = tmp_path / "check.json"
    assert run(capsys, folder, "--json", report)[0] == 1
    data = json.loads(report.read_text())
    result = check(folder)
    assert data["blunders"] == ["G07"] and data["q_source"] == "gcps"
    assert data["threshold"] == INVARIANT_THRESHOLD and data["n_subsets"] == 924
    assert [g["id"] for g in data["gcps"]] == list(result.ids)
    assert [g["verdict"] for g in data["gcps"]] == list(result.verdict)
    np.testing.assert_allclose([g["invariant_score"] for g in data["gcps"]], result.invariant_score)
    # The blunder makes the 16th singular value of the absolute transform's system
    # too large for absolute_transform_from_gcps, which then refuses; the resection
    # names G07, and the residuals are of H fitted without it.
    assert data["resection_flags"] == ["G07"] and "right image" in data["reasons"]["G07"]
    assert data["residual_note"] is None
    assert any("do not determine H with G07" in n for n in data["notes"])
    g07 = data["gcps"][list(result.ids).index("G07")]
    assert g07["resection_flag"] and g07["residual_flag"] and g07["resection_px_right"] > 8.0
    np.testing.assert_allclose([g["resection_score_left"] for g in data["gcps"]], result.resection_score[:, 0])


def test_threshold_option(capsys):
    # hills' clean scores reach 1.65 (G06): a threshold of 1.5 calls it a blunder.
    status, out, _ = run(capsys, SAMPLES / "hills", "--threshold", "1.5")
    assert status == 1 and "G06" in out.splitlines()[-1]


# ------------------------------------------------------------------ bad input


def assert_one_line_exit_2(capsys, *args, contains: str) -> None:
    status, out, err = run(capsys, *args)
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("stereo: error: ") and contains in err


def test_missing_gcps_csv(tmp_path, capsys):
    folder = copy_pair(SAMPLES / "quick", tmp_path / "quick")
    (folder / "gcps.csv").unlink()
    assert_one_line_exit_2(capsys, folder, contains="gcps.csv: file not found")


def test_fewer_than_8_gcp_ids(tmp_path, capsys):
    folder = copy_pair(SAMPLES / "quick", tmp_path / "quick")
    for gcp in ("G01", "G02", "G03", "G04", "G05"):
        edit_gcps(folder, gcp, drop=True)
    assert_one_line_exit_2(capsys, folder, contains="at least 8 distinct GCP ids are needed, got 7")


def test_too_few_gcps_in_both_images_without_a_run(tmp_path, capsys):
    # The invariants need 8 in both images; the left image's 12 are still judged by its resection.
    folder = copy_pair(SAMPLES / "hills", tmp_path / "hills")
    for gcp in ("G01", "G02", "G03", "G04", "G05"):
        edit_gcps(folder, gcp, "right", drop=True)
    status, out, _ = run(capsys, folder)
    assert status == 0 and "needs at least 8 GCPs seen in both images, got 7" in out
    assert "resection: the right image sees 7 GCPs, 8 are needed" in out


def test_bad_threshold_and_bad_geometry_json(tmp_path, capsys):
    assert_one_line_exit_2(capsys, SAMPLES / "quick", "--threshold", "1", contains="threshold: expected a number")
    assert_one_line_exit_2(capsys, SAMPLES / "quick", "--run", tmp_path, contains="geometry.json: file not found")
    out = write_geometry(tmp_path / "run", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert_one_line_exit_2(capsys, SAMPLES / "quick", "--run", out, contains="Q: expected a 3x3 matrix")
    with pytest.raises(InputError):
        check_gcps(read_pair(SAMPLES / "quick").gcps, threshold=0.5)
    with pytest.raises(InputError):
        check_gcps("not a pair")


def test_no_check_possible_raises_degenerate_error():
    # Four GCPs seen only in the left image, four only in the right: no GCP in
    # both (invariants, Q), four per image (resection).
    gcps = read_pair(SAMPLES / "hills").gcps
    keep = (np.isin(gcps.ids, ["G01", "G02", "G03", "G04"]) & (gcps.image == "left")) | (
        np.isin(gcps.ids, ["G05", "G06", "G07", "G08"]) & (gcps.image == "right"))
    sub = GroundControl(gcps.ids[keep], gcps.world_xyz[keep], gcps.image[keep], gcps.uv[keep])
    with pytest.raises((DegenerateError, NotEnoughMatchesError), match="no GCP can be checked.*resection: resection"):
        check_gcps(sub)
