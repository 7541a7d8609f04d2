"""Error statistics of a DEM against known error samples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stereo.eval.metrics import dem_error_stats


def test_known_values():
    s = dem_error_stats([1.0, -1.0, 2.0, np.nan, 0.5, -3.0])
    e = np.array([1.0, -1.0, 2.0, 0.5, -3.0])
    assert s["count"] == 5
    assert s["bias_m"] == pytest.approx(-0.1)
    assert s["rmse_m"] == pytest.approx(math.sqrt(np.mean(e**2)))
    assert s["median_abs_m"] == pytest.approx(1.0)
    assert s["nmad_m"] == pytest.approx(1.4826 * np.median(np.abs(e - 0.5)))
    assert s["p90_abs_m"] == pytest.approx(np.percentile(np.abs(e), 90))
    assert s["within_1m_pct"] == pytest.approx(60.0)
    assert s["within_2m_pct"] == pytest.approx(80.0)


def test_nmad_estimates_sigma_and_ignores_blunders():
    rng = np.random.default_rng(0)
    e = rng.normal(0.3, 0.5, 100_000)
    e[:5_000] = rng.uniform(-50, 50, 5_000)  # 5 % blunders
    s = dem_error_stats(e.reshape(200, 500))
    assert s["nmad_m"] == pytest.approx(0.5, rel=0.08)
    assert s["rmse_m"] > 5.0  # the RMSE is not robust
    assert s["p99_abs_m"] > 10.0 and s["p90_abs_m"] < 1.5


def test_no_errors_give_nan_figures():
    s = dem_error_stats(np.full(4, np.nan))
    assert s["count"] == 0
    assert all(math.isnan(v) for k, v in s.items() if k != "count")
