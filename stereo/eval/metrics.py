"""Statistics of elevation errors: the figures a DEM is judged by.

Owns :func:`dem_error_stats`, pure statistics over an array of errors
(DEM minus reference, metres), NaN entries ignored.
"""

from __future__ import annotations

import math

import numpy as np

from stereo.robust import NMAD_FACTOR, nmad  # noqa: F401 (NMAD_FACTOR re-exported)

STAT_KEYS = (
    "count",
    "bias_m",
    "rmse_m",
    "median_abs_m",
    "nmad_m",
    "p90_abs_m",
    "p99_abs_m",
    "within_1m_pct",
    "within_2m_pct",
)


def dem_error_stats(errors) -> dict:
    """Statistics of ``errors`` (any shape, metres; NaN entries ignored).

    Returns
    -------
    dict
        ``count`` (finite errors), ``bias_m`` (mean), ``rmse_m``,
        ``median_abs_m``, ``nmad_m`` (``1.4826 median |e - median e|``),
        ``p90_abs_m``, ``p99_abs_m`` (percentiles of ``|e|``),
        ``within_1m_pct``, ``within_2m_pct`` (percent of ``|e| <= 1 m``,
        ``2 m``). With no finite error every figure but ``count`` is NaN.
    """
    e = np.asarray(errors, dtype=float).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {key: (0 if key == "count" else math.nan) for key in STAT_KEYS}
    a = np.abs(e)
    p90, p99 = np.percentile(a, [90.0, 99.0])
    return {
        "count": int(e.size),
        "bias_m": float(e.mean()),
        "rmse_m": float(np.sqrt(np.mean(e * e))),
        "median_abs_m": float(np.median(a)),
        "nmad_m": nmad(e),
        "p90_abs_m": float(p90),
        "p99_abs_m": float(p99),
        "within_1m_pct": float(100.0 * np.mean(a <= 1.0)),
        "within_2m_pct": float(100.0 * np.mean(a <= 2.0)),
    }
