"""The experiment of 000 section 9 (tables (35) and (36)) on the two-house scene of scripts/invariant_tables.py."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from stereo.geometry.invariants import four_line_degeneracy, six_point_invariants

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "invariant_tables.py"


@pytest.fixture(scope="module")
def tables():
    spec = importlib.util.spec_from_file_location("invariant_tables", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses need the module registered
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


def true_lines(tables):
    X = np.hstack([tables.VERTICES, np.ones((len(tables.VERTICES), 1))])
    return np.array([[X[a - 1], X[b - 1]] for a, b in tables.EDGES.values()])


def test_scene_sets_are_as_designed(tables):
    # Exact scene: only line set S4 (three edges of one wall) is degenerate.
    L = true_lines(tables)
    letters = list(tables.EDGES)
    for name, chosen in tables.LINE_SETS.items():
        condition = four_line_degeneracy(L, subset=[letters.index(c) for c in chosen])
        assert (condition is not None) == (name == "S4"), (name, condition)
    X = np.hstack([tables.VERTICES, np.ones((len(tables.VERTICES), 1))])
    subsets = np.array([[v - 1 for v in chosen] for chosen in tables.POINT_SETS.values()])
    assert np.all(np.isfinite(six_point_invariants(X, subsets, tol=0.05)))


def test_tables_35_and_36_meet_the_target_with_half_pixel_noise(tables):
    # Seed 15: not among the seeds the line sets were chosen on (0-14).
    result = tables.run_experiment(seed=15, noise=0.5)
    assert result.point_table.shape == result.line_table.shape == (6, 6)
    assert result.degenerate_points == {}
    assert result.degenerate_lines == {"S4": "lines B, D and E lie in one plane"}
    assert tables.target_failures(result.point_table, list(tables.POINT_SETS), result.degenerate_points) == []
    assert tables.target_failures(result.line_table, list(tables.LINE_SETS), result.degenerate_lines) == []
    # The degenerate set's invariant is noise: its diagonal entry is not a match.
    assert result.line_table[3, 3] > tables.MATCH_DISTANCE


def test_noise_free_tables_have_a_zero_diagonal(tables):
    result = tables.run_experiment(seed=0, noise=0.0)
    assert np.diag(result.point_table).max() < 1e-6
    keep = [i for i in range(6) if i != 3]
    assert np.diag(result.line_table)[keep].max() < 1e-6
    assert set(result.degenerate_lines) == {"S4"}


def test_the_script_prints_both_tables_beside_the_paper(tables, capsys):
    assert tables.main(["--seed", "0"]) == 0
    out = capsys.readouterr().out
    assert "Table (35)" in out and "Table (36)" in out
    assert "0.0266" in out and "0.8903" in out  # the paper's (1, 1) of (35) and (4, 4) of (36)
    assert "degenerate line set S4: lines B, D and E lie in one plane" in out
