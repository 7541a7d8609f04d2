"""The report's rasters: images and maps as drawn, and their encoding.

Owns :func:`display_image` (an image shrunk and stretched for display),
:func:`decimate` (a grid thinned to a drawable size), the colour maps
(:func:`colour_lut`, :func:`apply_lut`), the shaded relief
(:func:`nearest_filled`, :func:`hillshade`, :func:`soft_light`) and
:func:`encode` (JPEG or PNG bytes). Everything is numpy and OpenCV: the
figures' text and lines are drawn as SVG (:mod:`stereo.report.svg`), so the
report never imports matplotlib, whose import and layout were most of the
report's build time (``scripts/bench_run.py`` gives it).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage

MAX_DISPLAY_PX = 640  # longest side of an image or DEM as drawn
# JPEG for photographs and continuous maps, whose grain PNG would keep losslessly (most of a report's
# size); PNG for maps of a few flat colours, which JPEG would smear.
JPEG_QUALITY = 60

# matplotlib's "terrain" colour map (its nodes, linear between them): the elevation colours readers
# of the earlier reports know.
_TERRAIN_NODES = (
    (0.00, (0.2, 0.2, 0.6)),
    (0.15, (0.0, 0.6, 1.0)),
    (0.25, (0.0, 0.8, 0.4)),
    (0.50, (1.0, 1.0, 0.6)),
    (0.75, (0.5, 0.36, 0.33)),
    (1.00, (1.0, 1.0, 1.0)),
)
# OpenCV's own tables of matplotlib's perceptually uniform maps.
_OPENCV_MAPS = {"magma": cv2.COLORMAP_MAGMA, "viridis": cv2.COLORMAP_VIRIDIS}


def display_image(image, max_px: int = MAX_DISPLAY_PX) -> np.ndarray:
    """``image`` scaled to ``[0, 1]`` between its 1st and 99th percentiles
    and shrunk (area averaging) so that its longest side is at most
    ``max_px``. A colour ``(H, W, C)`` image is averaged to grey; NaN
    becomes 0."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    scale = max(img.shape) / max_px
    if scale > 1:
        size = (max(1, round(img.shape[1] / scale)), max(1, round(img.shape[0] / scale)))
        img = cv2.resize(np.nan_to_num(img), size, interpolation=cv2.INTER_AREA)
    finite = np.isfinite(img)
    if not finite.any():
        return np.zeros(img.shape, np.float32)
    lo, hi = np.percentile(img[finite], [1.0, 99.0])
    out = (img - lo) / (hi - lo) if hi > lo else img - lo
    return np.clip(np.nan_to_num(out), 0.0, 1.0)


def decimate(grid: np.ndarray, max_px: int = MAX_DISPLAY_PX) -> tuple[np.ndarray, int]:
    """Every ``step``-th cell of ``grid`` in both directions, ``step`` the
    smallest that leaves at most ``max_px`` cells a side: ``(cells, step)``.
    Cells are kept, not averaged, so that a count stays a count and a hole
    stays a hole."""
    step = max(1, math.ceil(max(np.shape(grid)) / max_px))
    return np.asarray(grid, dtype=np.float64)[::step, ::step], step


def colour_lut(name: str) -> np.ndarray:
    """The ``(256, 3)`` uint8 RGB table of the colour map ``name``
    (``terrain``, ``magma`` or ``viridis``)."""
    if name == "terrain":
        at = np.linspace(0.0, 1.0, 256)
        nodes = np.array([n for n, _ in _TERRAIN_NODES])
        rgb = np.array([c for _, c in _TERRAIN_NODES])
        table = np.column_stack([np.interp(at, nodes, rgb[:, k]) for k in range(3)])
        return np.round(255 * table).astype(np.uint8)
    bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], _OPENCV_MAPS[name])
    return np.ascontiguousarray(bgr[:, 0, ::-1])


def apply_lut(values: np.ndarray, lo: float, hi: float, lut: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 colours of ``values`` through ``lut``, ``lo`` the
    first entry and ``hi`` the last (clipped beyond; NaN takes the first)."""
    span = hi - lo if hi > lo else 1.0
    index = np.clip(np.nan_to_num((np.asarray(values, dtype=np.float64) - lo) / span * 255.0), 0, 255)
    return lut[np.round(index).astype(np.intp)]


def nearest_filled(dem: np.ndarray) -> np.ndarray:
    """``dem`` with each NaN replaced by its nearest valid cell, so that the
    hillshade has no false cliffs at the data's edge."""
    empty = ~np.isfinite(dem)
    if not empty.any():
        return dem
    idx = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
    return dem[tuple(idx)]


def hillshade(dem: np.ndarray, cell: float, exaggeration: float = 1.0, azimuth_deg: float = 315.0,
              altitude_deg: float = 45.0) -> np.ndarray:
    """The illumination in ``[0, 1]`` of the surface ``dem`` (rows from north
    to south, cells ``cell`` metres, heights times ``exaggeration``) lit from
    ``azimuth_deg`` (clockwise from north) at ``altitude_deg``: the cosine of
    the angle between each cell's normal and the light, stretched to the
    grid's full range, as matplotlib's ``LightSource.hillshade`` does."""
    e_dy, e_dx = np.gradient(exaggeration * dem, -cell, cell)  # rows run south: northing falls
    az, alt = math.radians(90.0 - azimuth_deg), math.radians(altitude_deg)
    light = (math.cos(az) * math.cos(alt), math.sin(az) * math.cos(alt), math.sin(alt))
    intensity = (-e_dx * light[0] - e_dy * light[1] + light[2]) / np.sqrt(e_dx ** 2 + e_dy ** 2 + 1.0)
    lo, hi = float(intensity.min()), float(intensity.max())
    if hi - lo > 1e-6:
        intensity = (intensity - lo) / (hi - lo)
    return np.clip(intensity, 0.0, 1.0)


def soft_light(rgb: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """``rgb`` (``(H, W, 3)`` in ``[0, 1]``) soft-light blended with
    ``intensity`` (``(H, W)`` in ``[0, 1]``), the "pegtop" formula
    ``2 I c + (1 - 2 I) c^2`` that matplotlib's ``blend_mode="soft"`` uses."""
    i = intensity[..., None]
    return 2.0 * i * rgb + (1.0 - 2.0 * i) * rgb ** 2


def encode(image: np.ndarray, kind: str = "jpeg") -> bytes:
    """``image`` (``(H, W)`` grey or ``(H, W, 3)`` RGB, uint8) as JPEG (at
    :data:`JPEG_QUALITY`) or PNG bytes."""
    arr = np.ascontiguousarray(image[..., ::-1] if image.ndim == 3 else image)  # OpenCV writes BGR
    if kind == "jpeg":
        _, data = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    else:
        _, data = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    return data.tobytes()
