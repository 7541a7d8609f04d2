"""Point clouds as LAS 1.4 / LAZ files (``points.laz``), through laspy.

Owns the LAS layout of the output folder: point format 6, coordinates as
int32 counts of :data:`SCALE_M` (millimetres) from an offset at the floor of
the cloud's minimum, so UTM-sized coordinates keep their precision (a
float32 northing would not; see :mod:`stereo.io.ply`); ``intensity`` the
grey value of the image the point was seen in, as uint16
(:func:`intensity_from_grey`); every extra per-point field (``score``,
``sigma``, ...) a named float32 extra-bytes dimension; the CRS, when
there is one, as a WKT VLR (LAS 1.4 format 6 holds no GeoTIFF keys). A path
ending in ``.laz`` is compressed (LASzip, by laspy's ``lazrs`` backend).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stereo.errors import InputError, InputFileError
from stereo.io.ply import float_fields

# Coordinate resolution of the file (m): a millimetre, far below a DEM cell.
SCALE_M = 0.001
POINT_FORMAT = 6
_INT32_MAX = np.iinfo(np.int32).max


def intensity_from_grey(grey, bits: int) -> np.ndarray:
    """``(N,)`` uint16 intensities of grey values in storage units.

    LAS intensities span 16 bits: 8-bit grey values are scaled by 256 (the
    top 8 bits), 16-bit ones kept as they are. NaN (no grey value) gives 0.
    """
    if bits not in (8, 16):
        raise InputError(f"intensity_from_grey: bits must be 8 or 16, got {bits!r}")
    g = np.asarray(grey, dtype=np.float64)
    g = np.rint(np.clip(np.nan_to_num(g, nan=0.0), 0, 2**bits - 1))
    return (g * (256 if bits == 8 else 1)).astype(np.uint16)


def _offsets(pts: np.ndarray) -> np.ndarray:
    """The floor of each coordinate's minimum, checked so that every point
    fits the int32 counts of :data:`SCALE_M`."""
    if len(pts) == 0:
        return np.zeros(3)
    offsets = np.floor(pts.min(axis=0))
    span = (pts.max(axis=0) - offsets) / SCALE_M
    if np.any(span > _INT32_MAX):
        raise InputError(f"write_las: the cloud spans {np.max(span) * SCALE_M:.0f} m along one axis, more than a LAS "
                         f"file at {SCALE_M} m holds ({_INT32_MAX * SCALE_M:.0f} m)")
    return offsets


def write_las(path, xyz, *, intensity, extra: dict[str, np.ndarray], crs_wkt: str | None) -> Path:
    """Write points as LAS 1.4, point format 6 (LAZ when ``path`` ends in ``.laz``).

    Parameters
    ----------
    path : path-like
        Output file; its folder must exist.
    xyz : (N, 3) array
        World coordinates (m), finite; stored to :data:`SCALE_M`.
    intensity : (N,) uint16 array
        Per-point intensity (:func:`intensity_from_grey`).
    extra : dict of (N,) arrays
        Per-point fields stored as float32 extra-bytes dimensions under their
        names (identifiers other than LAS's own dimension names).
    crs_wkt : str or None
        The CRS as OGC WKT (:func:`stereo.io.crs.crs_wkt`); ``None`` for a
        local frame (no CRS record).

    Raises :class:`InputError` for bad arrays or a bad WKT, and
    :class:`InputFileError` naming ``path`` when it cannot be written.
    """
    import laspy
    import pyproj
    from laspy.vlrs.known import WktCoordinateSystemVlr

    path = Path(path)
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"write_las: xyz: expected an (N, 3) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError(f"write_las: xyz: expected finite coordinates, got {np.count_nonzero(~np.isfinite(pts))} "
                         "non-finite values")
    level = np.asarray(intensity)
    if level.shape != (len(pts),) or level.dtype != np.uint16:
        raise InputError(f"write_las: intensity: expected a ({len(pts)},) uint16 array, got {level.dtype} "
                         f"{level.shape}")
    header = laspy.LasHeader(point_format=POINT_FORMAT, version="1.4")
    columns = float_fields("write_las", extra, len(pts), reserved=tuple(header.point_format.dimension_names))
    if crs_wkt is not None:
        try:
            pyproj.CRS.from_wkt(crs_wkt)
        except pyproj.exceptions.CRSError as exc:
            raise InputError(f"write_las: crs_wkt is not a WKT pyproj reads ({exc})") from None
    header.offsets = _offsets(pts)
    header.scales = np.full(3, SCALE_M)
    header.generating_software = "stereo"
    header.add_extra_dims([laspy.ExtraBytesParams(name=name, type=np.float32) for name in columns])
    if crs_wkt is not None:
        header.vlrs.append(WktCoordinateSystemVlr(crs_wkt))
        header.global_encoding.wkt = True
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts.T
    las.intensity = level
    las.return_number = np.ones(len(pts), dtype=np.uint8)  # one return per point: a surface, not a waveform
    las.number_of_returns = np.ones(len(pts), dtype=np.uint8)
    for name, col in columns.items():
        las[name] = col
    try:
        las.write(str(path), do_compress=path.suffix.lower() == ".laz")
    except (OSError, laspy.errors.LaspyException) as exc:
        raise InputFileError(f"{path}: cannot write LAS ({getattr(exc, 'strerror', None) or exc})") from None
    return path
