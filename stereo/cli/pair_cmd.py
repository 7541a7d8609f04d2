"""``stereo pair init <folder>``: assemble a pair folder from the user's own files.

A thin layer over :func:`stereo.io.pair_init.init_pair`: it parses the
options and prints what was written.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from stereo.config import IoConfig
from stereo.io.gcp_formats import FORMATS
from stereo.io.pair_init import LINKED, PairInit, init_pair


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "pair",
        help="make pair folders from your own files (stereo pair init)",
        description="Pair folders, the input of stereo run. `stereo pair init --help` gives the options.",
    )
    actions = parser.add_subparsers(title="actions", metavar="<action>")
    init = actions.add_parser(
        "init",
        help="assemble a pair folder from images anywhere and a GCP file (csv, OpenDroneMap, Ames Stereo Pipeline)",
        description=(
            "Assemble FOLDER as a pair folder for stereo run: the images become left.<ext>, right.<ext> "
            "(third.<ext>), hard links where the file system allows, copies otherwise; the GCP file becomes "
            "gcps.csv in the working CRS (converted with PROJ), named in pair.yaml; tie point files are copied. "
            "Everything is checked as stereo run checks a pair folder before anything is written, and the folder "
            "appears whole or not at all. Pixel coordinates refer to the images as displayed (a JPEG's EXIF "
            "orientation applied), (0, 0) being the centre of the top-left pixel, as in all three GCP formats."
        ),
    )
    init.add_argument("folder", help="pair folder to make (must not exist, unless --force)")
    init.add_argument("--left", required=True, metavar="IMG", help="first (reference) image: TIFF, PNG or JPEG")
    init.add_argument("--right", required=True, metavar="IMG", help="second image")
    init.add_argument("--third", metavar="IMG", help="a third image, for three-view runs")
    init.add_argument("--gcps", required=True, metavar="FILE", help="ground control points, in --gcp-format")
    init.add_argument("--gcp-format", default="csv", choices=FORMATS,
                      help="csv: the contract's gcps.csv (id,x,y,z,image,u,v, image left/right/third); odm: "
                           "OpenDroneMap's gcp_list.txt (its first line is the CRS); asp: Ames Stereo Pipeline's "
                           ".gcp (latitude, longitude, height above the WGS84 ellipsoid; needs --crs). ODM and ASP "
                           "rows name images by file name: rows of other images are skipped (default csv)")
    init.add_argument("--crs", metavar="EPSG:CODE",
                      help="working CRS, projected in metres, that the GCPs are converted to and pair.yaml names "
                           "(default: csv, a local frame; odm, the file's own CRS when projected in metres)")
    init.add_argument("--tiepoints", metavar="FILE",
                      help="tie points left-right, copied as tiepoints.csv (header u_left,v_left,u_right,v_right)")
    init.add_argument("--tiepoints-third", metavar="FILE",
                      help="tie points left-third, copied as tiepoints_third.csv (header u_left,v_left,u_third,"
                           "v_third)")
    init.add_argument("--force", action="store_true",
                      help="replace a folder that an earlier stereo pair init made (nothing else)")
    init.add_argument("--quiet", action="store_true", help="print nothing but errors")
    init.set_defaults(func=run_init)
    parser.set_defaults(func=lambda args: _usage(parser))


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def summary(result: PairInit) -> list[str]:
    """The lines printed after ``pair init``."""
    crs = f"EPSG:{result.crs_epsg}" if result.crs_epsg is not None else "a local frame"
    lines = [f"wrote {result.folder} ({crs})"]
    for name, how, source in result.images.values():
        lines.append(f"  {name}: {how} {'to' if how == LINKED else 'of'} {source}")
    ids = len(set(result.gcps.ids.tolist()))
    converted = f", converted from {result.source_crs}" if result.source_crs else ""
    lines.append(f"  gcps.csv: {len(result.gcps)} observations of {ids} GCPs{converted}")
    if result.skipped:
        names = ", ".join(result.skipped_images[:5]) + (", ..." if len(result.skipped_images) > 5 else "")
        lines.append(f"  skipped {result.skipped} observations of other images ({names})")
    lines.append("  tie points: " + (", ".join(result.tiepoints) or "none given"))
    return lines


def command_line(args: argparse.Namespace) -> str:
    """The command, every option given spelled out (recorded in ``pair_init.json``)."""
    words = ["stereo", "pair", "init", args.folder]
    for option in ("left", "right", "third", "gcps", "gcp_format", "crs", "tiepoints", "tiepoints_third"):
        value = getattr(args, option)
        if value is not None:
            words += [f"--{option.replace('_', '-')}", value]
    return shlex.join(words + ["--force"] * args.force)


def run_init(args: argparse.Namespace) -> int:
    result = init_pair(
        args.folder, args.left, args.right, args.gcps, third=args.third, gcp_format=args.gcp_format, crs=args.crs,
        tiepoints=args.tiepoints, tiepoints_third=args.tiepoints_third, force=args.force,
        max_pixels=IoConfig().max_pixels, command=command_line(args),
    )
    if not args.quiet:
        print("\n".join(summary(result)))
    return 0
