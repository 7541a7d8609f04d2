"""From rendered radiance to stored pixel values: the sensor of each view.

Owns :class:`Radiometry` (gain, offset, gamma, point spread function and
noise of one view), :func:`random_radiometry` (views that differ as two
real exposures do) and :func:`expose` (the image in storage units, 0 where a
pixel sees no terrain and at least 1 everywhere else).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from stereo.errors import ConfigError

# Widest point spread function (random_radiometry draws at most 0.65 px) and
# the rows of halo a strip needs for it: OpenCV's Gaussian kernel for sigma s
# reaches round(4 s) pixels from its centre.
MAX_PSF_SIGMA = 1.5
PSF_HALO = 8


@dataclass(frozen=True)
class Radiometry:
    """``signal = offset + gain * blur(radiance)**gamma`` plus noise.

    Attributes
    ----------
    gain, offset, gamma : float
        Response to radiance in [0, 1] (output as a fraction of full scale).
    psf_sigma : float
        Standard deviation of the Gaussian point spread function, pixels.
    read_noise : float
        Standard deviation of the signal-independent noise, fraction of full scale.
    shot_noise : float
        Noise deviation at full signal; it grows with the square root of the signal.
    """

    gain: float
    offset: float
    gamma: float
    psf_sigma: float
    read_noise: float
    shot_noise: float

    def as_dict(self) -> dict:
        return asdict(self)


def random_radiometry(rng: np.random.Generator) -> Radiometry:
    """Gain 0.75-1.15, offset 0-0.08, gamma 0.8-1.25, PSF 0.45-0.65 px,
    noise about 0.3 % plus 0.6 % at full signal."""
    return Radiometry(
        gain=float(rng.uniform(0.75, 1.15)),
        offset=float(rng.uniform(0.0, 0.08)),
        gamma=float(rng.uniform(0.8, 1.25)),
        psf_sigma=float(rng.uniform(0.45, 0.65)),
        read_noise=0.003,
        shot_noise=0.006,
    )


def expose(radiance: np.ndarray, radiometry: Radiometry, rng: np.random.Generator, bits: int) -> np.ndarray:
    """The stored image of a rendered ``radiance`` (``(H, W)``, NaN where no
    terrain is seen): :func:`expose_rows` of the whole image."""
    return expose_rows(radiance, radiometry, rng, bits)


def expose_rows(radiance: np.ndarray, radiometry: Radiometry, rng: np.random.Generator, bits: int,
                top: int = 0, bottom: int = 0) -> np.ndarray:
    """The stored rows of a strip of rendered ``radiance`` (``(H, W)``, NaN
    where no terrain is seen) that carries ``top`` and ``bottom`` rows of halo
    (other rows of the image, or none at the image's edges).

    The point spread function is a normalised convolution over the seen
    pixels only, so that the edge of the terrain is not darkened by the
    empty pixels around it. Values are ``1 .. 2**bits - 1`` on terrain and 0
    elsewhere (uint8 or uint16), ``(H - top - bottom, W)``. The noise is drawn
    for the rows returned only, in row order: strips exposed in order from
    one generator give the image :func:`expose` gives, as long as each halo
    covers the blur's reach (:data:`PSF_HALO`).
    """
    if bits not in (8, 16):
        raise ConfigError(f"bits: expected 8 or 16, got {bits!r}")
    if radiometry.psf_sigma > MAX_PSF_SIGMA:
        raise ConfigError(f"psf_sigma: expected at most {MAX_PSF_SIGMA} px, got {radiometry.psf_sigma!r}")
    seen = np.isfinite(radiance)
    weight = seen.astype(np.float32)
    value = np.where(seen, radiance, 0.0).astype(np.float32)
    s = radiometry.psf_sigma
    blurred = cv2.GaussianBlur(value, (0, 0), s) / np.maximum(cv2.GaussianBlur(weight, (0, 0), s), 1e-6)
    rows = slice(top, blurred.shape[0] - bottom)
    blurred, seen = blurred[rows], seen[rows]
    signal = radiometry.offset + radiometry.gain * np.clip(blurred, 0.0, 1.0) ** radiometry.gamma
    sigma = np.sqrt(radiometry.read_noise**2 + radiometry.shot_noise**2 * np.clip(signal, 0.0, None))
    noisy = signal + sigma * rng.standard_normal(signal.shape).astype(np.float32)
    top_value = 2**bits - 1
    dn = np.clip(np.rint(1 + noisy * (top_value - 1)), 1, top_value)
    return np.where(seen, dn, 0).astype(np.uint8 if bits == 8 else np.uint16)
