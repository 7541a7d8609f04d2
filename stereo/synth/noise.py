"""Band-limited random fields: the building block of terrain and texture.

Owns :func:`band_noise` (one octave: white noise on a coarse lattice, smoothed
and interpolated up to the grid, so that its energy sits near one wavelength)
and :func:`fractal_noise` (a weighted sum of octaves). Every field is a
deterministic function of the random generator passed in.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from stereo.errors import InputError

# Lattice nodes per wavelength: white noise on a lattice of spacing
# wavelength / 4, smoothed by a one-node Gaussian, has its spectral peak near
# the wavelength and little energy at half of it.
_NODES_PER_WAVELENGTH = 4
_MARGIN_NODES = 3
_COARSE_WAVELENGTH = 32.0
_COARSE_STEP = 4


def band_noise(rng: np.random.Generator, shape: tuple[int, int], wavelength: float) -> np.ndarray:
    """One octave of smooth noise, zero mean and unit standard deviation.

    Parameters
    ----------
    rng : numpy Generator
    shape : (rows, cols)
        Output grid.
    wavelength : float
        Dominant wavelength in grid cells (>= 2).

    Returns
    -------
    (rows, cols) float32 array
    """
    rows, cols = shape
    spacing = max(float(wavelength) / _NODES_PER_WAVELENGTH, 0.5)
    n_r = math.ceil(rows / spacing) + 2 * _MARGIN_NODES
    n_c = math.ceil(cols / spacing) + 2 * _MARGIN_NODES
    lattice = rng.standard_normal((n_r, n_c)).astype(np.float32)
    lattice = cv2.GaussianBlur(lattice, (0, 0), 1.0, borderType=cv2.BORDER_REFLECT)
    if spacing <= 1.0:
        field = lattice[_MARGIN_NODES: _MARGIN_NODES + rows, _MARGIN_NODES: _MARGIN_NODES + cols]
    else:
        # cv2.resize maps output pixel centres onto the lattice uniformly; the margin keeps
        # the replicated lattice border out of the cropped field.
        up = cv2.resize(lattice, (round(n_c * spacing), round(n_r * spacing)), interpolation=cv2.INTER_CUBIC)
        off = round(_MARGIN_NODES * spacing)
        field = up[off: off + rows, off: off + cols]
    field = np.ascontiguousarray(field, dtype=np.float32)
    # Statistics of a field that varies over `wavelength` cells: every fourth cell is plenty.
    sample = field[::4, ::4]
    std = float(sample.std())
    return (field - np.float32(sample.mean())) / np.float32(std if std > 0 else 1.0)


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], wavelengths, amplitudes) -> np.ndarray:
    """``sum_k amplitudes[k] * band_noise(wavelengths[k])``, ``(rows, cols)`` float32.

    Octaves of wavelength >= ``_COARSE_WAVELENGTH`` cells are summed on a grid
    ``_COARSE_STEP`` times coarser (recursively) and interpolated once: they
    hold no detail that the coarse grid misses, and the full grid is the
    expensive one.
    """
    wavelengths = np.asarray(wavelengths, dtype=float)
    amplitudes = np.asarray(amplitudes, dtype=float)
    if wavelengths.shape != amplitudes.shape:
        raise InputError(f"fractal_noise: {wavelengths.size} wavelengths but {amplitudes.size} amplitudes")
    long = wavelengths >= _COARSE_WAVELENGTH
    rows, cols = shape
    if long.any() and min(shape) > 4 * _COARSE_STEP:
        coarse_shape = (rows // _COARSE_STEP + 2, cols // _COARSE_STEP + 2)
        coarse = fractal_noise(rng, coarse_shape, wavelengths[long] / _COARSE_STEP, amplitudes[long])
        up = cv2.resize(coarse, (coarse_shape[1] * _COARSE_STEP, coarse_shape[0] * _COARSE_STEP),
                        interpolation=cv2.INTER_CUBIC)
        total = np.ascontiguousarray(up[:rows, :cols])
        wavelengths, amplitudes = wavelengths[~long], amplitudes[~long]
    else:
        total = np.zeros(shape, dtype=np.float32)
    for wavelength, amplitude in zip(wavelengths, amplitudes, strict=True):
        total += np.float32(amplitude) * band_noise(rng, shape, wavelength)
    return total


def octaves(longest: float, shortest: float, ratio: float = 2.0) -> np.ndarray:
    """Wavelengths ``longest, longest / ratio, ...`` down to ``shortest``."""
    count = max(1, int(math.floor(math.log(longest / shortest, ratio))) + 1)
    return longest / ratio ** np.arange(count)


def smoothstep(x: np.ndarray) -> np.ndarray:
    """``3 t^2 - 2 t^3`` of ``t = clip(x, 0, 1)``: a soft 0-to-1 transition."""
    t = np.clip(x, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)
