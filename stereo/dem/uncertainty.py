"""The DEM's error layer: each cell's predicted height uncertainty (1 sigma, metres).

Owns :func:`error_layer`. A cell's elevation errs for reasons the run can
see, each a term of the variance (:func:`error_terms`, :func:`combine`):

* the matches' precision: each point's height uncertainty
  (:func:`stereo.recon.points.height_sigma`: the correlation peak's
  precision along the epipolar line, through the cameras into height), its
  median over the cell, its mean square over the :data:`WINDOW`-cell square
  around it (the median filter's reach), times :data:`PRECISION_SCALE`;
* the spread of the points around the surface: the RMS residual of the
  cells' median heights from a plane fitted to those of the same square (a
  plane, so that a slope is no error; a step, a ridge or a false match is),
  times :data:`SPREAD_SCALE`;
* the slope (rise per cell of that plane), times :data:`SLOPE_SCALE`: on a
  slope a cell's points lie anywhere in it, and a match's error moves its
  point sideways as well as up;
* for a filled cell, the distance to measured data: the interpolation errs
  more the farther it reaches, by :data:`GROWTH_STEP` per cell of distance
  of the height range over the :data:`STEP_WINDOW`-cell square around it
  (the step the fill may cross, wide enough to span the holes it fills
  beside the data; the fitted likelihood is best there among 3 to 13 cells);
  the other terms are those of the nearest measured cell;
* the orientation: the GCPs' residual (px) through the cameras into height
  (the points' median height per pixel along the epipolar lines), times
  :data:`ORIENTATION_SCALE`, the same on every cell: the ground control's
  noise shifts and tilts the whole model (one draw a run).

Each constant is fitted by maximum likelihood (Gaussian errors of the
predicted sigmas) on the cells of several synthetic scenes of ``stereo
synth`` (hills, urban, mountain; three seeds each, with other angles, scales
and base-to-height ratios) against their truth, and checked on others:
``scripts/bench_error.py --fit`` fits them, ``scripts/bench_error.py`` gives
the shares within 1, 2 and 3 sigmas and the rank correlation (figures in
BENCHMARKS.md). The errors have heavier tails than a Gaussian (a cell on
the wrong side of a step errs by the step), so the fitted sigmas cover more
than 68 % of the cells within one sigma and fewer than 99.7 % within three.
"""

from __future__ import annotations

import cv2
import numpy as np

# The square (cells) over which the precision, spread and slope are taken, and that of the step.
WINDOW = 5
STEP_WINDOW = 9
# The fitted constants (see the module docstring; scripts/bench_error.py --fit).
PRECISION_SCALE = 0.52
SPREAD_SCALE = 0.742
SLOPE_SCALE = 0.843
GROWTH_STEP = 0.0693
ORIENTATION_SCALE = 0.351

CONSTANTS = ("PRECISION_SCALE", "SPREAD_SCALE", "SLOPE_SCALE", "GROWTH_STEP", "ORIENTATION_SCALE")


def _window_sums(values: np.ndarray, kernels: list[np.ndarray]) -> list[np.ndarray]:
    """``values`` correlated with each kernel (zero outside the grid)."""
    return [cv2.filter2D(values, cv2.CV_64F, k, borderType=cv2.BORDER_CONSTANT) for k in kernels]


def local_planes(z: np.ndarray, window: int = WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """The RMS residual and the slope (rise per cell) of the plane fitted by
    least squares to the finite cells of ``z`` in the ``window``-square
    around each cell; NaN where fewer than four cells are finite or they lie
    on a line.

    All cells at once from window sums of the moments (OpenCV's
    ``filter2D`` with the kernels 1, dx, dy, dx^2, dx dy, dy^2) and the
    normal equations solved by their adjugate; heights taken relative to
    their mean so that the sums keep their digits."""
    valid = np.isfinite(z)
    ref = float(np.mean(z[valid])) if valid.any() else 0.0
    zz = np.where(valid, z - ref, 0.0).astype(np.float64)
    w = valid.astype(np.float64)
    half = window // 2
    dv, du = np.mgrid[-half:half + 1, -half:half + 1].astype(np.float64)
    one = np.ones_like(du)
    n, su, sv, suu, suv, svv = _window_sums(w, [one, du, dv, du * du, du * dv, dv * dv])
    sz, suz, svz = _window_sums(zz, [one, du, dv])
    (szz,) = _window_sums(zz * zz, [one])
    # The adjugate of the symmetric normal matrix [[n, su, sv], [su, suu, suv], [sv, suv, svv]].
    c00, c01, c02 = suu * svv - suv * suv, sv * suv - su * svv, su * suv - suu * sv
    c11, c12, c22 = n * svv - sv * sv, su * sv - n * suv, n * suu - su * su
    det = n * c00 + su * c01 + sv * c02
    well = (n >= 4) & (det > 1e-9 * np.maximum(n * suu * svv, 1e-12))
    with np.errstate(invalid="ignore", divide="ignore"):
        inverse_det = np.where(well, 1.0 / det, 0.0)
    b0 = (c00 * sz + c01 * suz + c02 * svz) * inverse_det
    b1 = (c01 * sz + c11 * suz + c12 * svz) * inverse_det
    b2 = (c02 * sz + c12 * suz + c22 * svz) * inverse_det
    rss = szz - (b0 * sz + b1 * suz + b2 * svz)
    residual = np.sqrt(np.maximum(rss, 0.0) / np.maximum(n - 3, 1))
    slope = np.hypot(b1, b2)
    residual[~well] = np.nan
    slope[~well] = np.nan
    return residual, slope


def _box_mean(values: np.ndarray, window: int) -> np.ndarray:
    """NaN-aware mean over the ``window``-square (NaN where none is finite)."""
    valid = np.isfinite(values)
    kernel = (window, window)
    total = cv2.boxFilter(np.where(valid, values, 0.0), cv2.CV_64F, kernel, normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(valid.astype(np.float64), cv2.CV_64F, kernel, normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def _nearest(values: np.ndarray, source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``values`` at the nearest cell of ``source`` (bool), and the distance
    to it in cells (OpenCV's labelled distance transform, as the fill's)."""
    distance, label = cv2.distanceTransformWithLabels((~source).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                                      labelType=cv2.DIST_LABEL_PIXEL)
    value_of = np.full(int(label.max()) + 1, np.nan)
    value_of[label[source]] = values[source]
    return value_of[label], distance.astype(np.float64)


def error_terms(raw: np.ndarray, point_sigma: np.ndarray, orientation: float = 0.0,
                window: int = WINDOW) -> dict[str, np.ndarray]:
    """The error layer's terms before their constants, on every cell.

    ``raw`` (H, W) the cells' median heights (NaN: no point), ``point_sigma``
    (H, W) the cells' median point sigma (m; NaN where unknown), ``orientation``
    the GCPs' residual in height (m). Returns ``precision`` (m), ``spread``
    (m), ``slope`` (m per cell), each the nearest measured cell's where a
    cell has none, ``step`` (m, the range of the heights over the
    :data:`STEP_WINDOW` square, the empty cells taking their nearest measured
    one's), ``distance`` (cells to
    the nearest measured cell, 0 on them) and ``orientation`` (m)."""
    measured = np.isfinite(raw)
    precision = np.sqrt(_box_mean(np.square(point_sigma), window))
    spread, slope = local_planes(raw, window)
    source = measured & np.isfinite(spread)
    if not source.any():
        source = measured
    out = {}
    for name, values in (("precision", precision), ("spread", spread), ("slope", slope)):
        out[name], _ = _nearest(np.nan_to_num(values), source)
    nearest, distance = _nearest(raw, measured)
    nearest = (nearest - float(np.mean(raw[measured]))).astype(np.float32)
    square = np.ones((STEP_WINDOW, STEP_WINDOW), np.uint8)
    out["step"] = (cv2.dilate(nearest, square) - cv2.erode(nearest, square)).astype(np.float64)
    out["distance"] = np.where(measured, 0.0, distance)
    out["orientation"] = np.full(raw.shape, float(orientation))
    return out


def combine(terms: dict[str, np.ndarray], constants: dict[str, float] | None = None) -> np.ndarray:
    """The 1-sigma height uncertainty (m) of every cell from :func:`error_terms`
    with the module's constants (or ``constants``, by name, to fit them)."""
    c = {name: globals()[name] for name in CONSTANTS}
    c.update(constants or {})
    variance = (np.square(c["PRECISION_SCALE"] * terms["precision"]) + np.square(c["SPREAD_SCALE"] * terms["spread"])
                + np.square(c["SLOPE_SCALE"] * terms["slope"])
                + np.square(c["GROWTH_STEP"] * terms["distance"] * terms["step"])
                + np.square(c["ORIENTATION_SCALE"] * terms["orientation"]))
    return np.sqrt(variance)


def error_layer(raw: np.ndarray, point_sigma: np.ndarray, valid: np.ndarray, orientation: float = 0.0) -> np.ndarray:
    """(H, W) float32 predicted 1-sigma height uncertainty of each cell of
    the DEM (metres), NaN where ``valid`` (the DEM has an elevation) is
    false; ``raw``, ``point_sigma`` and ``orientation`` as for
    :func:`error_terms`."""
    if not np.isfinite(raw).any():
        return np.full(raw.shape, np.nan, np.float32)
    sigma = combine(error_terms(raw, point_sigma, orientation))
    return np.where(valid, sigma, np.nan).astype(np.float32)
