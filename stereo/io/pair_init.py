"""A pair folder assembled from the user's own files (``stereo pair init``).

Owns :data:`PAIR_INIT_OUTPUT` (what ``pair init`` writes, so that
``--force`` replaces only such a folder) and :func:`init_pair`: images from
anywhere become ``left.<ext>``, ``right.<ext>`` (``third.<ext>``), hard links
where the file system allows (no space used; an image is never written in
place by the program, and replacing the folder only unlinks them), copies
otherwise; ground control in any of :data:`~stereo.io.gcp_formats.FORMATS`
becomes the contract's ``gcps.csv`` in the working CRS (converted with
pyproj); ``pair.yaml`` names that CRS; tie point files are copied. Every
input is checked as ``stereo run`` would check the folder, before anything
is written, and messages name the user's files and lines, not the folder's.
The folder appears whole or not at all (:func:`~stereo.io.atomic.atomic_output_dir`);
``pair_init.json`` in it records where each file came from.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import pyproj
import yaml
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info

from stereo import __version__
from stereo.errors import InputError, InputFileError
from stereo.io.atomic import OutputKind, atomic_output_dir, check_output_dir
from stereo.io.crs import parse_crs
from stereo.io.gcp_formats import FORMATS, GcpFile, read_gcp_file
from stereo.io.images import read_image
from stereo.io.pairfolder import GroundControl, check_gcp_table, read_tiepoints, write_gcps

PAIR_INIT_MARKER = "pair_init.json"
PAIR_INIT_OUTPUT = OutputKind(
    what="a `stereo pair init` pair folder", maker="`stereo pair init`", marker=PAIR_INIT_MARKER,
    marker_keys=("stereo_version", "sources"),
    names=("left.*", "right.*", "third.*", "gcps.csv", "tiepoints.csv", "tiepoints_third.csv", "pair.yaml",
           PAIR_INIT_MARKER),
)
LINKED, COPIED = "hard link", "copy"


@dataclass(frozen=True, eq=False)
class PairInit:
    """What :func:`init_pair` wrote.

    Attributes
    ----------
    folder : Path
    images : {view: (file name in the folder, LINKED or COPIED, source path)}
    gcps : GroundControl
        As written to ``gcps.csv``, in the working CRS.
    crs_epsg : int or None
        The working CRS (None: a local frame).
    source_crs : str or None
        The CRS the GCP file gave its coordinates in, when they were converted.
    skipped : int
        GCP observations of images other than those given.
    skipped_images : tuple of str
    tiepoints : tuple of str
        The tie point files written (``tiepoints.csv``, ``tiepoints_third.csv``).
    """

    folder: Path
    images: dict[str, tuple[str, str, Path]]
    gcps: GroundControl
    crs_epsg: int | None
    source_crs: str | None
    skipped: int
    skipped_images: tuple[str, ...]
    tiepoints: tuple[str, ...]


def _utm_hint(gcp_file: GcpFile) -> str:
    """``', e.g. EPSG:326xx (WGS 84 / UTM zone ...) where these GCPs lie'`` or ''."""
    if gcp_file.crs is None or not gcp_file.crs.is_geographic:
        return ""
    lon, lat = gcp_file.table.world_xyz[:, 0].mean(), gcp_file.table.world_xyz[:, 1].mean()
    found = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    return f", e.g. EPSG:{found[0].code} ({found[0].name}) where these GCPs lie" if found else ""


def _geographic(text: str) -> bool:
    try:
        return pyproj.CRS.from_user_input(text).is_geographic
    except pyproj.exceptions.CRSError:
        return False


def _working_epsg(crs: str | None, gcp_file: GcpFile) -> int | None:
    """The working CRS: ``--crs``, else (odm) the file's own when it is a projected CRS in metres."""
    want = "a projected CRS in metres to convert them to" + _utm_hint(gcp_file)
    if crs is not None:
        try:
            return parse_crs(crs, "--crs")
        except InputError:
            if not _geographic(crs):
                raise
            raise InputError(f"--crs: {crs} is a geographic CRS (degrees), which cannot be the working CRS; "
                             f"expected {want}") from None
    if gcp_file.crs is None:
        return None
    code = gcp_file.crs.to_epsg()
    if gcp_file.crs.is_geographic:
        refusal = "a geographic CRS (degrees)"
    elif code is None:
        refusal = "a CRS without an EPSG code"
    else:
        try:
            return parse_crs(f"EPSG:{code}", "crs")
        except InputError as exc:
            refusal = str(exc).removeprefix("crs: ")
    raise InputError(f"{gcp_file.table.path}: the GCPs are in {gcp_file.crs_text!r}, {refusal}, which cannot be the "
                     f"working CRS; expected --crs EPSG:<code>, {want}")


def _conversion(gcp_file: GcpFile, epsg: int | None) -> pyproj.CRS | None:
    """The CRS to convert the GCPs from, None when they are in the working CRS already."""
    if gcp_file.crs is None or epsg is None:
        return None
    return None if gcp_file.crs.equals(pyproj.CRS.from_epsg(epsg)) else gcp_file.crs


def _link_or_copy(source: Path, target: Path) -> str:
    """Hard-link ``source`` as ``target`` (LINKED), or copy it (COPIED) where
    the file system refuses (another device, no links, no permission)."""
    try:
        os.link(source, target)
        return LINKED
    except OSError:
        shutil.copyfile(source, target)
        return COPIED


def _source(path, option: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: {option}: file not found")
    return path


def init_pair(folder, left, right, gcps, *, third=None, gcp_format: str = "csv", crs: str | None = None,
              tiepoints=None, tiepoints_third=None, force: bool = False, max_pixels: int | None = None,
              command: str | None = None) -> PairInit:
    """Assemble the pair folder ``folder`` from files anywhere.

    Parameters
    ----------
    left, right, third : path-like
        Images (TIFF, PNG, JPEG); JPEG EXIF orientation is applied when they
        are read, so pixel coordinates refer to the displayed image.
    gcps : path-like
        Ground control in ``gcp_format`` (:mod:`stereo.io.gcp_formats`).
    crs : "EPSG:<code>", "local" or None
        The working CRS; required for ``asp``; for ``odm`` defaults to the
        file's own CRS when that is projected in metres.
    tiepoints, tiepoints_third : path-like or None
        Copied as ``tiepoints.csv`` and ``tiepoints_third.csv`` (the
        contract's CSVs), after the checks of :func:`~stereo.io.pairfolder.read_pair`.
    force : bool
        Replace a folder an earlier ``pair init`` made (nothing else).
    max_pixels : int or None
        Refuse larger images from their headers (``io.max_pixels``).
    command : str or None
        The command line, recorded in ``pair_init.json``.
    """
    if gcp_format not in FORMATS:
        raise InputError(f"--gcp-format: expected one of {', '.join(FORMATS)}, got {gcp_format!r}")
    if tiepoints_third is not None and third is None:
        raise InputError("--tiepoints-third: given without --third; expected the third image too")
    sources = {"left": _source(left, "--left"), "right": _source(right, "--right")}
    if third is not None:
        sources["third"] = _source(third, "--third")
    views = list(sources)
    for i, a in enumerate(views):
        for b in views[i + 1:]:
            if os.path.samefile(sources[a], sources[b]):
                raise InputError(f"{sources[b]}: --{b} is the same file as --{a}; expected {len(views)} different "
                                 "images")
    gcp_path = _source(gcps, "--gcps")
    ties = {name: _source(path, f"--{name.replace('_', '-')}")
            for name, path in (("tiepoints", tiepoints), ("tiepoints_third", tiepoints_third)) if path is not None}
    inputs = (*sources.values(), gcp_path, *ties.values())
    folder = check_output_dir(folder, force, kind=PAIR_INIT_OUTPUT, protect=inputs)

    images = {view: read_image(path, max_pixels) for view, path in sources.items()}
    gcp_file = read_gcp_file(gcp_path, gcp_format, sources)
    if gcp_format == "asp" and crs is None:
        raise InputError(f"{gcp_path}: the asp format gives latitude and longitude; expected --crs EPSG:<code>, "
                         f"the projected CRS in metres to convert them to{_utm_hint(gcp_file)}")
    epsg = _working_epsg(crs, gcp_file)
    convert_from = _conversion(gcp_file, epsg)
    ground = check_gcp_table(gcp_file.table, images, (), epsg, convert_from, no_third="no --third image was given")
    if "tiepoints" in ties:
        read_tiepoints(ties["tiepoints"], images["left"], images["right"], "right")
    if "tiepoints_third" in ties:
        read_tiepoints(ties["tiepoints_third"], images["left"], images["third"], "third")

    written: dict[str, tuple[str, str, Path]] = {}
    with atomic_output_dir(folder, force, kind=PAIR_INIT_OUTPUT, protect=inputs) as tmp:
        for view, path in sources.items():
            name = f"{view}{path.suffix.lower()}"
            written[view] = (name, _link_or_copy(path, tmp / name), path)
        write_gcps(tmp / "gcps.csv", ground)
        for name, path in ties.items():
            shutil.copyfile(path, tmp / f"{name}.csv")
        if epsg is not None:
            (tmp / "pair.yaml").write_text(yaml.safe_dump({"crs": f"EPSG:{epsg}"}), encoding="utf-8")
        record = {
            "stereo_version": __version__,
            "command": command,
            "sources": {**{view: str(path.resolve()) for view, path in sources.items()},
                        "gcps": str(gcp_path.resolve()),
                        **{name: str(path.resolve()) for name, path in ties.items()}},
            "images": {view: {"file": name, "made_as": how} for view, (name, how, _) in written.items()},
            "gcp_format": gcp_format,
            "gcp_source_crs": gcp_file.crs_text,
            "gcp_converted": convert_from is not None,
            "crs": f"EPSG:{epsg}" if epsg is not None else "local",
            "gcp_observations": len(ground),
            "gcp_skipped_observations": gcp_file.skipped,
            "gcp_skipped_images": list(gcp_file.skipped_images),
        }
        (tmp / PAIR_INIT_MARKER).write_text(json.dumps(record, indent=1), encoding="utf-8")
    return PairInit(folder, written, ground, epsg, gcp_file.crs_text if convert_from is not None else None,
                    gcp_file.skipped, gcp_file.skipped_images, tuple(f"{name}.csv" for name in ties))
