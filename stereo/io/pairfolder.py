"""The pair folder of ``CONTRACT.md``: reading it with every check, writing it.

Owns the folder layout (``left.*``, ``right.*``, optional ``third.*``,
``tiepoints.csv``, ``tiepoints_third.csv``, ``gcps.csv``, ``pair.yaml``,
``truth/``), the exact CSV headers and the validation of their contents.
Every problem raises :class:`InputError` or :class:`InputFileError` with a
one-line message naming the file, the 1-based line (or the key) and what is
expected. Config overrides in ``pair.yaml`` are passed through unchecked:
the config loader validates them.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from stereo.config import read_yaml
from stereo.errors import ConfigError, InputError, InputFileError
from stereo.geometry.checks import in_line
from stereo.io.crs import check_extent, check_gcp_coordinates, gcps_to_working, parse_crs, parse_gcp_crs
from stereo.io.geotiff import GeoGrid, write_geotiff
from stereo.io.images import IMAGE_SUFFIXES, Image, ImageFile, open_image_file, read_image, write_image
from stereo.io.run_geometry import read_json

VIEWS = ("left", "right", "third")
TIEPOINT_COLUMNS = ("u_left", "v_left", "u_right", "v_right")
TIEPOINT_THIRD_COLUMNS = ("u_left", "v_left", "u_third", "v_third")
GCP_COLUMNS = ("id", "x", "y", "z", "image", "u", "v")
MIN_TIEPOINTS = 4
MIN_GCP_IDS = 8
# Rows of one GCP id must agree on x, y, z; gcps.csv holds metres to 4 decimals.
WORLD_TOLERANCE_M = 1e-4
_IMAGE_NAMES = ", ".join(IMAGE_SUFFIXES)


@dataclass(frozen=True, eq=False)
class GroundControl:
    """Ground control observations, one row per (point, image).

    Attributes
    ----------
    ids : (M,) str array
        Point id of each observation.
    world_xyz : (M, 3) float array
        World x, y, z of the point (repeated on each of its rows).
    image : (M,) str array
        ``'left'``, ``'right'`` or ``'third'``.
    uv : (M, 2) float array
        Pixel position in that image.
    """

    ids: np.ndarray
    world_xyz: np.ndarray
    image: np.ndarray
    uv: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids).astype(str).reshape(-1)
        image = np.asarray(self.image).astype(str).reshape(-1)
        xyz = np.asarray(self.world_xyz, dtype=float)
        uv = np.asarray(self.uv, dtype=float)
        m = len(ids)
        if xyz.shape != (m, 3) or uv.shape != (m, 2) or image.shape != (m,):
            raise InputError(
                f"GroundControl: expected ids (M,), world_xyz (M, 3), image (M,), uv (M, 2); got {ids.shape}, "
                f"{xyz.shape}, {image.shape}, {uv.shape}"
            )
        for name, value in (("ids", ids), ("world_xyz", xyz), ("image", image), ("uv", uv)):
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.ids)

    def select(self, image: str) -> GroundControl:
        """The observations in one image."""
        keep = self.image == image
        return GroundControl(self.ids[keep], self.world_xyz[keep], self.image[keep], self.uv[keep])

    def by_point(self, views: Sequence[str] = ("left", "right")) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The observations grouped by point and indexed by view.

        Returns
        -------
        ids : (K,) str array
            Distinct point ids, in order of first appearance.
        world_xyz : (K, 3) array
        uv : (K, V, 2) array
            ``uv[k, i]`` is point ``k`` in image ``views[i]``, NaN where the
            point is not observed in that image.
        """
        _, first, inverse = np.unique(self.ids, return_index=True, return_inverse=True)
        order = np.argsort(first)
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        point = rank[inverse]  # row -> index of its point in first-appearance order
        uv = np.full((len(first), len(views), 2), np.nan)
        for i, view in enumerate(views):
            rows = self.image == view
            uv[point[rows], i] = self.uv[rows]
        return self.ids[first[order]], self.world_xyz[first[order]], uv


@dataclass(frozen=True, eq=False)
class Pair:
    """A pair (or triplet) folder, read and checked.

    ``tiepoints`` is ``(uv_left, uv_right)``, two ``(N, 2)`` arrays, or
    None without ``tiepoints.csv``; ``tiepoints_third`` is ``(uv_left,
    uv_third)`` or None (no third image, or no ``tiepoints_third.csv``). ``truth_cameras``
    maps view names to ``3x4`` arrays (from ``truth/cameras.json``, else the
    near-truth ``truth/cameras_fit.json`` of real data; ``truth_cameras_path``
    says which). ``config_overrides`` holds the keys of ``pair.yaml`` other
    than ``crs``, ``gcp_crs`` and ``dem_resolution``. ``gcp_crs`` is the CRS
    that ``gcps.csv`` is written in when ``pair.yaml`` names one (``gcps``
    are then converted to ``crs_epsg``). ``truth_problem`` says why an
    unreadable truth cameras file was left out (``truth_cameras`` is then None).
    """

    folder: Path
    left: Image | ImageFile
    right: Image | ImageFile
    third: Image | ImageFile | None
    tiepoints: tuple[np.ndarray, np.ndarray] | None
    tiepoints_third: tuple[np.ndarray, np.ndarray] | None
    gcps: GroundControl
    crs_epsg: int | None
    dem_resolution: float | None
    config_overrides: dict = field(default_factory=dict)
    truth_dem: Path | None = None
    truth_cameras: dict[str, np.ndarray] | None = None
    ref_dsm: Path | None = None
    truth_cameras_path: Path | None = None
    truth_problem: str | None = None
    gcp_crs: str | None = None

    def check_dem_extent(self, xyz: np.ndarray) -> None:
        """Refuse DEM points ``xyz`` (N, 3) whose extent leaves the area of
        use of the pair's CRS, before the grid is made
        (:func:`stereo.io.crs.check_extent`; nothing for a local frame)."""
        xy = np.asarray(xyz, dtype=float)[:, :2]  # (N, 2)
        if len(xy):
            check_extent((*xy.min(axis=0), *xy.max(axis=0)), self.crs_epsg,
                         f"{Path(self.folder) / 'pair.yaml'}: crs", "the DEM's points")

    @property
    def views(self) -> tuple[str, ...]:
        """``('left', 'right')`` or ``('left', 'right', 'third')``."""
        return VIEWS if self.third is not None else VIEWS[:2]

    @property
    def images(self) -> tuple[Image, ...]:
        """The images in the order of :attr:`views`."""
        return tuple(getattr(self, name) for name in self.views)


# ----------------------------------------------------------------- reading


def _find_images(folder: Path) -> dict[str, Path | None]:
    """``{view: path or None}``; exactly one ``<view>.<ext>`` may exist."""
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.stem in VIEWS]
    found: dict[str, Path | None] = {}
    for name in VIEWS:
        candidates = sorted(p for p in files if p.stem == name)
        if len(candidates) > 1:
            listed = ", ".join(p.name for p in candidates)
            raise InputFileError(f"{folder}: the {name} image is ambiguous ({listed}); keep exactly one {name}.*")
        found[name] = candidates[0] if candidates else None
        if found[name] is None and name != "third":
            raise InputFileError(f"{folder}: no {name} image; expected {name}.<ext> with ext one of {_IMAGE_NAMES}")
    return found


def _resolve_views(folder: Path, views, third: Path | None) -> tuple[str, ...]:
    if views is None:
        return VIEWS if third is not None else VIEWS[:2]
    chosen = tuple(views) if not isinstance(views, str) else (views,)
    if chosen not in (VIEWS, VIEWS[:2]):
        raise InputError(f"views: expected ('left', 'right') or ('left', 'right', 'third'), got {chosen!r}")
    if "third" in chosen and third is None:
        raise InputFileError(f"{folder}: views include 'third' but there is no third.<ext> ({_IMAGE_NAMES})")
    return chosen


def read_user_text(path: Path, expected: str, expected_text: str) -> str:
    """The text of a user's UTF-8 file (a byte-order mark allowed); a missing,
    non-UTF-8 or unreadable file is an :class:`InputFileError` naming it and,
    for the first two, what was ``expected`` of it (``expected_text`` once it
    is there but not text)."""
    if not path.is_file():
        raise InputFileError(f"{path}: file not found; expected {expected}")
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputFileError(f"{path}: not a UTF-8 text file; expected {expected_text}") from None
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _read_table(path: Path, columns: tuple[str, ...], what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(lines (R,), cells (R, C) str)`` of a CSV with exactly ``columns``.

    Blank lines are skipped; fields are stripped of surrounding whitespace;
    ``lines`` are the 1-based line numbers of the rows.
    """
    header = ",".join(columns)
    text = read_user_text(path, f"{what} as a CSV with header {header}", f"a CSV with header {header}")
    reader = csv.reader(io.StringIO(text))
    lines, cells, seen_header = [], [], False
    try:
        for fields in reader:
            fields = [f.strip() for f in fields]
            if not any(fields):
                continue
            if not seen_header:
                _check_header(path, reader.line_num, tuple(fields), columns)
                seen_header = True
                continue
            if len(fields) != len(columns):
                raise InputError(
                    f"{path}: line {reader.line_num}: expected {len(columns)} comma-separated values ({header}), "
                    f"got {len(fields)}"
                )
            lines.append(reader.line_num)
            cells.append(fields)
    except csv.Error as exc:
        raise InputError(f"{path}: line {reader.line_num}: malformed CSV ({exc})") from None
    if not seen_header:
        raise InputError(f"{path}: empty file; expected {what} as a CSV with header {header}")
    return np.array(lines, dtype=int), np.array(cells, dtype=str).reshape(-1, len(columns))


def _check_header(path: Path, line: int, got: tuple[str, ...], columns: tuple[str, ...]) -> None:
    if got == columns:
        return
    missing = [c for c in columns if c not in got]
    extra = [c for c in got if c not in columns]
    problems = []
    if missing:
        problems.append("missing " + ", ".join(missing))
    if extra:
        problems.append("unexpected " + ", ".join(repr(c) for c in extra))
    if not problems:
        problems.append("columns out of order or repeated")
    raise InputError(
        f"{path}: line {line}: expected the header {','.join(columns)}, got {','.join(got)} ({'; '.join(problems)})"
    )


def _numbers(path: Path, lines: np.ndarray, cells: np.ndarray, columns: tuple[str, ...],
             names: tuple[str, ...]) -> np.ndarray:
    """The ``names`` columns of ``cells`` as a finite ``(R, len(names))`` array."""
    out = np.empty((len(cells), len(names)))
    for k, name in enumerate(names):
        column = cells[:, columns.index(name)]
        try:
            out[:, k] = column.astype(float)
        except ValueError:
            row = next(i for i, text in enumerate(column) if not _is_number(text))
            raise InputError(
                f"{path}: line {lines[row]}, column {name}: expected a number, got {str(column[row])!r}"
            ) from None
        bad = ~np.isfinite(out[:, k])
        if bad.any():
            row = int(np.argmax(bad))
            raise InputError(
                f"{path}: line {lines[row]}, column {name}: expected a finite number, got {str(column[row])!r}"
            )
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _check_inside(path: Path, lines: np.ndarray, uv: np.ndarray, image: Image, name: str, what: str) -> None:
    outside = ~image.contains(uv)
    if outside.any():
        i = int(np.argmax(outside))
        raise InputError(
            f"{path}: line {lines[i]}: {what} ({uv[i, 0]:g}, {uv[i, 1]:g}) is outside the {name} image "
            f"({image.width}x{image.height} pixels: u in [-0.5, {image.width - 0.5:g}], "
            f"v in [-0.5, {image.height - 0.5:g}])"
        )


def _read_tiepoints(path: Path, columns: tuple[str, ...], images: tuple[Image, Image],
                    names: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
    lines, cells = _read_table(path, columns, "tie points")
    values = _numbers(path, lines, cells, columns, columns)
    if len(values) < MIN_TIEPOINTS:
        raise InputError(f"{path}: at least {MIN_TIEPOINTS} tie points are needed, got {len(values)}")
    pairs = (values[:, :2], values[:, 2:])
    for uv, image, name in zip(pairs, images, names):
        _check_inside(path, lines, uv, image, name, "tie point")
        _check_spread(path, lines, uv, name)
    return pairs


def _optional_tiepoints(path: Path, columns: tuple[str, ...], images: tuple[Image, Image],
                        names: tuple[str, str]) -> tuple[np.ndarray, np.ndarray] | None:
    """The tie points of ``path``, or None when the file is absent (the
    matcher then finds them, :func:`stereo.match.sparse.automatic_tiepoints`)."""
    if not path.exists():
        return None
    return _read_tiepoints(path, columns, images, names)


def read_tiepoints(path, left: Image, other: Image, other_name: str = "right") -> tuple[np.ndarray, np.ndarray]:
    """``(uv_left, uv_other)`` of a ``tiepoints.csv`` (``other_name``
    ``'right'``) or ``tiepoints_third.csv`` (``'third'``) anywhere, with
    every check of :func:`read_pair` against the two images."""
    columns = TIEPOINT_COLUMNS if other_name == "right" else TIEPOINT_THIRD_COLUMNS
    return _read_tiepoints(Path(path), columns, (left, other), ("left", other_name))


# Tie points closer than this (px) are the same point.
SAME_POINT_PX = 0.5


def _check_spread(path: Path, lines: np.ndarray, uv: np.ndarray, name: str) -> None:
    """Refuse tie points that cannot fix M_I in the ``name`` image: fewer than
    :data:`MIN_TIEPOINTS` distinct ones, or all of them on one line."""
    key = np.floor(uv / SAME_POINT_PX).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    if len(first) < MIN_TIEPOINTS:
        i = int(np.argmax(first[inverse] != np.arange(len(uv))))
        raise InputError(
            f"{path}: lines {lines[first[inverse[i]]]} and {lines[i]} are the same point of the {name} image "
            f"({uv[i, 0]:g}, {uv[i, 1]:g}); at least {MIN_TIEPOINTS} distinct tie points are needed"
        )
    if in_line(uv):
        raise InputError(f"{path}: the tie points lie on one line in the {name} image; at least "
                         f"{MIN_TIEPOINTS} spread over the overlap, three of them not in line, are needed")


@dataclass(frozen=True, eq=False)
class GcpTable:
    """GCP observations as read from a file, before any check: one row per
    (point, image), with the line of the file each row came from.

    The readers of :mod:`stereo.io.gcp_formats` (OpenDroneMap, Ames Stereo
    Pipeline) give this table too, so that :func:`check_gcp_table` names the
    user's own file and line in every message.

    Attributes
    ----------
    path : Path
        The file, named in messages.
    lines : (M,) int array
        The 1-based line of each row.
    ids, image : (M,) str arrays
        Point id; view name (``'left'``, ``'right'``, ``'third'``) or, before
        checking, whatever the file said.
    world_xyz : (M, 3) float array
        In the file's CRS (converted by :func:`check_gcp_table` with ``gcp_crs``).
    uv : (M, 2) float array
        Pixels, the convention of the ``stereo`` package.
    """

    path: Path
    lines: np.ndarray
    ids: np.ndarray
    image: np.ndarray
    world_xyz: np.ndarray
    uv: np.ndarray

    def select(self, keep: np.ndarray) -> GcpTable:
        """The rows flagged in ``keep`` (M,) bool."""
        return GcpTable(self.path, self.lines[keep], self.ids[keep], self.image[keep], self.world_xyz[keep],
                        self.uv[keep])


def read_gcp_table(path) -> GcpTable:
    """The rows of a ``gcps.csv`` (header ``id,x,y,z,image,u,v``), every
    number checked; the image names are checked by :func:`check_gcp_table`."""
    path = Path(path)
    lines, cells = _read_table(path, GCP_COLUMNS, "ground control points")
    ids, image = cells[:, 0], cells[:, 4]
    if (ids == "").any():
        raise InputError(f"{path}: line {lines[int(np.argmax(ids == ''))]}, column id: expected a point id, got ''")
    values = _numbers(path, lines, cells, GCP_COLUMNS, ("x", "y", "z", "u", "v"))
    return GcpTable(path, lines, ids, image, values[:, :3], values[:, 3:])


_NO_THIRD = f"the folder has no third image (third.<ext>, ext one of {_IMAGE_NAMES})"


def check_gcp_table(table: GcpTable, images: Mapping[str, Image], ignored: tuple[str, ...] = (),
                    epsg: int | None = None, gcp_crs=None, no_third: str = _NO_THIRD) -> GroundControl:
    """Ground control from a :class:`GcpTable`, after every check.

    Rows naming an ``ignored`` view (a third image present in the folder but
    not used) are dropped; a row naming a view that is neither in ``images``
    nor ignored is refused (``no_third`` says why for ``'third'``). With a
    ``gcp_crs`` (a pyproj CRS) the coordinates are converted to
    EPSG:``epsg`` first; then each id must have one x, y, z and one row per
    image, every observation must lie on its image, at least
    :data:`MIN_GCP_IDS` ids in two images or more, and the coordinates must
    fit the CRS (:func:`stereo.io.crs.check_gcp_coordinates`).
    """
    path, lines, ids, image = table.path, table.lines, table.ids, table.image
    known = np.isin(image, list(images) + list(ignored))
    if not known.all():
        i = int(np.argmax(~known))
        if image[i] == "third":
            raise InputError(f"{path}: line {lines[i]}, column image: 'third' but {no_third}")
        names = " or ".join(repr(n) for n in images)
        raise InputError(f"{path}: line {lines[i]}, column image: expected {names}, got {str(image[i])!r}")
    keep = ~np.isin(image, list(ignored))
    lines, ids, image = lines[keep], ids[keep], image[keep]
    xyz, uv = table.world_xyz[keep], table.uv[keep]
    if gcp_crs is not None:
        xyz = gcps_to_working(xyz, gcp_crs, epsg, path, lines)

    _, first, inverse = np.unique(np.char.add(np.char.add(ids, "\n"), image), return_index=True, return_inverse=True)
    repeated = first[inverse] != np.arange(len(ids))
    if repeated.any():
        i = int(np.argmax(repeated))
        raise InputError(
            f"{path}: line {lines[i]}: GCP {str(ids[i])!r} is observed in the {image[i]} image twice "
            f"(lines {lines[first[inverse[i]]]} and {lines[i]}); expected one row per point and image"
        )
    _, first, inverse = np.unique(ids, return_index=True, return_inverse=True)
    reference = first[inverse]
    differs = np.abs(xyz - xyz[reference]).max(axis=1) > WORLD_TOLERANCE_M
    if differs.any():
        i = int(np.argmax(differs))
        j = reference[i]
        raise InputError(
            f"{path}: line {lines[i]}: GCP {str(ids[i])!r} has x, y, z = {_xyz(xyz[i])} but line {lines[j]} gives "
            f"{_xyz(xyz[j])}; expected the same world coordinates on every row of one id"
        )
    for name, img in images.items():
        rows = image == name
        _check_inside(path, lines[rows], uv[rows], img, name, "GCP observation")
    if len(first) < MIN_GCP_IDS:
        raise InputError(f"{path}: at least {MIN_GCP_IDS} distinct GCP ids are needed, got {len(first)}")
    if len(set(image.tolist())) < 2:
        raise InputError(f"{path}: every observation is in the {image[0]} image; the GCPs must be seen in two "
                         "images or more (a camera of its own for each view is fitted to them)")
    check_gcp_coordinates(path, lines, ids, xyz, image, uv, epsg)
    return GroundControl(ids, xyz, image, uv)


def _read_gcps(path: Path, images: dict[str, Image], ignored: tuple[str, ...], epsg: int | None = None,
               gcp_crs=None) -> GroundControl:
    """Ground control from ``gcps.csv`` (:func:`read_gcp_table`, then :func:`check_gcp_table`)."""
    return check_gcp_table(read_gcp_table(path), images, ignored, epsg, gcp_crs)


def _xyz(p: np.ndarray) -> str:
    return f"({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f})"


def _read_pair_yaml(path: Path) -> tuple[int | None, float | None, dict, tuple | None]:
    """``(crs_epsg, dem_resolution, other keys, gcp_crs)`` of ``pair.yaml``
    (optional); ``gcp_crs`` is ``(its text, its pyproj CRS)`` or None."""
    if not path.exists():
        return None, None, {}, None
    try:
        data = read_yaml(path, "the pair's settings")
    except ConfigError as exc:
        raise InputFileError(f"{exc}; expected keys such as crs: \"EPSG:32740\"") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(
            f"{path}: expected a mapping of keys (crs, dem_resolution, config overrides), got a {type(data).__name__}"
        )
    bad_key = next((k for k in data if not isinstance(k, str)), None)
    if bad_key is not None:
        raise InputError(f"{path}: keys must be strings, got {bad_key!r}")
    data = dict(data)
    epsg = parse_crs(data.pop("crs", None), f"{path}: crs")
    gcp_text = data.pop("gcp_crs", None)
    gcp_crs = parse_gcp_crs(gcp_text, f"{path}: gcp_crs")
    if gcp_crs is not None and epsg is None:
        raise InputError(f"{path}: gcp_crs: {gcp_text} needs crs, the projected CRS in metres to convert the GCPs "
                         "to; got no crs (or crs: local)")
    resolution = data.pop("dem_resolution", None)
    if resolution is not None:
        if not _is_positive_number(resolution):
            raise InputError(f"{path}: dem_resolution: expected a positive number of metres, got {resolution!r}")
        resolution = float(resolution)
    return epsg, resolution, data, (gcp_text.strip(), gcp_crs) if gcp_crs is not None else None


def _is_positive_number(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0)


def _read_cameras(path: Path) -> dict[str, np.ndarray]:
    """``{view: 3x4 array}`` from a truth cameras JSON file."""
    data = read_json(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object {{\"left\": 3x4, \"right\": 3x4}}")
    cameras = {}
    for name in VIEWS:
        if name not in data:
            continue
        try:
            P = np.asarray(data[name], dtype=float)
        except (TypeError, ValueError):
            P = np.empty(0)
        if P.shape != (3, 4) or not np.all(np.isfinite(P)):
            raise InputError(f"{path}: {name}: expected a 3x4 matrix (three rows of four finite numbers)")
        cameras[name] = P
    if "left" not in cameras or "right" not in cameras:
        raise InputError(f"{path}: expected cameras 'left' and 'right' (3x4 matrices)")
    return cameras


def read_pair(folder, views=None, max_pixels: int | None = None, lazy: bool = False) -> Pair:
    """Read and check a pair folder.

    Parameters
    ----------
    folder : path-like
    views : None, ``('left', 'right')`` or ``('left', 'right', 'third')``
        None uses the third image when ``third.*`` exists. With two views
        in a triplet folder, the third image, its tie points and its GCP
        rows are not read.
    max_pixels : int or None
        Refuse an image of more pixels from its header, before decoding it
        (``io.max_pixels``).
    lazy : bool
        Leave the pixels in the files: the images are
        :class:`~stereo.io.images.ImageFile` (header only), read by window
        later (a pair too large to hold, :mod:`stereo.match.tiled`).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputFileError(f"{folder}: pair folder not found; expected a folder with left.*, right.*, "
                             "gcps.csv (and tiepoints.csv, or tie points are found)")
    paths = _find_images(folder)
    chosen = _resolve_views(folder, views, paths["third"])
    read = open_image_file if lazy else read_image
    images = {name: read(paths[name], max_pixels) for name in chosen}
    tiepoints = _optional_tiepoints(folder / "tiepoints.csv", TIEPOINT_COLUMNS, (images["left"], images["right"]),
                                    ("left", "right"))
    tiepoints_third = None
    if "third" in chosen:
        tiepoints_third = _optional_tiepoints(folder / "tiepoints_third.csv", TIEPOINT_THIRD_COLUMNS,
                                              (images["left"], images["third"]), ("left", "third"))
    ignored = ("third",) if paths["third"] is not None and "third" not in chosen else ()
    epsg, resolution, overrides, gcp_crs = _read_pair_yaml(folder / "pair.yaml")
    gcps = _read_gcps(folder / "gcps.csv", images, ignored, epsg, gcp_crs[1] if gcp_crs else None)
    truth = folder / "truth"
    cameras_path = next((p for p in (truth / "cameras.json", truth / "cameras_fit.json") if p.is_file()), None)
    truth_cameras, truth_problem = None, None
    if cameras_path is not None:
        try:
            truth_cameras = _read_cameras(cameras_path)
        except InputError as exc:  # the truth is optional: a run goes on without it, scoring needs it
            truth_problem = str(exc)
    return Pair(
        folder=folder,
        left=images["left"],
        right=images["right"],
        third=images.get("third"),
        tiepoints=tiepoints,
        tiepoints_third=tiepoints_third,
        gcps=gcps,
        crs_epsg=epsg,
        dem_resolution=resolution,
        config_overrides=overrides,
        truth_dem=truth / "dem.tif" if (truth / "dem.tif").is_file() else None,
        truth_cameras=truth_cameras,
        truth_problem=truth_problem,
        ref_dsm=truth / "ref_dsm.tif" if (truth / "ref_dsm.tif").is_file() else None,
        truth_cameras_path=cameras_path,
        gcp_crs=gcp_crs[0] if gcp_crs else None,
    )


# ----------------------------------------------------------------- writing


def _as_pairs(tiepoints, name: str) -> np.ndarray:
    """Tie points given as ``(uv_a, uv_b)`` or one ``(N, 4)`` array, as ``(N, 4)``."""
    if isinstance(tiepoints, (tuple, list)) and len(tiepoints) == 2:
        a, b = (np.asarray(t, dtype=float) for t in tiepoints)
        if a.ndim != 2 or a.shape[1] != 2 or a.shape != b.shape:
            raise InputError(f"{name}: expected two (N, 2) arrays, got shapes {a.shape} and {b.shape}")
        values = np.hstack([a, b])
    else:
        values = np.asarray(tiepoints, dtype=float)
        if values.ndim != 2 or values.shape[1] != 4:
            raise InputError(f"{name}: expected (uv_a, uv_b) or an (N, 4) array, got shape {values.shape}")
    if not np.all(np.isfinite(values)):
        raise InputError(f"{name}: has NaN or infinite coordinates")
    return values


def _join_columns(columns: list[np.ndarray]) -> np.ndarray:
    return functools.reduce(lambda a, b: np.char.add(np.char.add(a, ","), b), columns)


def _write_csv(path: Path, header: tuple[str, ...], columns: list[np.ndarray]) -> None:
    rows = _join_columns(columns).tolist()
    path.write_text("\n".join([",".join(header), *rows]) + "\n", encoding="utf-8")


def write_gcps(path, gcps: GroundControl) -> None:
    """Write ``gcps.csv``: world metres with ``%.4f`` (a tenth of a millimetre),
    pixels with ``%.6f``, ids as given (see :func:`write_pair`)."""
    px = functools.partial(np.char.mod, "%.6f")
    metres = functools.partial(np.char.mod, "%.4f")
    xyz, uv = gcps.world_xyz, gcps.uv
    _write_csv(Path(path), GCP_COLUMNS,
               [gcps.ids, metres(xyz[:, 0]), metres(xyz[:, 1]), metres(xyz[:, 2]), gcps.image,
                px(uv[:, 0]), px(uv[:, 1])])


def _write_image_of(path: Path, image, bits: int) -> None:
    if callable(image):
        image(path)
    elif isinstance(image, Image):
        write_image(path, image.data, image.bits)
    else:
        write_image(path, image, bits)


def write_pair(folder, left, right, tiepoints, gcps: GroundControl, crs=None, dem_resolution=None, third=None,
               tiepoints_third=None, extra_yaml: Mapping | None = None, *, bits: int = 8,
               truth_dem: tuple[np.ndarray, GeoGrid] | Callable[[Path], object] | None = None,
               truth_cameras: Mapping[str, np.ndarray] | None = None) -> Path:
    """Write a contract-exact pair folder (created if needed) and return it.

    Parameters
    ----------
    left, right, third : Image, (H, W) / (H, W, 3) array in storage units, or a callable
        Written as Deflate TIFFs ``<view>.tif`` (an :class:`Image` keeps its
        bits, an array uses ``bits``); a callable is called with the path to
        write (a renderer writing by strips), the views in order.
    tiepoints, tiepoints_third : (uv_left, uv_other) or (N, 4) array
        Pixel coordinates, written with ``%.6f``.
    gcps : GroundControl
        World metres written with ``%.4f``, pixels with ``%.6f``, ids as given
        (no commas, quotes or surrounding spaces).
    crs : "EPSG:<code>", an int code, "local" or None
    dem_resolution : float or None
    extra_yaml : mapping of plain values, merged into ``pair.yaml``
    truth_dem : (array, GeoGrid), written as ``truth/dem.tif``, or a callable given that path
    truth_cameras : {view: 3x4}, written as ``truth/cameras.json``
    """
    folder = Path(folder)
    if (third is None) != (tiepoints_third is None):
        raise InputError("write_pair: third and tiepoints_third must be given together")
    views = VIEWS if third is not None else VIEWS[:2]
    pairs = _as_pairs(tiepoints, "tiepoints")
    pairs_third = _as_pairs(tiepoints_third, "tiepoints_third") if third is not None else None
    if not isinstance(gcps, GroundControl):
        raise InputError(f"write_pair: gcps: expected a GroundControl, got {type(gcps).__name__}")
    unknown = ~np.isin(gcps.image, views)
    if unknown.any():
        raise InputError(f"write_pair: gcps: image {str(gcps.image[np.argmax(unknown)])!r} is not one of {views}")
    if not (np.all(np.isfinite(gcps.world_xyz)) and np.all(np.isfinite(gcps.uv))):
        raise InputError("write_pair: gcps: has NaN or infinite coordinates")
    bad_id = next((i for i in gcps.ids if not i or i != i.strip() or any(c in i for c in ',"\n\r')), None)
    if bad_id is not None:
        raise InputError(f"write_pair: gcps: id {str(bad_id)!r} must be non-empty, without commas, quotes or "
                         "surrounding spaces")
    epsg = parse_crs(f"EPSG:{crs}" if isinstance(crs, (int, np.integer)) else crs, "write_pair: crs")
    settings: dict = {}
    if epsg is not None:
        settings["crs"] = f"EPSG:{epsg}"
    if dem_resolution is not None:
        if not _is_positive_number(dem_resolution):
            raise InputError(
                f"write_pair: dem_resolution: expected a positive number of metres, got {dem_resolution!r}"
            )
        settings["dem_resolution"] = float(dem_resolution)
    for key, value in (extra_yaml or {}).items():
        if key in settings or key in ("crs", "dem_resolution"):
            raise InputError(f"write_pair: extra_yaml: {key!r} is set by its own argument")
        settings[key] = value
    try:
        yaml_text = yaml.safe_dump(settings, sort_keys=False) if settings else None
    except yaml.YAMLError as exc:
        raise InputError(f"write_pair: extra_yaml: values must be plain YAML values (str, int, float, bool, "
                         f"list, dict) ({' '.join(str(exc).split())})") from None

    cameras = None
    if truth_cameras is not None:
        cameras = {}
        for name, P in truth_cameras.items():
            P = np.asarray(P, dtype=float)
            if name not in views or P.shape != (3, 4) or not np.all(np.isfinite(P)):
                raise InputError(
                    f"write_pair: truth_cameras: {name!r}: expected a finite 3x4 matrix for one of {views}"
                )
            cameras[name] = P.tolist()
    try:
        _write_folder(folder, views, (left, right, third), bits, pairs, pairs_third, gcps, yaml_text, truth_dem,
                      cameras)
    except InputError:
        raise
    except OSError as exc:
        raise InputFileError(f"{folder}: cannot write the pair folder ({exc.strerror or exc})") from None
    return folder


def _write_folder(folder: Path, views, images, bits, pairs, pairs_third, gcps, yaml_text, truth_dem, cameras) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, image in zip(views, images):
        _write_image_of(folder / f"{name}.tif", image, bits)
    px = functools.partial(np.char.mod, "%.6f")
    _write_csv(folder / "tiepoints.csv", TIEPOINT_COLUMNS, [px(c) for c in pairs.T])
    if pairs_third is not None:
        _write_csv(folder / "tiepoints_third.csv", TIEPOINT_THIRD_COLUMNS, [px(c) for c in pairs_third.T])
    write_gcps(folder / "gcps.csv", gcps)
    if yaml_text is not None:
        (folder / "pair.yaml").write_text(yaml_text, encoding="utf-8")
    if truth_dem is not None or cameras is not None:
        (folder / "truth").mkdir(exist_ok=True)
    if truth_dem is not None:
        if callable(truth_dem):
            truth_dem(folder / "truth" / "dem.tif")
        else:
            write_geotiff(folder / "truth" / "dem.tif", truth_dem[0], truth_dem[1])
    if cameras is not None:
        (folder / "truth" / "cameras.json").write_text(json.dumps(cameras, indent=1), encoding="utf-8")
