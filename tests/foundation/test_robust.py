"""stereo.robust: the one robust-sigma helper (NMAD) of every stage."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.eval.metrics import NMAD_FACTOR as METRICS_FACTOR
from stereo.robust import NMAD_FACTOR, nmad, robust_sigma


def test_nmad_estimates_the_sigma_of_normal_errors_and_ignores_blunders():
    rng = np.random.default_rng(0)
    e = rng.normal(3.0, 0.5, 20_000)
    e[:400] = 100.0  # 2 % blunders
    assert nmad(e) == pytest.approx(0.5, rel=0.05)
    assert robust_sigma(rng.normal(0.0, 2.0, 20_000)) == pytest.approx(2.0, rel=0.05)


def test_nan_entries_are_ignored_and_the_factor_has_one_home():
    x = np.array([1.0, 2.0, 4.0, np.nan])
    assert nmad(x) == NMAD_FACTOR * 1.0
    assert robust_sigma(-x) == NMAD_FACTOR * 2.0
    assert METRICS_FACTOR is NMAD_FACTOR
