"""The working CRS of a pair and the checks of coordinates against it.

Owns the ``crs`` key of ``pair.yaml`` (:func:`parse_crs`: an EPSG code of a
projected CRS in metres, validated with pyproj, or ``local``), the optional
``gcp_crs`` key (:func:`parse_gcp_crs`, :func:`gcps_to_working`: GCPs given
in another CRS and converted on reading), ``stereo run --crs``
(:func:`output_crs`, :func:`reproject_xy`: the outputs in another CRS than
the pair's), :func:`crs_wkt` (the CRS as WKT for the LAS point cloud), and the checks that GCP coordinates and a DEM's
extent fit the working CRS (:func:`check_gcp_coordinates`,
:func:`check_extent`).

What each check can and cannot catch:

* *Degrees* (:func:`_check_not_degrees`): every ``|x|, |y| <= 180`` and the
  GCPs a few metres apart at most is longitude/latitude under a metric CRS.
  It cannot tell degrees from metres in a local frame (no EPSG code), where a
  small scene near the origin is legitimate.
* *Mirror* (:func:`_check_handedness`): seen from above, terrain keeps its
  handedness in every image: with x east, y north, u right and v down the
  2-D affine fit ``(x, y) -> (u, v)`` over one image's GCPs has a negative
  determinant, whatever the camera's roll, obliquity or scale. Relief only
  changes the sign where the best plane through the GCPs faces away from the
  camera, i.e. is hidden. Swapped x and y mirror the ground layout, so every
  image fits with a positive determinant. ``tests/io/test_crs.py`` checks
  the rule on every image of the sample and real pairs and of ``stereo
  synth`` pairs over its range of obliquity and roll. An image is skipped
  when its fit is poor (perspective, strong relief or blundered GCPs: the
  sign is then not trusted) or nearly singular; one mirrored image among
  unmirrored ones is a mirrored scan, not swapped coordinates, and is
  accepted. Works in local frames too.
* *Area of use* (:func:`check_gcp_coordinates`, :func:`check_extent`): the
  CRS's published area of use, one degree wider on each side (surveys run
  past a UTM zone's edge), as a box in the CRS's units. Catches local
  coordinates under an EPSG code, most feet (a UTM northing above about
  3000 km in feet leaves the box; the hint then says so), swapped UTM
  easting and northing, and coordinates of another CRS. It cannot catch feet
  or another CRS whose numbers still land inside the box.
* *Heights* (:func:`_check_heights`): z outside the heights found on Earth
  under an EPSG code (feet of high terrain, a unit mistake).
* A uniform scale of the whole world (x, y, z all in feet, or all in km) is
  invisible in the images: with no camera model a bigger copy of the scene
  gives the same pictures, so the image distances between GCPs (the GSD of
  the affine fit) cannot say which unit the ground distances are in. Only
  the area of use and the height range can.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyproj
from pyproj.enums import WktVersion
from pyproj.exceptions import CRSError, ProjError

from stereo.errors import InputError

# GeoTIFF holds the EPSG code in a 16-bit GeoKey; 32767 is "user-defined".
MAX_GEOTIFF_CODE = 32766
# Surveys run past a projection's published area of use (UTM past its zone).
AREA_MARGIN_DEG = 1.0
# The feet that a survey may have used by mistake (international, US survey).
FOOT_M = 0.3048
US_SURVEY_FOOT_M = 1200 / 3937
# Lowest and highest land surface on Earth, with room for ellipsoidal heights
# and buildings: a GCP height outside is in another unit.
Z_RANGE_M = (-1000.0, 10000.0)
# GCPs whose x and y all lie within this many CRS units of one another and
# within +-180 look like degrees: no terrain survey is that small.
DEGREE_SPREAD = 10.0
# The affine fit of one image's GCPs judges its handedness only when its
# residual RMS is below this fraction of the GCPs' RMS spread in the image
# (a random layout of GCPs rarely fits as well; steeply oblique synthetic
# views of rough terrain fit clearly better) and the smaller singular value
# of its Jacobian is at least this fraction of the larger (a grazing view
# is nearly singular).
HANDEDNESS_MAX_MISFIT = 0.45
HANDEDNESS_MIN_SINGULAR_RATIO = 0.1

_CRS_PATTERN = re.compile(r"^\s*epsg\s*:\s*(\d+)\s*$", re.IGNORECASE)
_EXPECTED = "expected 'EPSG:<code>' (a projected CRS in metres, e.g. 'EPSG:32740') or 'local'"


@dataclass(frozen=True)
class WorkingCrs:
    """A validated projected CRS in metres.

    Attributes
    ----------
    epsg : int
    name : str
        The CRS's name in the EPSG database (as pyproj gives it).
    bounds : (x_min, y_min, x_max, y_max) or None
        The area of use, :data:`AREA_MARGIN_DEG` wider, in the CRS's metres;
        ``None`` when the database gives none.
    """

    epsg: int
    name: str
    bounds: tuple[float, float, float, float] | None

    def label(self) -> str:
        return f"EPSG:{self.epsg} ({self.name})"

    def contains(self, x, y) -> np.ndarray:
        """Whether each ``(x, y)`` lies in :attr:`bounds` (all, without bounds)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if self.bounds is None:
            return np.ones(np.broadcast(x, y).shape, dtype=bool)
        x0, y0, x1, y1 = self.bounds
        return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)

    def describe_bounds(self) -> str:
        x0, y0, x1, y1 = self.bounds
        return f"x {x0:.0f} to {x1:.0f}, y {y0:.0f} to {y1:.0f} m"


def _plural(unit: str) -> str:
    """``'US survey foot'`` -> ``'US survey feet'``, ``'metre'`` -> ``'metres'``."""
    head, sep, tail = unit.partition(" (")
    if head.endswith("foot"):
        head = head[: -len("foot")] + "feet"
    elif not head.endswith("s"):
        head += "s"
    return head + sep + tail


def _axis_units(crs: pyproj.CRS) -> str:
    names = list(dict.fromkeys(axis.unit_name for axis in crs.axis_info))
    return " and ".join(_plural(name) for name in names) or "unknown units"


def _refusal(crs: pyproj.CRS, code: int) -> str | None:
    """Why ``crs`` cannot be the working CRS, or None when it can."""
    label = f"EPSG:{code} ({crs.name})"
    want = "expected a projected CRS in metres"
    if crs.is_compound:
        horizontal = next((sub for sub in crs.sub_crs_list if sub.is_projected or sub.is_geographic), None)
        code_h = horizontal.to_epsg() if horizontal is not None else None
        part = f", such as its horizontal part EPSG:{code_h}" if code_h else ""
        return f"{label} is a compound CRS (horizontal and vertical); {want}{part}"
    if crs.is_vertical:
        return f"{label} is a vertical CRS (heights only, in {_axis_units(crs)}); {want}"
    if crs.is_geographic:
        return (f"{label} is a geographic CRS with axes in {_axis_units(crs)}; {want} (GCPs in degrees may be "
                "given with gcp_crs)")
    if crs.is_geocentric:
        return f"{label} is a geocentric CRS (Earth-centred X, Y, Z); {want}"
    if not crs.is_projected:
        return f"{label} is a {crs.type_name}; {want}"
    if not crs.axis_info or any(not math.isclose(axis.unit_conversion_factor, 1.0, rel_tol=1e-12)
                                for axis in crs.axis_info):
        return f"{label} has axes in {_axis_units(crs)}; {want}"
    if code > MAX_GEOTIFF_CODE:
        return (f"{label}: codes above {MAX_GEOTIFF_CODE} cannot be written in a GeoTIFF's ProjectedCSTypeGeoKey; "
                f"{want} with a smaller EPSG code")
    return None


@functools.lru_cache(maxsize=64)
def _lookup(code: int) -> tuple[WorkingCrs | None, str | None]:
    """``(WorkingCrs, None)`` for an acceptable code, else ``(None, why)``."""
    try:
        crs = pyproj.CRS.from_epsg(code)
    except CRSError:
        return None, f"EPSG:{code} is not in the EPSG database (PROJ {pyproj.proj_version_str}); {_EXPECTED}"
    why = _refusal(crs, code)
    if why is not None:
        return None, why
    return WorkingCrs(code, crs.name, _area_bounds(crs)), None


def _area_bounds(crs: pyproj.CRS) -> tuple[float, float, float, float] | None:
    """The area of use, widened by :data:`AREA_MARGIN_DEG`, as a box in ``crs``."""
    area = crs.area_of_use
    if area is None:
        return None
    west, south, east, north = area.bounds
    width = (east - west) % 360 or 360.0
    south = max(-90.0, south - AREA_MARGIN_DEG)
    north = min(90.0, north + AREA_MARGIN_DEG)
    if width + 2 * AREA_MARGIN_DEG >= 360:
        west, east = -180.0, 180.0
    else:
        west = (west - AREA_MARGIN_DEG + 180) % 360 - 180
        east = (east + AREA_MARGIN_DEG + 180) % 360 - 180
    to_crs = pyproj.Transformer.from_crs(pyproj.CRS.from_epsg(4326), crs, always_xy=True)
    try:
        x0, y0, x1, y1 = to_crs.transform_bounds(west, south, east, north, densify_pts=21)
    except ProjError:
        return None
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or x0 >= x1 or y0 >= y1:
        return None  # a box that wraps or reaches infinity says nothing
    return float(x0), float(y0), float(x1), float(y1)


def parse_crs(text, source: str = "crs") -> int | None:
    """The EPSG code of ``"EPSG:<code>"`` naming a projected CRS in metres.

    ``None`` and ``"local"`` (a local metric frame) give ``None``. The code
    is looked up with pyproj: geographic (degrees), vertical, compound and
    geocentric CRSs, projected CRSs in feet or other units, and codes a
    GeoTIFF cannot hold are refused.

    Raises :class:`InputError` prefixed with ``source`` (e.g.
    ``"<pair>/pair.yaml: crs"``), naming the CRS and its unit.
    """
    if text is None:
        return None
    if not isinstance(text, str):
        raise InputError(f"{source}: {_EXPECTED}, got {text!r}")
    if text.strip().lower() == "local":
        return None
    match = _CRS_PATTERN.match(text)
    if match is None:
        raise InputError(f"{source}: {_EXPECTED}, got {text!r}")
    code = int(match.group(1))
    _, why = _lookup(code)
    if why is not None:
        raise InputError(f"{source}: {why}")
    return code


def working_crs(epsg: int) -> WorkingCrs:
    """The :class:`WorkingCrs` of an accepted code (see :func:`parse_crs`)."""
    found, why = _lookup(int(epsg))
    if found is None:
        raise InputError(f"crs: {why}")
    return found


def crs_name(epsg: int) -> str:
    """The EPSG database's name of an accepted projected CRS."""
    return working_crs(epsg).name


def crs_wkt(epsg: int | None) -> str | None:
    """The OGC WKT (version 1, GDAL's dialect, which LAS readers such as
    PDAL and LAStools take) of an accepted code; ``None`` for a local frame."""
    if epsg is None:
        return None
    working_crs(epsg)
    return pyproj.CRS.from_epsg(int(epsg)).to_wkt(WktVersion.WKT1_GDAL)


def output_crs(text, source: str = "--crs") -> int:
    """The EPSG code of an output CRS given as ``"EPSG:<code>"`` (what
    :func:`parse_crs` accepts, but not ``local``: a local frame is no CRS to
    reproject to)."""
    expected = _EXPECTED.removesuffix(" or 'local'")
    try:
        code = parse_crs(text, source)
    except InputError as exc:
        raise InputError(str(exc).replace(_EXPECTED, expected)) from None
    if code is None:
        raise InputError(f"{source}: {expected}, got {text!r}")
    return code


def reproject_xy(xyz: np.ndarray, source: int, target: int) -> np.ndarray:
    """World points ``xyz`` (N, 3) from EPSG:``source`` to EPSG:``target``
    (two accepted codes): x, y through pyproj (easting first), z kept, since
    the heights are those of the ground control, whatever their vertical
    reference, and a horizontal change of CRS leaves them as they are.
    Raises :class:`InputError` when a point cannot be converted."""
    if source == target:
        return np.asarray(xyz, dtype=float).copy()
    transformer = pyproj.Transformer.from_crs(pyproj.CRS.from_epsg(source), pyproj.CRS.from_epsg(target),
                                              always_xy=True)
    xyz = np.asarray(xyz, dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):
        x, y = transformer.transform(xyz[:, 0], xyz[:, 1], errcheck=False)
    out = np.column_stack([x, y, xyz[:, 2]])
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"--crs: the point ({xyz[i, 0]:.1f}, {xyz[i, 1]:.1f}) of {working_crs(source).label()} "
                         f"cannot be converted to {working_crs(target).label()}; expected a CRS that covers the "
                         "survey")
    return out


def parse_gcp_crs(text, source: str = "gcp_crs") -> pyproj.CRS | None:
    """The CRS of ``pair.yaml``'s ``gcp_crs`` (anything pyproj reads:
    ``"EPSG:4326"``, a WKT or PROJ string), or ``None`` when not given."""
    if text is None:
        return None
    if not isinstance(text, str) or not text.strip():
        raise InputError(f"{source}: expected a CRS such as 'EPSG:4326' (longitude, latitude), got {text!r}")
    try:
        return pyproj.CRS.from_user_input(text.strip())
    except CRSError as exc:
        reason = " ".join(str(exc).split())
        raise InputError(f"{source}: {text!r} is not a CRS that PROJ knows ({reason}); expected e.g. 'EPSG:4326'") \
            from None


def gcps_to_working(xyz: np.ndarray, gcp_crs: pyproj.CRS, epsg: int, path: Path | str,
                    lines: np.ndarray) -> np.ndarray:
    """GCP coordinates ``xyz`` (M, 3) in ``gcp_crs``, converted to EPSG:``epsg``.

    x, y are in the contract's order whatever the CRS's axis order
    (``always_xy``): longitude or easting first, latitude or northing second.
    z is converted too when ``gcp_crs`` is 3-D, else kept. Raises
    :class:`InputError` naming the first line that cannot be converted.
    """
    target = working_crs(epsg)
    transformer = pyproj.Transformer.from_crs(gcp_crs, pyproj.CRS.from_epsg(epsg), always_xy=True)
    three_d = len(gcp_crs.axis_info) == 3
    with np.errstate(invalid="ignore", over="ignore"):
        if three_d:
            x, y, z = transformer.transform(xyz[:, 0], xyz[:, 1], xyz[:, 2], errcheck=False)
        else:
            x, y = transformer.transform(xyz[:, 0], xyz[:, 1], errcheck=False)
            z = xyz[:, 2]
    out = np.column_stack([x, y, z]).astype(float)
    _refuse_first(~np.isfinite(out).all(axis=1), lambda i: (
        f"{path}: line {lines[i]}: x, y = ({xyz[i, 0]:g}, {xyz[i, 1]:g}) cannot be converted from gcp_crs "
        f"{gcp_crs.name} (x = longitude or easting, y = latitude or northing) to {target.label()}; expected "
        "coordinates inside gcp_crs's area"
    ))
    return out


def _refuse_first(bad: np.ndarray, message) -> None:
    """Raise :class:`InputError` with ``message(i)`` for the first row ``i`` flagged in ``bad``."""
    if bad.any():
        raise InputError(message(int(np.argmax(bad))))


# ----------------------------------------------------------------- checks


def _check_not_degrees(path, xyz: np.ndarray, target: WorkingCrs) -> None:
    x, y = xyz[:, 0], xyz[:, 1]
    small = np.all(np.abs(x) <= 180) and np.all(np.abs(y) <= 180)
    if small and np.ptp(x) <= DEGREE_SPREAD and np.ptp(y) <= DEGREE_SPREAD:
        raise InputError(
            f"{path}: x, y look like longitude/latitude in degrees; the CRS is EPSG:{target.epsg} in metres "
            f"(x {x.min():g} to {x.max():g}, y {y.min():g} to {y.max():g}); convert them to EPSG:{target.epsg}, "
            "or set gcp_crs: EPSG:4326 in pair.yaml to have them converted"
        )


def image_handedness(xy: np.ndarray, uv: np.ndarray) -> float:
    """The sign (+1, -1) of the affine map ``(x, y) -> (u, v)`` fitted to one
    image's GCPs, or 0 when the fit is too poor or too singular to judge.

    ``xy`` (K, 2) ground, ``uv`` (K, 2) pixels; terrain seen from above gives
    -1 (x east, y north, v down), see the module docstring.
    """
    if len(xy) < 4:
        return 0.0
    A = np.column_stack([xy - xy.mean(axis=0), np.ones(len(xy))])  # (K, 3)
    b = uv - uv.mean(axis=0)  # (K, 2)
    if np.linalg.matrix_rank(A) < 3:
        return 0.0
    solution, *_ = np.linalg.lstsq(A, b, rcond=None)
    J = solution[:2].T  # (2, 2): d(u, v) / d(x, y)
    spread = math.sqrt(float((b ** 2).sum(axis=1).mean()))
    misfit = math.sqrt(float(((b - A @ solution) ** 2).sum(axis=1).mean()))
    s = np.linalg.svd(J, compute_uv=False)
    if spread == 0 or misfit > HANDEDNESS_MAX_MISFIT * spread or s[1] < HANDEDNESS_MIN_SINGULAR_RATIO * s[0]:
        return 0.0
    return float(np.sign(np.linalg.det(J)))


def _check_handedness(path, xyz: np.ndarray, image: np.ndarray, uv: np.ndarray) -> None:
    signs = {name: image_handedness(xyz[image == name, :2], uv[image == name]) for name in dict.fromkeys(image)}
    judged = {name: s for name, s in signs.items() if s != 0}
    if judged and all(s > 0 for s in judged.values()):
        where = f"the {' and '.join(judged)} image" + ("s" if len(judged) > 1 else "")
        raise InputError(
            f"{path}: x and y look swapped: in {where} the GCPs are laid out as the mirror image of their x, y "
            "(terrain seen from above keeps its handedness); expected x = easting, y = northing"
        )


def _outside_hint(target: WorkingCrs, xy: np.ndarray) -> str:
    for factor, unit in ((FOOT_M, "feet"), (US_SURVEY_FOOT_M, "US survey feet")):
        if target.contains(xy[:, 0] * factor, xy[:, 1] * factor).all():
            return f"; read as {unit} they would be inside: convert x, y, z from {unit} to metres"
    if target.contains(xy[:, 1], xy[:, 0]).all():
        return "; with x and y swapped they would be inside: expected x = easting, y = northing"
    return "; are they in another CRS (name it with gcp_crs in pair.yaml) or a local frame (then crs: local)?"


def _check_area(path, lines: np.ndarray, ids: np.ndarray, xyz: np.ndarray, target: WorkingCrs) -> None:
    _refuse_first(~target.contains(xyz[:, 0], xyz[:, 1]), lambda i: (
        f"{path}: line {lines[i]}: GCP {str(ids[i])!r} at x, y = ({xyz[i, 0]:.1f}, {xyz[i, 1]:.1f}) is outside "
        f"the area of use of {target.label()}: {target.describe_bounds()}, one degree wider than published"
        + _outside_hint(target, xyz[:, :2])
    ))


def _check_heights(path, lines: np.ndarray, ids: np.ndarray, xyz: np.ndarray, target: WorkingCrs) -> None:
    low, high = Z_RANGE_M
    _refuse_first((xyz[:, 2] < low) | (xyz[:, 2] > high), lambda i: (
        f"{path}: line {lines[i]}, column z: GCP {str(ids[i])!r} has z = {xyz[i, 2]:g}, not a height on Earth "
        f"in metres (expected {low:g} to {high:g} m under EPSG:{target.epsg}); are the heights in feet?"
    ))


def check_gcp_coordinates(path, lines: np.ndarray, ids: np.ndarray, xyz: np.ndarray, image: np.ndarray,
                          uv: np.ndarray, epsg: int | None) -> None:
    """Check GCP rows against the working CRS (``None``: a local frame).

    Parameters
    ----------
    path : the gcps.csv file, named in the messages
    lines : (M,) int, the 1-based line of each row
    ids, image : (M,) str
    xyz : (M, 3) world coordinates in the working CRS
    uv : (M, 2) pixels

    In order: degrees (EPSG only), mirror (always), area of use and heights
    (EPSG only); see the module docstring for what each can catch. Raises
    :class:`InputError` with one line naming the file and, where one row is
    at fault, its line.
    """
    target = working_crs(epsg) if epsg is not None else None
    if target is not None:
        _check_not_degrees(path, xyz, target)
    _check_handedness(path, xyz, image, uv)
    if target is not None:
        _check_area(path, lines, ids, xyz, target)
        _check_heights(path, lines, ids, xyz, target)


def check_extent(bounds: tuple[float, float, float, float], epsg: int | None, source: str, what: str = "the DEM") \
        -> None:
    """Refuse an extent ``(x_min, y_min, x_max, y_max)`` that leaves the area
    of use of EPSG:``epsg`` (nothing to check for a local frame).

    ``source`` prefixes the message (e.g. ``"<pair>/pair.yaml: crs"``).
    """
    if epsg is None:
        return
    target = working_crs(epsg)
    x0, y0, x1, y1 = bounds
    corners = np.array([[x0, y0], [x1, y1]])
    if not target.contains(corners[:, 0], corners[:, 1]).all():
        raise InputError(
            f"{source}: {what} spans x {x0:.0f} to {x1:.0f}, y {y0:.0f} to {y1:.0f} m, outside the area of use of "
            f"{target.label()}: {target.describe_bounds()}; expected it inside (points far from the ground "
            "control place it there)"
        )
