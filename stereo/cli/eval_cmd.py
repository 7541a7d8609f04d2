"""``stereo eval <pair> <run>``: score an output DEM against the pair's truth."""

from __future__ import annotations

import argparse
import json
import math

from pathlib import Path

from stereo.cli.flags import add_force_flag, add_noise_flags, check_json_target
from stereo.cli.progress import verbose_log
from stereo.eval.score import RESULT_KEYS, score_dem
from stereo.io.atomic import atomic_write_text
from stereo.io.geotiff import read_geotiff

_ROWS = (
    ("cells_scored", "cells scored", "{:d}", ""),
    ("completeness_pct", "completeness", "{:.2f}", "%"),
    ("bias_m", "bias (mean error)", "{:+.3f}", "m"),
    ("rmse_m", "RMSE", "{:.3f}", "m"),
    ("median_abs_m", "median |error|", "{:.3f}", "m"),
    ("nmad_m", "NMAD", "{:.3f}", "m"),
    ("p90_abs_m", "90th percentile |error|", "{:.3f}", "m"),
    ("p99_abs_m", "99th percentile |error|", "{:.3f}", "m"),
    ("within_1m_pct", "within 1 m", "{:.2f}", "%"),
    ("within_2m_pct", "within 2 m", "{:.2f}", "%"),
    ("q_epipolar_rms_px", "Q epipolar RMS", "{:.4f}", "px"),
)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="score an output DEM against a pair's truth or a reference DSM",
        description=(
            "Resample <out>/dem.tif onto the reference grid and report completeness and error statistics over "
            "the ground both cameras see (synthetic truth) or the reference's valid cells (a reference DSM), "
            "and the RMS epipolar distance of <out>/geometry.json's Q over true correspondences."
        ),
    )
    parser.add_argument("pair", help="pair folder")
    parser.add_argument("out", metavar="RUN", help="output folder of `stereo run` (with dem.tif), read")
    parser.add_argument("--ref", metavar="FILE",
                        help="reference DSM GeoTIFF (default: truth/dem.tif, else truth/ref_dsm.tif)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as a flat JSON object")
    add_force_flag(parser, "a --json FILE that is not an earlier `stereo eval --json` output")
    add_noise_flags(parser, "the DEM's and the reference's grids and how many cells have a value")
    parser.set_defaults(func=run)


def format_table(result: dict) -> str:
    """The figures of :func:`~stereo.eval.score.score_dem` as aligned lines."""
    lines = [f"reference: {result['reference']} ({result['mode']})"]
    for key, label, fmt, unit in _ROWS:
        value = result[key]
        if value is None or (isinstance(value, float) and math.isnan(value)):
            text = f"unavailable ({result['q_epipolar_note']})" if key == "q_epipolar_rms_px" else "n/a"
        else:
            text = f"{fmt.format(value)} {unit}".rstrip()
        lines.append(f"  {label:<26} {text}")
    return "\n".join(lines)


def _plain(value):
    return None if isinstance(value, float) and math.isnan(value) else value


def run(args: argparse.Namespace) -> int:
    if args.json:
        check_json_target(args.json, RESULT_KEYS, args.force, "stereo eval")
    result = score_dem(args.pair, args.out, ref=args.ref)
    _, dem_grid = read_geotiff(Path(args.out) / "dem.tif")
    _, ref_grid = read_geotiff(result["reference"])
    log = verbose_log()
    for name, grid in (("DEM", dem_grid), ("reference", ref_grid)):
        log.info(f"{name}: {grid.width} x {grid.height} cells of {grid.resolution:g} m, "
                 f"{f'EPSG:{grid.epsg}' if grid.epsg else 'local frame'}")
    if dem_grid.epsg and ref_grid.epsg and dem_grid.epsg != ref_grid.epsg:
        log.info(f"the reference's cell centres reprojected to EPSG:{dem_grid.epsg}")
    log.info(f"{result['cells_with_value']} of {result['cells_scored']} scored cells have a DEM value")
    if not args.quiet:
        print(format_table(result))
    if args.json:
        figures = {key: _plain(result[key]) for key in RESULT_KEYS}
        atomic_write_text(args.json, json.dumps(figures, indent=1) + "\n")
    return 0
