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
every IFD (:func:`_write_levels`); GDAL's optional "ghost" header of
structural metadata is not written (the COG validators do not require it).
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
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape

import cv2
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


def overview_levels(array: np.ndarray) -> list[np.ndarray]:
    """``array`` and its overviews: each level half the one before (sides
    rounded up, as ``gdaladdo``), until one fits in a tile. A float level
    is the area average of the valid (finite) cells below it, NaN where
    none is (OpenCV's area resize of the values and of the valid mask); an
    integer level takes every other cell (nearest), so counts and flags
    keep their meaning."""
    levels = [array]
    while max(levels[-1].shape) > _TILE:
        a = levels[-1]
        if np.issubdtype(a.dtype, np.floating):
            size = ((a.shape[1] + 1) // 2, (a.shape[0] + 1) // 2)
            valid = np.isfinite(a)
            total = cv2.resize(np.where(valid, a, 0).astype(np.float32), size, interpolation=cv2.INTER_AREA)
            weight = cv2.resize(valid.astype(np.float32), size, interpolation=cv2.INTER_AREA)
            levels.append(np.divide(total, weight, out=np.full(total.shape, np.nan, np.float32), where=weight > 0))
        else:
            levels.append(np.ascontiguousarray(a[::2, ::2]))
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


def _write_levels(path: Path, levels: list[np.ndarray], options: dict, main_tags: list, overview_tags: list) -> None:
    """Write ``levels`` (full resolution first) in the COG layout of the
    module docstring: tifffile writes every IFD with its tiles' byte counts
    and no data, the tiles follow (the smallest level's first) and each
    IFD's TileOffsets are set through tifffile (same count, in place)."""
    tiles = [_encoded_tiles(level, options) for level in levels]
    size = sum(len(t) for level in tiles for t in level)
    with _GeoTiffWriter(path, bigtiff=size > 2**32 - 2**26) as tif:
        for k, (level, encoded) in enumerate(zip(levels, tiles)):
            tif.write(iter([(b"", len(t)) for t in encoded]), shape=level.shape, dtype=level.dtype,
                      subfiletype=1 if k else 0, software="stereo" if k == 0 else False, metadata=None,
                      extratags=overview_tags if k else main_tags, **options)
    offsets = [None] * len(levels)
    with open(path, "ab") as fh:
        for k in reversed(range(len(levels))):
            start = fh.tell()
            offsets[k] = np.cumsum([start] + [len(t) for t in tiles[k][:-1]]).tolist()
            fh.write(b"".join(tiles[k]))
    with tifffile.TiffFile(path, mode="r+") as tif:
        for page, values in zip(tif.pages, offsets):
            page.tags[TILE_OFFSETS].overwrite(values)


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
    if compression not in ("deflate", "lzw", None):
        raise InputError(f"write_geotiff: compression must be 'deflate', 'lzw' or None, got {compression!r}")
    extratags = _geotiff_tags(grid, arr.dtype, nodata, description, unit)
    nodata_text = _nodata_text(nodata, arr.dtype)
    codec = {"deflate": "zlib", "lzw": "lzw", None: None}[compression]
    options = {"photometric": "minisblack", "compression": codec, "predictor": codec is not None,
               "tile": (_TILE, _TILE)}
    overview_tags = [tag for tag in extratags if tag[0] == GDAL_NODATA]
    # A float layer's NaN and nodata cells are both no data: left out of the
    # overviews' averages and stored as the nodata value.
    number = nodata_text is not None and np.issubdtype(arr.dtype, np.floating) and not math.isnan(float(nodata))
    if number:
        arr = np.where(arr == np.float32(nodata), np.nan, arr).astype(arr.dtype)
    levels = overview_levels(np.ascontiguousarray(arr))
    if number:
        levels = [np.where(np.isnan(level), np.float32(nodata), level).astype(arr.dtype) for level in levels]
    try:
        _write_levels(path, levels, options, extratags, overview_tags)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write GeoTIFF ({exc.strerror or exc})") from None
    return path


def _tiles_of_strips(strips, width: int, tile: int):
    """Tiles ``(tile, tile)`` (the last ones of a row or column smaller; tifffile
    pads them), row by row, of strips each a multiple of ``tile`` rows high
    but the last."""
    short = False
    for strip in strips:
        if short or strip.ndim != 2 or strip.shape[1] != width:
            raise InputError(f"write_geotiff_strips: expected strips of {width} columns, each a multiple of {tile} "
                             f"rows high but the last, got shape {strip.shape}")
        short = strip.shape[0] % tile != 0
        for band in range(0, strip.shape[0], tile):
            rows = strip[band: band + tile]
            for c0 in range(0, width, tile):
                yield np.ascontiguousarray(rows[:, c0: c0 + tile])


def write_geotiff_strips(path, strips, grid: GeoGrid, dtype=np.float32, nodata=math.nan, *,
                         description: str | None = None, unit: str | None = None) -> Path:
    """:func:`write_geotiff` of a raster given by strips of rows (an iterable
    of ``(rows, grid.width)`` arrays of ``dtype``, each a multiple of the
    256-cell tile high but the last), never held whole; Deflate with the
    predictor. The same tags and tiles, but no overviews (they would need the
    whole raster): a tiled GeoTIFF, not a Cloud-Optimized one, for rasters
    too large to hold, such as a large synthetic pair's truth DEM."""
    path = Path(path)
    dtype = np.dtype(dtype)
    if dtype not in _WRITE_DTYPES:
        raise InputError(f"write_geotiff_strips: expected one of {sorted(str(d) for d in _WRITE_DTYPES)}, got {dtype}")
    extratags = _geotiff_tags(grid, dtype, nodata, description, unit)
    # A float layer's NaN cells are stored as a numeric nodata, as write_geotiff does.
    number = (_nodata_text(nodata, dtype) is not None and np.issubdtype(dtype, np.floating)
              and not math.isnan(float(nodata)))

    def tiles():
        for tile in _tiles_of_strips(strips, grid.width, _TILE):
            tile = tile.astype(dtype, copy=False)
            yield np.where(np.isnan(tile), dtype.type(nodata), tile).astype(dtype) if number else tile

    try:
        with _GeoTiffWriter(path, bigtiff=grid.width * grid.height * dtype.itemsize > 2**32 - 2**26) as tif:
            tif.write(tiles(), shape=grid.shape, dtype=dtype, photometric="minisblack", compression="zlib",
                      predictor=True, tile=(_TILE, _TILE), metadata=None, software="stereo", extratags=extratags)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write GeoTIFF ({exc.strerror or exc})") from None
    return path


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
