"""Scoring a DEM against truth: ``stereo eval`` and the library behind it.

:mod:`stereo.eval.metrics` holds the pure statistics of elevation errors,
:mod:`stereo.eval.score` the resampling, the visibility of truth cells and
the scoring of an output folder against a pair.
"""

from stereo.eval.metrics import dem_error_stats
from stereo.eval.score import RESULT_KEYS, epipolar_rms, resample_to_grid, score_dem, visible_cells

__all__ = ["RESULT_KEYS", "dem_error_stats", "epipolar_rms", "resample_to_grid", "score_dem", "visible_cells"]
