"""Gaussian image pyramids and radiometric normalisation (002 section 2).

Level 0 is the full image; each level halves the previous by Gaussian
smoothing and subsampling (``cv2.pyrDown``), so that the centre of pixel ``i``
of level ``l + 1`` is the centre of pixel ``2 i`` of level ``l``: a point
``(u, v)`` of level 0 is ``(u, v) / 2**l`` at level ``l``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stereo.errors import InputError

# The stretch's tail, and the share of pixels at the largest value beyond
# which they are taken as clipped.
CLIPPED_SHARE = 0.005


@dataclass(frozen=True)
class Radiometry:
    """An image's stretch and clipping, decided once for the whole image so
    that windows of it read apart (:mod:`stereo.match.tiled`) are normalised
    alike: grey values ``lo`` and ``hi`` map to 0 and 1, and ``clipped``
    (None: nothing) is the largest value, taken as no data as
    :func:`valid_mask` takes it."""

    lo: float
    hi: float
    clipped: float | None = None

    @classmethod
    def of(cls, values: np.ndarray) -> Radiometry:
        """The radiometry of an image's grey values ``values`` (any shape,
        the whole image or a regular sample of it; 0 = no data), as
        :func:`valid_mask` and :func:`normalize_radiometry` decide it."""
        values = np.asarray(values, dtype=np.float32).ravel()
        values = values[values != 0]
        if values.size == 0:
            raise InputError("image: has no valid (non-zero) pixels")
        top = values.max()
        clipped = np.count_nonzero(values == top) > CLIPPED_SHARE * values.size
        if clipped:
            values = values[values != top]
        lo, hi = np.percentile(values, [0.5, 99.5]) if values.size else (top, top)
        if not hi > lo:
            hi = lo + 1.0
        return cls(float(lo), float(hi), float(top) if clipped else None)

    def mask(self, image: np.ndarray) -> np.ndarray:
        """Pixels of ``image`` (a window of the image) that see something."""
        image = np.asarray(image)
        valid = image != 0
        if self.clipped is not None:
            valid &= image != np.float32(self.clipped)
        return valid

    def normalize(self, image: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        """``image`` mapped to about [0, 1], float32; pixels outside ``valid``
        take the value a zero, no data, takes."""
        image = np.asarray(image, dtype=np.float32)
        lo, span = np.float32(self.lo), np.float32(self.hi - self.lo)
        out = (image - lo) / span
        if valid is not None:
            out[~valid] = (np.float32(0.0) - lo) / span
        return out


def normalize_radiometry(image: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Grey values mapped to about [0, 1] by the 0.5 and 99.5 percentiles of
    the valid pixels, as float32.

    Correlation is invariant to gain and offset, but 16-bit (or 12-bit) data
    must be brought to one range so that thresholds on texture mean the same
    for every input. Pixels outside ``valid`` (clipped ones, see
    :func:`valid_mask`) take the value a zero, no data, takes.
    """
    image = np.asarray(image, dtype=np.float32)
    if image.ndim != 2:
        raise InputError(f"image: expected a 2-D grey image, got shape {image.shape}")
    values = image[valid] if valid is not None else image.ravel()
    if values.size == 0:
        raise InputError("image: has no valid (non-zero) pixels")
    lo, hi = np.percentile(values, [0.5, 99.5])
    if not hi > lo:
        hi = lo + 1.0
    return Radiometry(float(lo), float(hi)).normalize(image, valid)


def valid_mask(image: np.ndarray) -> np.ndarray:
    """Pixels that see something: the contract's renderers write 0 where no
    terrain is seen, and satellite crops pad with 0. Pixels clipped at the
    image's largest value are no data too when there are more of them than
    the stretch's upper tail (:func:`normalize_radiometry`): a saturated
    border or area (65535 around 12-bit data) has no texture, and kept, it
    would set the stretch by itself and squeeze the texture into a sliver of
    the range."""
    image = np.asarray(image)
    valid = image != 0
    if valid.any():
        top = image[valid].max()
        clipped = valid & (image == top)
        if np.count_nonzero(clipped) > CLIPPED_SHARE * np.count_nonzero(valid):
            valid &= ~clipped
    return valid


def pyramid_depth(shape: tuple[int, int], min_size: int) -> int:
    """Number of levels: the coarsest is the last whose short side is >= ``min_size``."""
    levels = 1
    while min(shape) / 2**levels >= min_size:
        levels += 1
    return levels


def build_pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """``levels`` images, level 0 first, each half the size of the one before."""
    pyramid = [np.asarray(image, dtype=np.float32)]
    for _ in range(levels - 1):
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    return pyramid


def mask_pyramid(mask: np.ndarray, levels: int) -> list[np.ndarray]:
    """Validity masks per level: a coarse pixel is valid when all the fine
    pixels under its smoothing kernel are (no zero padding leaks into it)."""
    masks = [np.asarray(mask, dtype=bool)]
    for _ in range(levels - 1):
        shrunk = cv2.erode(masks[-1].astype(np.uint8), np.ones((5, 5), np.uint8))
        masks.append(cv2.resize(shrunk, ((masks[-1].shape[1] + 1) // 2, (masks[-1].shape[0] + 1) // 2),
                                interpolation=cv2.INTER_NEAREST).astype(bool))
    return masks


def level_scale(level: int) -> np.ndarray:
    """The 3x3 matrix taking level-0 pixel coordinates to level ``level``."""
    s = 0.5**level
    return np.diag([s, s, 1.0])
