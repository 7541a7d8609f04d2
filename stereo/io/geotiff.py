"""North-up GeoTIFF grids: the cell geometry and the tags.

Owns :class:`GeoGrid` (a north-up grid of square cells in a metric CRS; the
CRS itself is :mod:`stereo.io.crs`'s), and reading and writing
single-band GeoTIFFs with the baseline GeoTIFF 1.0 tags, through tifffile
alone (the project does not depend on GDAL):

* ModelPixelScaleTag (33550) ``(res, res, 0)``;
* ModelTiepointTag (33922) ``(0, 0, 0, x_min, y_max, 0)``: the outer corner of
  cell ``(0, 0)`` is ``(x_min, y_max)`` (PixelIsArea), row 0 the northern edge;
* GeoKeyDirectoryTag (34735): header ``1, 1, 0, N`` then ``N`` entries
  ``(key, location, count, value)`` sorted by key;
* GDAL_NODATA (42113) as ASCII (``"nan"``), GDAL_METADATA (42112) with the
  band's description and unit.

The layout is a Cloud-Optimized GeoTIFF's, as GDAL's COG driver writes it:
tiles of 256 x 256 cells; internal overviews (each half the size of the one
before, down to one tile; NaN-aware area averages of a float layer, every
other cell of an integer one, as ``gdaladdo`` does with ``average`` and
``nearest``) as reduced-resolution IFDs (NewSubfileType 1) chained after the
full-resolution one; all IFDs at the start of the file, then the tiles, the
smallest overview's first and the full resolution's last, so that a reader
fetching the header over HTTP gets every IFD in one range and a viewer
reads one overview's tiles in one. tifffile encodes every level and writes
every IFD (:func:`_write_cog`). :func:`write_geotiff` writes an array held
whole; :class:`GeoTiffBlockWriter` the same file (to the byte) of a raster
given block by block in any order, its cells kept on disk until it is
complete, and :func:`write_geotiff_strips` of one given by strips. GDAL's
optional "ghost" header of structural metadata is not written (the COG
validators do not require it).
tifffile adds XResolution, YResolution and ResolutionUnit (1, unitless) to
every page, which GDAL reports as metadata of no meaning for a map;
:class:`_GeoTiffWriter` leaves them out.

A cell centre ``(col, row)`` lies at ``x = x_min + (col + 0.5) res``,
``y = y_max - (row + 0.5) res``; fractional ``(col, row)`` follow the image
convention of the package, ``(0, 0)`` the centre of the top-left cell.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np
import tifffile

from stereo.errors import InputError, InputFileError
from stereo.io.crs import crs_name, parse_crs

# TIFF tags of GeoTIFF 1.0 and GDAL.
MODEL_PIXEL_SCALE = 33550
MODEL_TIEPOINT = 33922
MODEL_TRANSFORMATION = 34264
GEO_KEY_DIRECTORY = 34735
GEO_DOUBLE_PARAMS = 34736
GEO_ASCII_PARAMS = 34737
GDAL_NODATA = 42113
GDAL_METADATA = 42112

# GeoKeys and their values (GeoTIFF 1.0 sections 6.2 and 6.3).
GT_MODEL_TYPE = 1024
GT_RASTER_TYPE = 1025
GT_CITATION = 1026
PROJECTED_CS_TYPE = 3072
PCS_CITATION = 3073
PROJ_LINEAR_UNITS = 3076
MODEL_TYPE_PROJECTED = 1
MODEL_TYPE_GEOGRAPHIC = 2
RASTER_PIXEL_IS_AREA = 1
RASTER_PIXEL_IS_POINT = 2
USER_DEFINED = 32767
LINEAR_METER = 9001

LOCAL_CITATION = "local metric frame"

_WRITE_DTYPES = (np.uint8, np.uint16, np.int32, np.float32)
_TILE = 256
TILE_OFFSETS = 324
# What tifffile writes on every page and a GeoTIFF has no use for.
_RESOLUTION_TAGS = frozenset((282, 283, 296))  # XResolution, YResolution, ResolutionUnit


@dataclass(frozen=True)
class GeoGrid:
    """A north-up grid of square cells.

    Parameters
    ----------
    x_min, y_max : float
        World coordinates (metres) of the outer corner of the top-left cell.
    resolution : float
        Cell side in metres.
    width, height : int
        Number of columns and rows; row 0 is the northern edge.
    epsg : int or None
        EPSG code of the CRS, ``None`` for a local metric frame.
    """

    x_min: float
    y_max: float
    resolution: float
    width: int
    height: int
    epsg: int | None = None

    def __post_init__(self) -> None:
        for name in ("x_min", "y_max", "resolution"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not math.isfinite(value):
                raise InputError(f"GeoGrid: {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.resolution <= 0:
            raise InputError(f"GeoGrid: resolution must be > 0 metres, got {self.resolution}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"GeoGrid: {name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.epsg is not None:
            if isinstance(self.epsg, bool) or not isinstance(self.epsg, (int, np.integer)):
                raise InputError(f"GeoGrid: epsg must be an integer EPSG code or None, got {self.epsg!r}")
            object.__setattr__(self, "epsg", parse_crs(f"EPSG:{int(self.epsg)}", "GeoGrid: epsg"))

    @classmethod
    def from_bounds(cls, x_min: float, y_min: float, x_max: float, y_max: float,
                    resolution: float, epsg: int | None = None) -> GeoGrid:
        """The smallest grid with corner ``(x_min, y_max)`` covering the box.

        The east and south edges are rounded outwards to whole cells (a
        relative slack of 1e-9 keeps exact multiples from gaining a cell).
        """
        if not (x_max > x_min and y_max > y_min):
            raise InputError(
                f"GeoGrid.from_bounds: expected x_max > x_min and y_max > y_min, got "
                f"x {x_min}..{x_max}, y {y_min}..{y_max}"
            )
        if not resolution > 0:
            raise InputError(f"GeoGrid.from_bounds: resolution must be > 0 metres, got {resolution}")
        width = max(1, math.ceil((x_max - x_min) / resolution - 1e-9))
        height = max(1, math.ceil((y_max - y_min) / resolution - 1e-9))
        return cls(x_min, y_max, resolution, width, height, epsg)

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``, the shape of an array on this grid."""
        return (self.height, self.width)

    @property
    def x_max(self) -> float:
        return self.x_min + self.width * self.resolution

    @property
    def y_min(self) -> float:
        return self.y_max - self.height * self.resolution

    @property
    def transform(self) -> tuple[float, float, float, float, float, float]:
        """The GDAL geotransform ``(x_min, res, 0, y_max, 0, -res)``: a cell
        corner ``(col, row)`` (integer edges) maps to ``x = t0 + col t1``,
        ``y = t3 + row t5``."""
        return (self.x_min, self.resolution, 0.0, self.y_max, 0.0, -self.resolution)

    def colrow_to_xy(self, col, row) -> tuple[np.ndarray, np.ndarray]:
        """World ``(x, y)`` of fractional cell coordinates, ``(0, 0)`` the
        centre of the top-left cell. Arrays of any (equal) shape."""
        col = np.asarray(col, dtype=float)
        row = np.asarray(row, dtype=float)
        return self.x_min + (col + 0.5) * self.resolution, self.y_max - (row + 0.5) * self.resolution

    def xy_to_colrow(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Fractional ``(col, row)`` of world ``(x, y)``; the inverse of
        :meth:`colrow_to_xy`."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        return (x - self.x_min) / self.resolution - 0.5, (self.y_max - y) / self.resolution - 0.5

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """``(X, Y)``, two ``(height, width)`` arrays of cell-centre coordinates."""
        cols, rows = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return self.colrow_to_xy(cols, rows)


def geo_keys(epsg: int | None) -> tuple[tuple[int, ...], str]:
    """The GeoKeyDirectoryTag values and the GeoAsciiParamsTag text.

    With an EPSG code: model type projected, PixelIsArea, ProjectedCSType =
    the code, linear units metre, and the CRS's name from the EPSG database
    as GTCitationGeoKey (as GDAL writes it for an EPSG projected CRS) and
    PCSCitationGeoKey (GeoTIFF 1.1, where readers look for the projected
    CRS's name). Readers resolve the CRS from the code; the citations name it
    for those that do not, and for a person reading the tags.

    For a local metric frame, GDAL's reader (``gt_wkt_srs.cpp``, "Handle
    non-standard coordinate systems as LOCAL_CS") turns a user-defined model
    type (32767) with no ProjectedCSType into ``LOCAL_CS[<GTCitation>]`` with
    the linear unit of ProjLinearUnits, a clean engineering CRS in metres. The
    alternative of model type projected with ProjectedCSType 32767 and no
    projection keys makes GDAL build an "unnamed" PROJCS with an unknown
    datum and no projection method, so it is not used.
    """
    ascii_params = ""
    if epsg is None:
        ascii_params = LOCAL_CITATION + "|"
        entries = [
            (GT_MODEL_TYPE, 0, 1, USER_DEFINED),
            (GT_RASTER_TYPE, 0, 1, RASTER_PIXEL_IS_AREA),
            (GT_CITATION, GEO_ASCII_PARAMS, len(ascii_params), 0),
            (PROJ_LINEAR_UNITS, 0, 1, LINEAR_METER),
        ]
    else:
        # GeoAsciiParamsTag is ASCII, and "|" ends each string in it.
        name = crs_name(int(epsg)).encode("ascii", "replace").decode("ascii").replace("|", "/") + "|"
        ascii_params = name + name
        entries = [
            (GT_MODEL_TYPE, 0, 1, MODEL_TYPE_PROJECTED),
            (GT_RASTER_TYPE, 0, 1, RASTER_PIXEL_IS_AREA),
            (GT_CITATION, GEO_ASCII_PARAMS, len(name), 0),
            (PROJECTED_CS_TYPE, 0, 1, int(epsg)),
            (PCS_CITATION, GEO_ASCII_PARAMS, len(name), len(name)),
            (PROJ_LINEAR_UNITS, 0, 1, LINEAR_METER),
        ]
    entries.sort()
    values = (1, 1, 0, len(entries)) + tuple(v for entry in entries for v in entry)
    return values, ascii_params


def _storage_array(array) -> np.ndarray:
    """``array`` in a dtype GDAL reads as a raster band (see write_geotiff)."""
    arr = np.asarray(array)
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8)
    if arr.dtype == np.float64:
        return arr.astype(np.float32)
    if np.issubdtype(arr.dtype, np.integer) and arr.dtype not in _WRITE_DTYPES:
        info = np.iinfo(np.int32)
        if arr.size and (arr.min() < info.min or arr.max() > info.max):
            raise InputError(f"write_geotiff: {arr.dtype} values outside the int32 range cannot be stored")
        return arr.astype(np.int32)
    if arr.dtype not in _WRITE_DTYPES:
        raise InputError(
            f"write_geotiff: expected a float32, float64, uint8, uint16, int32 or bool array, got {arr.dtype}"
        )
    return arr


def _nodata_text(nodata, dtype: np.dtype) -> str | None:
    if nodata is None:
        return None
    value = float(nodata)
    if np.issubdtype(dtype, np.floating):
        return "nan" if math.isnan(value) else repr(value)
    if math.isnan(value):
        return None  # NaN cannot mark a cell of an integer layer
    if not value.is_integer() or not np.iinfo(dtype).min <= value <= np.iinfo(dtype).max:
        raise InputError(f"write_geotiff: nodata {nodata!r} is not a {dtype} value")
    return str(int(value))


def _band_metadata(description: str | None, unit: str | None) -> str | None:
    """GDAL's metadata XML (TIFFTAG 42112) giving band 1 its description and unit, as GDAL writes them."""
    items = [f'<Item name="{name}" sample="0" role="{role}">{escape(value)}</Item>'
             for name, role, value in (("DESCRIPTION", "description", description), ("UNITTYPE", "unittype", unit))
             if value]
    return f"<GDALMetadata>{''.join(items)}</GDALMetadata>" if items else None


def _geotiff_tags(grid: GeoGrid, dtype: np.dtype, nodata, description: str | None, unit: str | None) -> list:
    """The GeoTIFF and GDAL tags of a raster on ``grid`` (see :func:`write_geotiff`)."""
    keys, ascii_params = geo_keys(grid.epsg)
    extratags = [
        (MODEL_PIXEL_SCALE, "d", 3, (grid.resolution, grid.resolution, 0.0), True),
        (MODEL_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, grid.x_min, grid.y_max, 0.0), True),
        (GEO_KEY_DIRECTORY, "H", len(keys), keys, True),
    ]
    if ascii_params:
        extratags.append((GEO_ASCII_PARAMS, "s", 0, ascii_params, True))
    nodata_text = _nodata_text(nodata, dtype)
    if nodata_text is not None:
        extratags.append((GDAL_NODATA, "s", 0, nodata_text, True))
    band = _band_metadata(description, unit)
    if band is not None:
        extratags.append((GDAL_METADATA, "s", 0, band, True))
    return extratags


class _GeoTiffWriter(tifffile.TiffWriter):
    """tifffile's writer without the resolution tags (see the module
    docstring): it adds them through ``_addtag``, which this drops them from.
    Should a later tifffile add them otherwise, they are written again (GDAL
    then reports them; ``tests/io/test_geotiff.py`` checks they are gone)."""

    def _addtag(self, tags, code, *args):
        if code not in _RESOLUTION_TAGS:
            super()._addtag(tags, code, *args)


def _level_shapes(shape: tuple[int, int]) -> list[tuple[int, int]]:
    """The shapes of a raster and of its overviews: each level half the one
    before (sides rounded up, as ``gdaladdo``), until one fits in a tile."""
    shapes = [tuple(shape)]
    while max(shapes[-1]) > _TILE:
        h, w = shapes[-1]
        shapes.append(((h + 1) // 2, (w + 1) // 2))
    return shapes


def _area_taps(n_in: int, n_out: int, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
    """For the cells ``start .. stop - 1`` of a side of ``n_out`` cells laid
    over one of ``n_in`` (``n_in / n_out`` at most 2): the three ``n_in``
    cells each overlaps (``(3, k)`` indices) and the overlaps (``(3, k)``,
    in units of ``1 / n_out`` of a cell: exact integers, so that a cell's
    weights are the same whichever block of the level computes it)."""
    j = np.arange(start, stop, dtype=np.int64)
    lo, hi = j * n_in, (j + 1) * n_in  # the output cell, in units of 1 / n_out of an input cell
    q = lo // n_out + np.arange(3)[:, None]
    overlap = np.minimum((q + 1) * n_out, hi) - np.maximum(q * n_out, lo)
    return np.minimum(q, n_in - 1), np.maximum(overlap, 0).astype(np.float64)


def _overview_block(read, shape: tuple[int, int], rows: range, cols: range, floating: bool) -> np.ndarray:
    """The cells ``rows`` x ``cols`` of the overview of a level of ``shape``
    (:func:`overview_levels`), reading the level through ``read(r0, r1, c0,
    c1)`` (its cells ``[r0, r1) x [c0, c1)``), so that a level can be reduced
    block by block from wherever it is kept."""
    if not floating:
        cells = read(2 * rows.start, 2 * rows.stop - 1, 2 * cols.start, 2 * cols.stop - 1)
        return np.ascontiguousarray(cells[::2, ::2])
    h, w = shape
    qy, wy = _area_taps(h, (h + 1) // 2, rows.start, rows.stop)
    qx, wx = _area_taps(w, (w + 1) // 2, cols.start, cols.stop)
    r0, c0 = int(qy.min()), int(qx.min())
    block = read(r0, int(qy.max()) + 1, c0, int(qx.max()) + 1)
    valid = np.isfinite(block)
    sums = []
    for plane in (np.where(valid, block, 0.0).astype(np.float64), valid.astype(np.float64)):
        across = sum(wx[t] * plane[:, qx[t] - c0] for t in range(3))
        sums.append(sum(wy[t][:, None] * across[qy[t] - r0] for t in range(3)))
    total, weight = sums
    return np.divide(total, weight, out=np.full(total.shape, np.nan), where=weight > 0).astype(np.float32)


def overview_levels(array: np.ndarray) -> list[np.ndarray]:
    """``array`` and its overviews (:func:`_level_shapes`). A float level
    is the area average of the valid (finite) cells below it, NaN where
    none is: its cell ``(i, j)`` covers ``h / h'`` x ``w / w'`` cells of the
    level below, the area a reader georeferences it with (for an even side,
    2 x 2 cells; for an odd one, fractions of the cells at its ends); an
    integer level takes every other cell (nearest), so counts and flags
    keep their meaning. Made by bands of rows (:func:`_overview_block`), as
    :class:`GeoTiffBlockWriter` makes them block by block, to the same bits."""
    levels = [array]
    floating = np.issubdtype(array.dtype, np.floating)
    for height, width in _level_shapes(array.shape)[1:]:
        below = levels[-1]

        def read(r0, r1, c0, c1, below=below):
            return below[r0:r1, c0:c1]

        levels.append(np.concatenate([
            _overview_block(read, below.shape, range(i, min(i + _TILE, height)), range(width), floating)
            for i in range(0, height, _TILE)]))
    return levels


def _encoded_tiles(level: np.ndarray, options: dict) -> list[bytes]:
    """The tiles of ``level`` as tifffile encodes them with ``options`` (in
    memory), row by row."""
    buffer = io.BytesIO()
    with _GeoTiffWriter(buffer) as tif:
        tif.write(level, metadata=None, **options)
    data = buffer.getbuffer()
    with tifffile.TiffFile(io.BytesIO(data)) as tif:
        page = tif.pages[0]
        return [bytes(data[o:o + n]) for o, n in zip(page.dataoffsets, page.databytecounts)]


def _write_cog(path: Path, shapes: list[tuple[int, int]], dtype: np.dtype, byte_counts: list[list[int]],
               write_tiles, options: dict, main_tags: list, overview_tags: list) -> None:
    """Write a raster of levels ``shapes`` (full resolution first) in the
    COG layout of the module docstring: tifffile writes every IFD with its
    tiles' byte counts (``byte_counts[k]``, row by row) and no data,
    ``write_tiles(k, fh)`` appends level ``k``'s encoded tiles (the smallest
    level's first) and each IFD's TileOffsets are set through tifffile (same
    count, in place)."""
    size = sum(sum(counts) for counts in byte_counts)
    with _GeoTiffWriter(path, bigtiff=size > 2**32 - 2**26) as tif:
        for k, (shape, counts) in enumerate(zip(shapes, byte_counts)):
            tif.write(iter([(b"", n) for n in counts]), shape=shape, dtype=dtype,
                      subfiletype=1 if k else 0, software="stereo" if k == 0 else False, metadata=None,
                      extratags=overview_tags if k else main_tags, **options)
    offsets = [None] * len(shapes)
    with open(path, "ab") as fh:
        for k in reversed(range(len(shapes))):
            offsets[k] = np.cumsum([fh.tell()] + byte_counts[k][:-1]).tolist()
            write_tiles(k, fh)
    with tifffile.TiffFile(path, mode="r+") as tif:
        for page, values in zip(tif.pages, offsets):
            page.tags[TILE_OFFSETS].overwrite(values)


def _tile_options(compression: str | None, caller: str) -> dict:
    """tifffile's options for the tiles of every level (see :func:`write_geotiff`)."""
    if compression not in ("deflate", "lzw", None):
        raise InputError(f"{caller}: compression must be 'deflate', 'lzw' or None, got {compression!r}")
    codec = {"deflate": "zlib", "lzw": "lzw", None: None}[compression]
    return {"photometric": "minisblack", "compression": codec, "predictor": codec is not None,
            "tile": (_TILE, _TILE)}


def _numeric_nodata(nodata, dtype: np.dtype) -> bool:
    """Whether a float layer's no data is stored as a number (then its NaN
    and nodata cells are both no data: left out of the overviews' averages
    and stored as the number)."""
    return (_nodata_text(nodata, dtype) is not None and np.issubdtype(dtype, np.floating)
            and not math.isnan(float(nodata)))


def write_geotiff(path, array, grid: GeoGrid, nodata=math.nan, *, compression: str | None = "deflate",
                  description: str | None = None, unit: str | None = None) -> Path:
    """Write a single-band north-up GeoTIFF.

    Parameters
    ----------
    path : path-like
        Output file; its folder must exist.
    array : (height, width) array
        float64 is stored as float32 (a DEM); count and mask layers keep
        uint8, uint16, int32 (bool becomes uint8, other integers int32).
    grid : GeoGrid
        Georeferencing; ``grid.shape`` must equal ``array.shape``.
    nodata : float or None
        Written as GDAL_NODATA (``"nan"`` by default); a float layer's NaN
        cells are stored as a numeric nodata. For integer layers a NaN
        nodata is omitted (no integer can hold it); ``None`` omits it.
    compression : "deflate", "lzw" or None
        Tiles of 256x256 cells, with the horizontal (integer) or floating
        point predictor when compressed; GDAL reads all of these. Every
        level (the overviews too) is compressed alike.
    description, unit : str or None
        The band's description and unit ("metre"), which GDAL and QGIS show.
    """
    path = Path(path)
    arr = _storage_array(array)
    if arr.ndim != 2:
        raise InputError(f"write_geotiff: expected a 2-D array, got shape {arr.shape}")
    if arr.shape != grid.shape:
        raise InputError(f"write_geotiff: array shape {arr.shape} does not match the grid (height, width) {grid.shape}")
    options = _tile_options(compression, "write_geotiff")
    extratags = _geotiff_tags(grid, arr.dtype, nodata, description, unit)
    overview_tags = [tag for tag in extratags if tag[0] == GDAL_NODATA]
    number = _numeric_nodata(nodata, arr.dtype)
    if number:
        arr = np.where(arr == np.float32(nodata), np.nan, arr).astype(arr.dtype)
    levels = overview_levels(np.ascontiguousarray(arr))
    if number:
        levels = [np.where(np.isnan(level), np.float32(nodata), level).astype(arr.dtype) for level in levels]
    tiles = [_encoded_tiles(level, options) for level in levels]
    try:
        _write_cog(path, [level.shape for level in levels], arr.dtype, [[len(t) for t in level] for level in tiles],
                   lambda k, fh: fh.write(b"".join(tiles[k])), options, extratags, overview_tags)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write GeoTIFF ({exc.strerror or exc})") from None
    return path


class _TileSpool:
    """The cells of one level on disk, tile by tile as the TIFF holds them
    (``_TILE`` x ``_TILE``, the edge tiles padded with zeros, as tifffile
    pads them), so that blocks of any size are written and read in any order
    holding only the tiles they touch."""

    def __init__(self, path: Path, shape: tuple[int, int], dtype: np.dtype):
        self.shape, self.dtype = shape, np.dtype(dtype)
        self.tiles = (-(-shape[0] // _TILE), -(-shape[1] // _TILE))
        self._tile_bytes = _TILE * _TILE * self.dtype.itemsize
        self._fh = open(path, "w+b")
        self._fh.truncate(self.tiles[0] * self.tiles[1] * self._tile_bytes)  # zeros, unwritten on most file systems

    def tile(self, i: int, j: int) -> np.ndarray:
        data = os.pread(self._fh.fileno(), self._tile_bytes, (i * self.tiles[1] + j) * self._tile_bytes)
        return np.frombuffer(data, self.dtype).reshape(_TILE, _TILE).copy()

    def _put(self, i: int, j: int, tile: np.ndarray) -> None:
        os.pwrite(self._fh.fileno(), np.ascontiguousarray(tile, self.dtype).tobytes(),
                  (i * self.tiles[1] + j) * self._tile_bytes)

    def _touched(self, r0: int, r1: int, c0: int, c1: int):
        """The tiles meeting the cells ``[r0, r1) x [c0, c1)``, each with its
        origin and the cells of it that the block covers."""
        for i in range(r0 // _TILE, (r1 - 1) // _TILE + 1):
            for j in range(c0 // _TILE, (c1 - 1) // _TILE + 1):
                ti, tj = i * _TILE, j * _TILE
                yield i, j, ti, tj, slice(max(r0, ti) - ti, min(r1, ti + _TILE) - ti), \
                    slice(max(c0, tj) - tj, min(c1, tj + _TILE) - tj)

    def write(self, r0: int, c0: int, block: np.ndarray) -> None:
        r1, c1 = r0 + block.shape[0], c0 + block.shape[1]
        for i, j, ti, tj, rows, cols in self._touched(r0, r1, c0, c1):
            whole = rows.stop - rows.start == _TILE and cols.stop - cols.start == _TILE
            tile = np.empty((_TILE, _TILE), self.dtype) if whole else self.tile(i, j)
            tile[rows, cols] = block[ti + rows.start - r0: ti + rows.stop - r0,
                                     tj + cols.start - c0: tj + cols.stop - c0]
            self._put(i, j, tile)

    def read(self, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        out = np.empty((r1 - r0, c1 - c0), self.dtype)
        for i, j, ti, tj, rows, cols in self._touched(r0, r1, c0, c1):
            out[ti + rows.start - r0: ti + rows.stop - r0, tj + cols.start - c0: tj + cols.stop - c0] = \
                self.tile(i, j)[rows, cols]
        return out

    def close(self) -> None:
        self._fh.close()


class GeoTiffBlockWriter:
    """:func:`write_geotiff`'s file (the same tags, tiles, overviews and
    layout, to the byte) of a raster given block by block, in any order,
    never held whole: the cells wait on disk, tile by tile, in a folder the
    writer makes beside ``path`` and removes; :meth:`close` makes the
    overviews tile by tile from the level below (:func:`_overview_block`),
    encodes every tile and writes the file. Memory: a few tiles and the
    block being written; disk: about the raw raster and its encoded tiles.

    Every cell must be written once; a context manager (an error inside
    it writes nothing and removes the folder).

    Parameters
    ----------
    path, grid, nodata, compression, description, unit
        As for :func:`write_geotiff`.
    dtype
        The stored dtype: float32, uint8, uint16 or int32; blocks are cast to it.
    """

    def __init__(self, path, grid: GeoGrid, dtype=np.float32, nodata=math.nan, *,
                 compression: str | None = "deflate", description: str | None = None, unit: str | None = None):
        self.path, self.grid, self.dtype = Path(path), grid, np.dtype(dtype)
        if self.dtype not in _WRITE_DTYPES:
            raise InputError(f"GeoTiffBlockWriter: expected one of {sorted(str(d) for d in _WRITE_DTYPES)}, "
                             f"got {self.dtype}")
        self._options = _tile_options(compression, "GeoTiffBlockWriter")
        self._tags = _geotiff_tags(grid, self.dtype, nodata, description, unit)
        self._nodata = nodata
        self._number = _numeric_nodata(nodata, self.dtype)
        self._cells = 0
        self._spools: list[_TileSpool] = []
        try:
            self._folder = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".spool", dir=self.path.parent))
        except OSError as exc:
            raise InputFileError(f"{self.path}: cannot write GeoTIFF ({exc.strerror or exc})") from None
        try:
            self._spools.append(_TileSpool(self._folder / "level0.raw", grid.shape, self.dtype))
        except OSError as exc:
            self.abort()
            raise InputFileError(f"{self.path}: cannot write GeoTIFF ({exc.strerror or exc})") from None

    def __enter__(self) -> GeoTiffBlockWriter:
        return self

    def __exit__(self, kind, exc, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()

    def write(self, row0: int, col0: int, block) -> None:
        """Cells ``[row0, row0 + h) x [col0, col0 + w)`` of the grid: ``block`` (h, w)."""
        block = np.asarray(block)
        h, w = self.grid.shape
        if block.ndim != 2 or not (0 <= row0 and 0 <= col0 and row0 + block.shape[0] <= h
                                   and col0 + block.shape[1] <= w):
            raise InputError(f"{self.path}: a block of shape {block.shape} at row {row0}, column {col0} does not "
                             f"lie in the grid of {h} x {w} cells")
        block = block.astype(self.dtype, copy=False)
        if self._number:
            block = np.where(np.isnan(block), self.dtype.type(self._nodata), block).astype(self.dtype)
        try:
            self._spools[0].write(row0, col0, block)
        except OSError as exc:
            self.abort()
            raise InputFileError(f"{self.path}: cannot write GeoTIFF ({exc.strerror or exc})") from None
        self._cells += block.size

    def close(self) -> Path:
        """Make the overviews, write the file, remove the folder; returns ``path``."""
        try:
            if self._cells != self.grid.width * self.grid.height:
                raise InputError(f"{self.path}: the blocks written hold {self._cells} cells, the grid "
                                 f"{self.grid.width * self.grid.height}; write every cell once")
            shapes = _level_shapes(self.grid.shape)
            counts = [self._encode_level(k, shapes) for k in range(len(shapes))]

            def write_tiles(k: int, fh) -> None:
                with open(self._folder / f"level{k}.tiles", "rb") as tiles:
                    shutil.copyfileobj(tiles, fh, 1 << 20)

            _write_cog(self.path, shapes, self.dtype, counts, write_tiles, self._options, self._tags,
                       [tag for tag in self._tags if tag[0] == GDAL_NODATA])
        except OSError as exc:
            raise InputFileError(f"{self.path}: cannot write GeoTIFF ({exc.strerror or exc})") from None
        finally:
            self.abort()
        return self.path

    def abort(self) -> None:
        """Remove the folder (and write nothing)."""
        for spool in self._spools:
            spool.close()
        shutil.rmtree(self._folder, ignore_errors=True)

    def _encode_level(self, k: int, shapes: list[tuple[int, int]]) -> list[int]:
        """Encode level ``k``'s tiles into ``level<k>.tiles``, row by row (level
        ``k > 0`` made from level ``k - 1``, kept on disk while a level follows);
        their byte counts."""
        below = self._spools[-1]
        if k:
            self._spools.append(_TileSpool(self._folder / f"level{k}.raw", shapes[k], self.dtype))
        level = self._spools[-1]
        floating = np.issubdtype(self.dtype, np.floating)

        def read(r0, r1, c0, c1):
            cells = below.read(r0, r1, c0, c1)
            return np.where(cells == self.dtype.type(self._nodata), np.nan, cells) if self._number else cells

        counts = []
        with open(self._folder / f"level{k}.tiles", "wb") as out:
            for i in range(level.tiles[0]):
                for j in range(level.tiles[1]):
                    if k:
                        rows = range(i * _TILE, min((i + 1) * _TILE, shapes[k][0]))
                        cols = range(j * _TILE, min((j + 1) * _TILE, shapes[k][1]))
                        block = _overview_block(read, shapes[k - 1], rows, cols, floating)
                        if self._number:
                            block = np.where(np.isnan(block), self.dtype.type(self._nodata), block)
                        level.write(rows.start, cols.start, block.astype(self.dtype))
                    (data,) = _encoded_tiles(level.tile(i, j), self._options)
                    out.write(data)
                    counts.append(len(data))
        if k:
            below.close()
            (self._folder / f"level{k - 1}.raw").unlink()
        return counts


def write_geotiff_strips(path, strips, grid: GeoGrid, dtype=np.float32, nodata=math.nan, *,
                         description: str | None = None, unit: str | None = None) -> Path:
    """:func:`write_geotiff` of a raster given by strips of rows (an iterable
    of ``(rows, grid.width)`` arrays, top to bottom, any heights), never held
    whole (:class:`GeoTiffBlockWriter`), Deflate with the predictor: for
    rasters too large to hold, such as a large synthetic pair's truth DEM."""
    with GeoTiffBlockWriter(path, grid, dtype, nodata, description=description, unit=unit) as out:
        row = 0
        for strip in strips:
            strip = np.asarray(strip)
            if strip.ndim != 2 or strip.shape[1] != grid.width or row + strip.shape[0] > grid.height:
                raise InputError(f"write_geotiff_strips: expected strips of {grid.width} columns and "
                                 f"{grid.height} rows in all, got one of shape {strip.shape} at row {row}")
            out.write(row, 0, strip)
            row += strip.shape[0]
    return Path(path)


def read_geo_keys(values, ascii_params: str = "", doubles=()) -> dict[int, object]:
    """Decode GeoKeyDirectoryTag ``values`` into ``{key: value}``.

    Values held in GeoAsciiParamsTag become strings (without the ``|``
    terminator), in GeoDoubleParamsTag floats (or tuples), else integers.
    """
    values = [int(v) for v in values]
    if len(values) < 4 or len(values) < 4 + 4 * values[3]:
        raise ValueError(f"GeoKeyDirectoryTag has {len(values)} values, too few for its header {values[:4]}")
    keys: dict[int, object] = {}
    for i in range(values[3]):
        key, location, count, offset = values[4 + 4 * i: 8 + 4 * i]
        if location == 0:
            keys[key] = offset
        elif location == GEO_ASCII_PARAMS:
            keys[key] = ascii_params[offset: offset + count].rstrip("|\0")
        elif location == GEO_DOUBLE_PARAMS:
            part = tuple(float(d) for d in doubles[offset: offset + count])
            keys[key] = part[0] if count == 1 else part
        elif location == GEO_KEY_DIRECTORY:
            part = tuple(values[offset: offset + count])
            keys[key] = part[0] if count == 1 else part
    return keys


def _georeference(tags, path: Path) -> tuple[float, float, float]:
    """``(x_min, y_max, resolution)`` from the scale/tiepoint or the
    transformation tag (cell-corner referenced, i.e. PixelIsArea)."""
    if MODEL_TRANSFORMATION in tags:
        a, b, _, d, e, f, _, h = (float(v) for v in tags[MODEL_TRANSFORMATION][:8])
        if b != 0 or e != 0 or a <= 0 or not math.isclose(a, -f, rel_tol=1e-9):
            raise InputFileError(
                f"{path}: ModelTransformationTag is rotated, sheared or not north-up with square cells; "
                "expected a north-up grid"
            )
        return d, h, a
    if MODEL_PIXEL_SCALE not in tags or MODEL_TIEPOINT not in tags:
        raise InputFileError(
            f"{path}: not a georeferenced GeoTIFF (expected ModelPixelScaleTag and ModelTiepointTag, "
            "or ModelTransformationTag)"
        )
    sx, sy = (float(v) for v in tags[MODEL_PIXEL_SCALE][:2])
    tie = [float(v) for v in tags[MODEL_TIEPOINT]]
    if len(tie) < 6:
        raise InputFileError(f"{path}: ModelTiepointTag has {len(tie)} values; expected 6")
    if not (sx > 0 and sy > 0 and math.isclose(sx, sy, rel_tol=1e-9)):
        raise InputFileError(f"{path}: cells are not square and north-up (ModelPixelScaleTag {sx}, {sy})")
    i, j, _, x, y = tie[:5]
    return x - i * sx, y + j * sy, sx


def read_geotiff(path, *, nodata_to_nan: bool = True) -> tuple[np.ndarray, GeoGrid]:
    """Read a single-band north-up GeoTIFF as ``(array, GeoGrid)``: the
    full-resolution image (the first IFD; overviews are not read).

    A PixelIsPoint file (GTRasterTypeGeoKey = 2: the tiepoint names a cell
    centre) is shifted half a cell to the corner convention, as GDAL does.
    A float array has its GDAL_NODATA value replaced by NaN when
    ``nodata_to_nan``. The EPSG code is ProjectedCSTypeGeoKey when set
    (files that omit GTModelTypeGeoKey are read as projected, as by GDAL).

    Raises :class:`InputFileError` for a missing or unreadable file, missing
    georeferencing, a rotated or non-square grid, a geographic CRS, or more
    than one band.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: GeoTIFF not found")
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            tags = {tag.code: tag.value for tag in page.tags.values()}
            shape = (page.imagelength, page.imagewidth)
            array = page.asarray()
    except Exception as exc:  # tifffile and its codecs raise many types for a bad file
        reason = " ".join(str(exc).split())
        raise InputFileError(f"{path}: not a readable TIFF ({reason})") from None
    if array.size != shape[0] * shape[1]:
        raise InputFileError(f"{path}: expected a single-band raster, got array shape {array.shape}")
    array = array.reshape(shape)
    x_min, y_max, res = _georeference(tags, path)
    keys: dict[int, object] = {}
    if GEO_KEY_DIRECTORY in tags:
        ascii_params = tags[GEO_ASCII_PARAMS] if GEO_ASCII_PARAMS in tags else ""
        doubles = tags[GEO_DOUBLE_PARAMS] if GEO_DOUBLE_PARAMS in tags else ()
        try:
            keys = read_geo_keys(tags[GEO_KEY_DIRECTORY], ascii_params, doubles)
        except ValueError as exc:
            raise InputFileError(f"{path}: {exc}") from None
    if keys.get(GT_MODEL_TYPE) == MODEL_TYPE_GEOGRAPHIC:
        raise InputFileError(f"{path}: the grid is in a geographic CRS (degrees); expected a metric projected CRS")
    if keys.get(GT_RASTER_TYPE, RASTER_PIXEL_IS_AREA) == RASTER_PIXEL_IS_POINT:
        x_min -= res / 2
        y_max += res / 2
    code = keys.get(PROJECTED_CS_TYPE)
    epsg = code if isinstance(code, int) and 0 < code < USER_DEFINED else None
    try:
        grid = GeoGrid(x_min, y_max, res, array.shape[1], array.shape[0], epsg)
    except InputError as exc:
        raise InputFileError(f"{path}: {exc}") from None
    if nodata_to_nan and np.issubdtype(array.dtype, np.floating) and GDAL_NODATA in tags:
        try:
            nodata = float(str(tags[GDAL_NODATA]).strip("\0 "))
        except ValueError:
            raise InputFileError(f"{path}: GDAL_NODATA {tags[GDAL_NODATA]!r} is not a number") from None
        if not math.isnan(nodata):
            array = np.where(array == nodata, np.nan, array).astype(array.dtype, copy=False)
    return array, grid
