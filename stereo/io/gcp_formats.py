"""Ground control files of other programs, read into the table of ``gcps.csv``.

Owns one reader per format (:data:`FORMATS`), each giving a
:class:`~stereo.io.pairfolder.GcpTable` whose rows keep the line of the
user's file, so that :func:`~stereo.io.pairfolder.check_gcp_table` names
that file and line in every message, and the CRS the coordinates are in:

* ``csv``: the contract's own ``gcps.csv`` (``id,x,y,z,image,u,v``, image
  ``left``/``right``/``third``), coordinates in the working CRS.
* ``odm``: OpenDroneMap's ``gcp_list.txt``. The first line is the CRS (a
  PROJ string ``+proj=...``, ``EPSG:<code>`` or ``WGS84 UTM <zone><N|S>``,
  as ODM's ``parse_srs_header`` reads it); every other line that is not
  blank or a ``#`` comment is ``geo_x geo_y geo_z im_x im_y image_name
  [gcp_name] [extra ...]``, separated by spaces or tabs. Rows without a
  ``gcp_name`` are one point per distinct ``geo_x geo_y geo_z`` (as ODM
  groups them), named ``gcp<k>`` in order of first appearance.
* ``asp``: the Ames Stereo Pipeline's ``.gcp`` (its ``bundle_adjust``
  documentation, "Ground control points"): one point per line, ``id lat lon
  height x_sigma y_sigma z_sigma`` then, per image that sees it, ``image col
  row col_sigma row_sigma``, separated by spaces or commas; ``#`` starts a
  comment line. Latitude and longitude are degrees and the height is metres
  above the datum, which ASP takes from ``--datum`` and is WGS84 for the
  Earth: the coordinates are EPSG:4979 (WGS 84, 3-D). The sigmas are read
  as numbers and not used (every GCP counts alike, as in ``gcps.csv``).

Pixels: all three put ``(0, 0)`` at the centre of the top-left pixel, the
convention of the ``stereo`` package, so no shift is applied. ODM passes the
clicks to OpenSfM, whose ``normalized_image_coordinates`` adds half a pixel
to them before centring; ASP's columns and rows are Vision Workbench pixel
coordinates, whose (0, 0) is "the center of the upper left hand pixel" (VW's
``GeoReference.h``). Both count columns rightwards and rows downwards.

Images are named in ODM and ASP rows by file name; a row's name is matched
to a view by its last path component against those of the images given
(``--left``, ``--right``, ``--third``), and observations of other images are
skipped and counted (:attr:`GcpFile.skipped`).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyproj
from pyproj.exceptions import CRSError

from stereo.errors import InputError, InputFileError
from stereo.io.pairfolder import GcpTable, read_gcp_table

FORMATS = ("csv", "odm", "asp")
# The CRS of an ASP file: latitude, longitude (read in that order, given to pyproj as longitude first) and the
# height above the WGS84 ellipsoid.
ASP_CRS = "EPSG:4979"
_ODM_HEADER = "the coordinate system: a PROJ string (+proj=...), EPSG:<code> or 'WGS84 UTM <zone><N|S>'"
_ODM_ROW = "geo_x geo_y geo_z im_x im_y image_name [gcp_name] [extra ...]"
_ASP_ROW = "id lat lon height x_sigma y_sigma z_sigma, then image col row col_sigma row_sigma per image"
_UTM = re.compile(r"^(\d{1,2})([NS])$", re.IGNORECASE)
_ASP_SPLIT = re.compile(r"[,\s]+")
# Characters a gcps.csv id cannot hold (it is written unquoted).
_BAD_ID = re.compile(r'[,"]')


@dataclass(frozen=True, eq=False)
class GcpFile:
    """A GCP file read for the views given.

    Attributes
    ----------
    table : GcpTable
        The observations of the views, ``image`` the view name.
    crs : pyproj.CRS or None
        The CRS of ``table.world_xyz`` (None for ``csv``: the working CRS).
    crs_text : str or None
        The CRS as the file gave it (for messages).
    skipped : int
        Observations of other images, left out.
    skipped_images : tuple of str
        Those images' names, in order of first appearance.
    """

    table: GcpTable
    crs: pyproj.CRS | None
    crs_text: str | None
    skipped: int
    skipped_images: tuple[str, ...]


def read_gcp_file(path, fmt: str, images: Mapping[str, str]) -> GcpFile:
    """Read ``path`` in format ``fmt`` (one of :data:`FORMATS`).

    ``images`` maps each view given (``left``, ``right``, optionally
    ``third``) to its image file's path or name; ODM and ASP rows are
    matched to views by file name. Raises :class:`InputError` naming the
    file and line of the first bad row and what was expected.
    """
    path = Path(path)
    if fmt not in FORMATS:
        raise InputError(f"--gcp-format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "csv":
        return GcpFile(read_gcp_table(path), None, None, 0, ())
    names = _view_names(images)
    lines = _text_lines(path, _ODM_ROW if fmt == "odm" else _ASP_ROW)
    return _read_odm(path, lines, names) if fmt == "odm" else _read_asp(path, lines, names)


def _view_names(images: Mapping[str, str]) -> dict[str, str]:
    """``{file name: view}``; two views may not share a file name."""
    names: dict[str, str] = {}
    for view, image in images.items():
        name = os.path.basename(os.fspath(image))
        if name in names:
            raise InputError(f"--{names[name]} and --{view} are both named {name!r}; GCP files name images by "
                             "file name, so expected images of different names")
        names[name] = view
    return names


def _text_lines(path: Path, expected: str) -> list[tuple[int, str]]:
    """``(line number, stripped text)`` of the lines that are neither blank nor ``#`` comments."""
    if not path.is_file():
        raise InputFileError(f"{path}: file not found; expected ground control points, rows of {expected}")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputFileError(f"{path}: not a UTF-8 text file; expected rows of {expected}") from None
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read ({exc.strerror or exc})") from None
    rows = [(i, line.strip()) for i, line in enumerate(text.splitlines(), start=1)]
    return [(i, line) for i, line in rows if line and not line.startswith("#")]


def _number(path: Path, line: int, field: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value):
        raise InputError(f"{path}: line {line}, field {field}: expected a finite number, got {text!r}")
    return value


def _check_id(path: Path, line: int, point_id: str, what: str) -> str:
    if _BAD_ID.search(point_id):
        raise InputError(f"{path}: line {line}, {what}: expected a name without commas or quotes, got {point_id!r}")
    return point_id


def _table(path: Path, rows: list[tuple], names: Mapping[str, str]) -> tuple[GcpTable, int, tuple[str, ...]]:
    """The table of ``rows`` ``(line, id, x, y, z, image name, u, v)`` naming a view; the others counted."""
    kept = [row for row in rows if os.path.basename(row[5]) in names]
    others = tuple(dict.fromkeys(row[5] for row in rows if os.path.basename(row[5]) not in names))
    found = list(dict.fromkeys(names[os.path.basename(row[5])] for row in kept))
    if len(found) < 2 and others:  # the usual cause: an image given under another name than the file's rows use
        listed = ", ".join(repr(n) for n in names)
        seen = ", ".join(repr(n) for n in others[:5]) + (", ..." if len(others) > 5 else "")
        which = f"only the {found[0]} image" if found else "none"
        raise InputError(f"{path}: of the images given ({listed}) the rows name {which}, and otherwise {seen}; "
                         "expected rows naming two of them or more by their file names")
    lines = np.array([row[0] for row in kept], dtype=int)
    ids = np.array([row[1] for row in kept], dtype=str)
    xyz = np.array([row[2:5] for row in kept], dtype=float)  # (M, 3)
    image = np.array([names[os.path.basename(row[5])] for row in kept], dtype=str)
    uv = np.array([row[6:8] for row in kept], dtype=float)  # (M, 2)
    return GcpTable(path, lines, ids, image, xyz, uv), len(rows) - len(kept), others


# ----------------------------------------------------------------- OpenDroneMap


def odm_crs(text: str, path: Path, line: int) -> pyproj.CRS:
    """The CRS of a ``gcp_list.txt`` header line, as ODM reads it."""
    words = text.split()
    utm = _UTM.match(words[2]) if len(words) == 3 and [w.upper() for w in words[:2]] == ["WGS84", "UTM"] else None
    try:
        if utm is not None and 1 <= int(utm[1]) <= 60:
            return pyproj.CRS.from_epsg((32600 if utm[2].upper() == "N" else 32700) + int(utm[1]))
        if "+proj" in text:
            return pyproj.CRS.from_proj4(text.strip("'\""))
        if text.lower().startswith("epsg:"):
            return pyproj.CRS.from_user_input(text)
    except CRSError as exc:
        reason = " ".join(str(exc).split())
        raise InputError(f"{path}: line {line}: {text!r} is not a CRS that PROJ knows ({reason}); expected "
                         f"{_ODM_HEADER}") from None
    raise InputError(f"{path}: line {line}: expected {_ODM_HEADER} on the first line, got {text!r}")


def _read_odm(path: Path, lines: list[tuple[int, str]], names: Mapping[str, str]) -> GcpFile:
    if not lines:
        raise InputError(f"{path}: empty file; expected {_ODM_HEADER} on the first line, then rows of {_ODM_ROW}")
    (header_line, header), body = lines[0], lines[1:]
    crs = odm_crs(header, path, header_line)
    rows, unnamed = [], {}
    fields = ("geo_x", "geo_y", "geo_z", "im_x", "im_y")
    for line, text in body:
        words = text.split()
        if len(words) < 6:
            raise InputError(f"{path}: line {line}: expected at least 6 values separated by spaces or tabs "
                             f"({_ODM_ROW}), got {len(words)}")
        x, y, z, u, v = (_number(path, line, f, w) for f, w in zip(fields, words))
        if len(words) > 6:
            point_id = _check_id(path, line, words[6], "field gcp_name")
        else:  # ODM's own grouping: the rows of one point share its coordinates
            point_id = unnamed.setdefault((x, y, z), f"gcp{len(unnamed) + 1}")
        rows.append((line, point_id, x, y, z, words[5], u, v))
    if not rows:
        raise InputError(f"{path}: no ground control rows after the coordinate system; expected rows of {_ODM_ROW}")
    table, skipped, others = _table(path, rows, names)
    return GcpFile(table, crs, header, skipped, others)


# ----------------------------------------------------------------- Ames Stereo Pipeline


def _read_asp(path: Path, lines: list[tuple[int, str]], names: Mapping[str, str]) -> GcpFile:
    rows = []
    point = ("lat", "lon", "height", "x_sigma", "y_sigma", "z_sigma")
    view = ("col", "row", "col_sigma", "row_sigma")
    for line, text in lines:
        words = [w for w in _ASP_SPLIT.split(text) if w]
        if len(words) < 12 or (len(words) - 7) % 5:
            raise InputError(f"{path}: line {line}: expected {_ASP_ROW} (7 + 5 k values separated by spaces or "
                             f"commas), got {len(words)}")
        point_id = _check_id(path, line, words[0], "field id")
        lat, lon, height, *_ = (_number(path, line, f, w) for f, w in zip(point, words[1:7]))
        if not (-90 <= lat <= 90 and -180 <= lon <= 360):
            raise InputError(f"{path}: line {line}: lat, lon = ({lat:g}, {lon:g}); expected degrees, latitude "
                             "-90 to 90 then longitude -180 to 360")
        for k in range(7, len(words), 5):
            group = k // 5  # 1 for the first image, as ASP's documentation counts
            col, row, *_ = (_number(path, line, f"{f}{group}", w) for f, w in zip(view, words[k + 1:k + 5]))
            rows.append((line, point_id, lon, lat, height, words[k], col, row))
    if not rows:
        raise InputError(f"{path}: no ground control rows; expected rows of {_ASP_ROW}")
    table, skipped, others = _table(path, rows, names)
    return GcpFile(table, pyproj.CRS.from_user_input(ASP_CRS), ASP_CRS, skipped, others)
