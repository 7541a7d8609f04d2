"""stereo: stereo without camera models.

A STEREOSYS-style photogrammetry pipeline after Hartley, Gupta and Chang,
"Stereo Without Camera Models" (the papers are cited as 000, 001 and 002,
see ``../shared/README.md``): hierarchical area-correlation matching of two or
three uncalibrated images, projective reconstruction, absolute orientation
from ground control points and a terrain elevation grid.

Conventions (followed by every module; nowhere else repeated in full)
---------------------------------------------------------------------
* Image points are ``(N, 2)`` float arrays of ``(u, v) = (column, row)`` in
  pixels; ``(0, 0)`` is the centre of the top-left pixel.
* Homogeneous image points are ``(N, 3)``, homogeneous space points ``(N, 4)``.
* ``Q`` (the fundamental, or in the papers' words "essential", matrix) maps the
  first image to the second: ``u'^T Q u = 0`` and ``Q u`` is the epipolar line
  of ``u`` in the second image, a line ``(a, b, c)`` meaning ``a u + b v + c = 0``.
* ``M_I`` maps the first image to the second: ``u' ~ M_I u``.
* Cameras are ``3x4`` matrices ``P`` with ``u ~ P X``; ``P1 = (I | 0)`` in a
  projective reconstruction.
* ``H`` (``4x4``) is the absolute transform of 002 section 2.5: the absolute
  cameras are ``P_i H`` and a reconstructed point ``x`` maps to the world as
  ``H^-1 x``.
* World coordinates ``x, y, z`` are easting, northing and elevation in one
  metric CRS (UTM or a local metric frame).
* Every estimator normalises its inputs (centroid to the origin, mean distance
  ``sqrt(2)`` for image points and ``sqrt(3)`` for world points) and undoes it.
* Every failure the user can cause raises a subclass of :class:`StereoError`.
"""

from stereo.errors import (
    ConfigError,
    DegenerateError,
    InputError,
    InputFileError,
    NotEnoughMatchesError,
    StereoError,
)

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "DegenerateError",
    "InputError",
    "InputFileError",
    "NotEnoughMatchesError",
    "StereoError",
    "__version__",
]
