"""Robust scale: the standard deviation of normally distributed values that a
few blunders do not move.

Owns :data:`NMAD_FACTOR` and the two estimates built on it: :func:`robust_sigma`
for residuals whose centre is zero (distances, reprojection errors) and
:func:`nmad` for values about their own median (height errors). Imports only
numpy, so every stage can use it.
"""

from __future__ import annotations

import numpy as np

# The normalised median absolute deviation: 1.4826 MAD estimates the standard
# deviation of normally distributed errors, and ignores blunders.
NMAD_FACTOR = 1.4826


def robust_sigma(residuals) -> float:
    """``NMAD_FACTOR median |r|`` of ``residuals`` (any shape) about zero; NaN entries are ignored."""
    return float(NMAD_FACTOR * np.nanmedian(np.abs(residuals)))


def nmad(values) -> float:
    """``NMAD_FACTOR median |x - median x|`` of ``values`` (any shape); NaN entries are ignored."""
    values = np.asarray(values)
    return robust_sigma(values - np.nanmedian(values))
