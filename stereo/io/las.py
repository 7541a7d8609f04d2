"""Point clouds as LAS 1.4 / LAZ files (``points.laz``), through laspy.

Owns the LAS layout of the output folder: point format 6, coordinates as
int32 counts of :data:`SCALE_M` (millimetres) from an offset at the floor of
the minimum of points near the cloud (the cloud's own for :func:`write_las`),
so UTM-sized coordinates keep their precision (a
float32 northing would not; see :mod:`stereo.io.ply`); ``intensity`` the
grey value of the image the point was seen in, as uint16
(:func:`intensity_from_grey`); every extra per-point field (``score``,
``sigma``, ...) a named float32 extra-bytes dimension; the CRS, when
there is one, as a WKT VLR (LAS 1.4 format 6 holds no GeoTIFF keys). A path
ending in ``.laz`` is compressed (LASzip, by laspy's ``lazrs`` backend).
Written chunk by chunk by :class:`LasWriter`; :func:`write_las` is one chunk.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from stereo.errors import InputError
from stereo.io.chunked import ChunkedWriter
from stereo.io.ply import field_names, float_fields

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


def _xyz(where: str, name: str, values) -> np.ndarray:
    """``values`` as an ``(N, 3)`` float64 array of finite coordinates, or :class:`InputError`."""
    pts = np.asarray(values, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{where}: {name}: expected an (N, 3) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError(f"{where}: {name}: expected finite coordinates, got {np.count_nonzero(~np.isfinite(pts))} "
                         "non-finite values")
    return pts


def _check_fits(where: str, pts: np.ndarray, offsets: np.ndarray) -> None:
    """Raise :class:`InputError` unless every point is an int32 count of :data:`SCALE_M` from ``offsets``."""
    if len(pts) == 0:
        return
    far = np.abs(pts - offsets).max(axis=0)  # (3,) m
    axis = int(np.argmax(far))
    if np.rint(far[axis] / SCALE_M) > _INT32_MAX:
        raise InputError(f"{where}: a point lies {far[axis]:.0f} m from the file's offset along {'xyz'[axis]}, more "
                         f"than a LAS file at {SCALE_M} m holds ({_INT32_MAX * SCALE_M:.0f} m); offsets_from must "
                         "be near the cloud")


def _set_extra_ranges(header, lo: dict[str, float], hi: dict[str, float]) -> None:
    """Write the extra dimensions' true minimum and maximum into the Extra Bytes record of ``header``.

    laspy 2.7 records the first value of each chunk instead (``ExtraBytesStruct.grow`` takes a 1-D field's
    ``pts[..., 0]``), so a file's ranges would depend on how it was chunked and be wrong either way. The record
    holds a float dimension's minimum and maximum as doubles (the LAS 1.4 Extra Bytes descriptor); they are
    written into laspy's ctypes structure of it.
    """
    if not lo:
        return
    for struct in header.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs:
        name = struct.name.decode()
        np.frombuffer(struct._min, dtype=np.float64)[0] = lo[name]
        np.frombuffer(struct._max, dtype=np.float64)[0] = hi[name]


class _KeepsWriteErrors:
    """The file laspy writes through, keeping the OSError of a failed write: lazrs reports it as a bare
    ``LazrsError("IoError: Failed to call write")``, without the reason (a full disk)."""

    def __init__(self, fh):
        self._fh = fh
        self.error: OSError | None = None

    def write(self, data):
        try:
            return self._fh.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def __getattr__(self, name):
        return getattr(self._fh, name)


class LasWriter(ChunkedWriter):
    """``points.laz`` written chunk by chunk: the file :func:`write_las` writes for the chunks' concatenation.

    The offsets (and the scale, :data:`SCALE_M`) are in the header before the first point, so they are fixed
    when the writer is made, from ``offsets_from``: any points near the cloud, such as the GCPs' world coordinates
    or the corners of the area being mapped (:func:`write_las` passes the cloud itself). Every chunk is checked to
    fit the int32 counts from them. laspy's writer (``laspy.open(..., mode="w")``) streams the points, compressed
    through lazrs for ``.laz``; at :meth:`close` it writes the header's point counts and bounds, and the
    extra dimensions' ranges are set to the true ones (:func:`_set_extra_ranges`).

    Parameters
    ----------
    path : path-like
        The new file (LAZ when it ends in ``.laz``); its folder must exist and it must not.
    offsets_from : (M, 3) array
        Finite world coordinates (m) whose per-axis floor of the minimum is the offset (zeros when ``M`` is 0).
    extra_names : sequence of str
        The float32 extra-bytes dimensions, in their order in the file (identifiers other than LAS's own
        dimension names); every chunk has exactly these.
    crs_wkt : str or None
        The CRS as OGC WKT (:func:`stereo.io.crs.crs_wkt`); ``None`` for a local frame (no CRS record).
    """

    kind = "LAS"

    def __init__(self, path, *, offsets_from, extra_names: Iterable[str] = (), crs_wkt: str | None):
        import laspy
        import lazrs
        import pyproj
        from laspy.vlrs.known import WktCoordinateSystemVlr

        self._errors = (OSError, laspy.errors.LaspyException, lazrs.LazrsError)
        self._file: _KeepsWriteErrors | None = None
        super().__init__(path)
        where = str(self.path)
        header = laspy.LasHeader(point_format=POINT_FORMAT, version="1.4")
        self.extra_names = field_names(where, extra_names, reserved=tuple(header.point_format.dimension_names))
        if crs_wkt is not None:
            try:
                pyproj.CRS.from_wkt(crs_wkt)
            except pyproj.exceptions.CRSError as exc:
                raise InputError(f"{where}: crs_wkt is not a WKT pyproj reads ({exc})") from None
        near = _xyz(where, "offsets_from", offsets_from)
        header.offsets = np.floor(near.min(axis=0)) if len(near) else np.zeros(3)
        header.scales = np.full(3, SCALE_M)
        header.generating_software = "stereo"
        header.add_extra_dims([laspy.ExtraBytesParams(name=name, type=np.float32) for name in self.extra_names])
        if crs_wkt is not None:
            header.vlrs.append(WktCoordinateSystemVlr(crs_wkt))
            header.global_encoding.wkt = True
        self._lo = dict.fromkeys(self.extra_names, np.inf)
        self._hi = dict.fromkeys(self.extra_names, -np.inf)
        with self._writing():
            self._file = _KeepsWriteErrors(self._create(self.path, "xb+"))
            self._las = laspy.open(self._file, mode="w", header=header, do_compress=self.path.suffix.lower() == ".laz",
                                   closefd=False)

    def _reason(self, exc: BaseException) -> str:
        kept = None if self._file is None else self._file.error
        return super()._reason(exc if kept is None else kept)

    @property
    def offsets(self) -> np.ndarray:
        """``(3,)`` the file's offsets (m)."""
        return self._las.header.offsets

    def append(self, xyz, intensity, extra: dict[str, np.ndarray]) -> None:
        """Write the next chunk of points.

        Parameters
        ----------
        xyz : (N, 3) array
            World coordinates (m), finite; stored to :data:`SCALE_M`.
        intensity : (N,) uint16 array
            Per-point intensity (:func:`intensity_from_grey`).
        extra : dict of (N,) arrays
            The writer's ``extra_names``, stored as float32.
        """
        import laspy

        where = str(self.path)
        pts = _xyz(where, "xyz", xyz)
        level = np.asarray(intensity)
        if level.shape != (len(pts),) or level.dtype != np.uint16:
            raise InputError(f"{where}: intensity: expected a ({len(pts)},) uint16 array, got {level.dtype} "
                             f"{level.shape}")
        columns = float_fields(where, extra, self.extra_names, len(pts))
        _check_fits(where, pts, self.offsets)
        with self._writing():
            points = laspy.ScaleAwarePointRecord.zeros(len(pts), header=self._las.header)
            points.x, points.y, points.z = pts.T
            points.intensity = level
            points.return_number = np.ones(len(pts), dtype=np.uint8)  # one return per point: a surface
            points.number_of_returns = np.ones(len(pts), dtype=np.uint8)
            for name, col in columns.items():
                points[name] = col
                self._lo[name] = np.fmin(self._lo[name], np.fmin.reduce(col, initial=np.inf))
                self._hi[name] = np.fmax(self._hi[name], np.fmax.reduce(col, initial=-np.inf))
            self._las.write_points(points)

    def _finish(self) -> None:
        if self._las.header.point_count == 0:  # no range, recorded as laspy records an empty file's bounds
            self._lo, self._hi = dict.fromkeys(self._lo, 0.0), dict.fromkeys(self._hi, 0.0)
        _set_extra_ranges(self._las.header, self._lo, self._hi)
        self._las.close()


def write_las(path, xyz, *, intensity, extra: dict[str, np.ndarray], crs_wkt: str | None) -> Path:
    """Write points as LAS 1.4, point format 6 (LAZ when ``path`` ends in ``.laz``): one chunk of a
    :class:`LasWriter` whose offsets are the floor of the cloud's minimum.

    Parameters
    ----------
    path : path-like
        The new file; its folder must exist and it must not.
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
    pts = _xyz(str(path), "xyz", xyz)
    with LasWriter(path, offsets_from=pts, extra_names=extra, crs_wkt=crs_wkt) as las:
        las.append(pts, intensity, extra)
    return las.path
