"""`stereo tune`: the space file, the search plan, and a small search checked against the truth."""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from stereo.batch.space import load_space, parse_space
from stereo.batch.tune import _halving_cost, _rungs, plan_search, run_tune
from stereo.config import load_config
from stereo.errors import ConfigError, InputError
from stereo.eval import score_dem

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"
EXAMPLE = ROOT / "configs" / "tune_space_example.yaml"
# Four points whose NMADs on the quick pair differ by more than 0.02 m (0.35 to 0.48 m).
SPACE_4 = "matching.window: [5, 11]\ndem.median_px: [0, 5]\n"


def test_lists_ranges_and_nesting_make_one_grid():
    space = parse_space({"matching": {"window": [7, 9]}, "matching.min_score": {"from": 0.5, "to": 0.9, "step": 0.1},
                         "dem.fill_max_px": {"from": 0, "to": 6, "step": 3}})
    assert space.values["matching.min_score"] == (0.5, 0.6, 0.7, 0.8, 0.9)  # the end included, no 0.600000001
    assert space.values["dem.fill_max_px"] == (0, 3, 6)
    assert space.keys == ("matching.window", "matching.min_score", "dem.fill_max_px")
    assert space.size == 2 * 5 * 3
    points = [space.point(i) for i in range(space.size)]
    assert len({tuple(p.values()) for p in points}) == space.size  # every combination once
    assert points[0] == {"matching.window": 7, "matching.min_score": 0.5, "dem.fill_max_px": 0}
    assert points[-1] == {"matching.window": 9, "matching.min_score": 0.9, "dem.fill_max_px": 6}
    assert load_space(EXAMPLE).size == 12


@pytest.mark.parametrize(("text", "expected"), [
    ("matching.windw: [7, 9]", r"matching\.windw: unknown key"),
    ("matching.window: [7, 8]", r"matching\.window: must be an odd integer >= 3, got 8"),
    ("matching.min_score: {from: 0.5, to: 1.2, step: 0.25}", r"matching\.min_score: must be strictly between"),
    ("matching.min_score: {from: 0.5, to: 0.9}", "missing step"),
    ("matching.window: {from: 9, to: 3, step: 2}", "below 'from'"),
    ("matching.window: []", "empty"),
    ("matching.window: 7", "expected a list of values or a range"),
    ("matching: [7, 9]", "must be a mapping"),
    ("- 7", "expected a mapping of config keys"),
])
def test_a_bad_space_is_refused_naming_the_file_and_key(tmp_path, text, expected):
    path = tmp_path / "space.yaml"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError, match=expected) as caught:
        load_space(path)
    assert str(path) in str(caught.value)


def test_the_plan_is_the_grid_when_it_fits_else_halving_within_the_budget():
    assert plan_search(12, 3, 36) == ("grid", list(range(12)), [3])
    method, indices, rungs = plan_search(100, 4, 40)
    assert method == "halving" and rungs == [1, 2, 4]
    assert _halving_cost(len(indices), rungs) <= 40 < _halving_cost(len(indices) + 1, rungs)
    assert len(set(indices)) == len(indices) and all(0 <= i < 100 for i in indices)
    assert plan_search(100, 4, 40, seed=1) != plan_search(100, 4, 40, seed=2)
    method, indices, _ = plan_search(100, 1, 10)
    assert method == "random" and len(indices) == 10  # halving over one pair is a random search
    assert plan_search(100, 2, 10, "random")[1] == plan_search(100, 2, 10, "random")[1]  # seeded
    assert _rungs(5) == [1, 2, 4, 5]
    with pytest.raises(InputError, match="more than --budget"):
        plan_search(12, 3, 20, "grid")
    with pytest.raises(InputError, match="--budget"):
        plan_search(12, 3, 2, "random")


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    base = tmp_path_factory.mktemp("tune")
    pair = Path(shutil.copytree(QUICK, base / "pairs" / "tq"))
    (base / "space.yaml").write_text(SPACE_4)
    result = run_tune([pair], base / "space.yaml", base / "out", objective="nmad", workers=2)
    return pair, base / "out", result


def test_tune_picks_the_configuration_the_truth_says_is_best(tuned):
    pair, out, result = tuned
    assert result.method == "grid" and result.objective == "nmad"
    points = [t for t in result.trials if t.id != "base"]
    assert len(points) == 4
    truth = {t.id: score_dem(pair, out / "trials" / t.id / pair.name)["nmad_m"] for t in points}
    assert result.best.id == min(truth, key=truth.get)
    for trial in points:
        assert trial.objective == pytest.approx(truth[trial.id])
    assert sorted(truth.values())[1] - min(truth.values()) > 0.01  # the choice was not a coin toss
    # The base config (window 9, median 5) is not a point: it ran as the reference.
    assert result.base.id == "base" and result.base.objective is not None


def test_tune_writes_a_leaderboard_a_ready_config_and_a_plot(tuned):
    *_, result = tuned
    with open(result.files["leaderboard"], newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["trial"] for r in rows] == [t.id for t in result.trials]
    assert next(r["trial"] for r in rows if r["trial"] != "base") == result.best.id
    values = [float(r["objective"]) for r in rows]
    assert values == sorted(values)  # best first
    for key in ("matching.window", "dem.median_px", "completeness_pct", "nmad_m", "lr_agreement_pct",
                "roughness_m", "gcp_rms_m"):
        assert key in rows[0]
    best = load_config(result.files["best"])
    assert best == result.best.config
    assert best.matching.window == result.best.overrides["matching.window"]
    assert "# tuned" in result.files["best"].read_text()
    assert result.files["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    document = json.loads(result.files["json"].read_text())
    assert document["best"] == result.best.id and len(document["trials"]) == 5


def test_tune_again_reuses_the_trials_it_has(tuned):
    pair, out, result = tuned
    stamp = (out / "trials" / result.best.id / pair.name / "report.json").stat().st_mtime_ns
    again = run_tune([pair], out.parent / "space.yaml", out, objective="nmad", workers=1)
    assert again.best.id == result.best.id
    assert all(r["status"] == "skipped" for t in again.trials for r in t.records.values())
    assert (out / "trials" / result.best.id / pair.name / "report.json").stat().st_mtime_ns == stamp


def test_without_truth_the_objective_is_self_consistency(tmp_path):
    pair = Path(shutil.copytree(QUICK, tmp_path / "pairs" / "nt"))
    shutil.rmtree(pair / "truth")
    (tmp_path / "space.yaml").write_text("matching.window: [5, 11]\n")
    with pytest.raises(InputError, match="needs truth"):
        run_tune([pair], tmp_path / "space.yaml", tmp_path / "out", objective="nmad")
    result = run_tune([pair], tmp_path / "space.yaml", tmp_path / "out", workers=2)
    assert result.objective == "self"
    ranks = sorted(t.objective for t in result.trials)
    assert all(1.0 <= r <= len(result.trials) for r in ranks)
    assert math.fsum(ranks) == pytest.approx(len(ranks) * (len(ranks) + 1) / 2)  # mean ranks of 1..n
    by_window = {t.config.matching.window: t for t in result.trials}
    # A 5 px window matches noisier points than an 11 px one.
    assert by_window[5].figures["roughness_m"] > by_window[11].figures["roughness_m"]


def test_cli_refuses_a_bad_space_key_in_one_line(tmp_path):
    (tmp_path / "space.yaml").write_text("matching.size: [1, 2]\n")
    result = subprocess.run([sys.executable, "-m", "stereo", "tune", str(QUICK), "--space",
                             str(tmp_path / "space.yaml"), "--out", str(tmp_path / "out")],
                            capture_output=True, text=True, timeout=120, cwd=ROOT, check=False)
    assert result.returncode == 2
    assert "matching.size: unknown key" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_successive_halving_drops_the_worse_points_after_the_first_pair(tuned, tmp_path):
    pair, out, _ = tuned
    second = Path(shutil.copytree(QUICK, tmp_path / "pairs" / "tr"))
    result = run_tune([pair, second], out.parent / "space.yaml", tmp_path / "out", objective="nmad", budget=5,
                      search="halving", workers=2)
    assert result.method == "halving"
    points = [t for t in result.trials if t.id != "base"]
    assert sum(t.pairs for t in points) <= 5  # the budget counts runs; the base is outside it
    survivors = [t for t in points if t.pairs == 2]
    dropped = [t for t in points if t.pairs == 1]
    assert len(survivors) == 2 and len(dropped) == 1
    assert result.best in survivors and result.trials.index(result.best) < result.trials.index(dropped[0])
    # What the first pair said: the survivors had the better objectives there.
    first = {t.id: t.records["tq"]["eval"]["nmad_m"] for t in points}
    assert max(first[t.id] for t in survivors) <= first[dropped[0].id]
