"""``stereo run <pair> --out <dir>``: the main job, from a pair folder to a DEM."""

from __future__ import annotations

import argparse

from stereo.cli.flags import add_noise_flags
from stereo.cli.progress import Reporter, verbose_log
from stereo.progress import listening
from stereo.quality import FAILED, SUSPECT
from stereo.run import STAGES, run_pair


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="match a pair (or triplet), reconstruct it and write an absolute elevation model",
        description=(
            "Read a pair folder (left and right images, tie points, ground control), match the images "
            "hierarchically along epipolar lines, reconstruct the scene, place it on the ground with the GCPs "
            "and write dem.tif with its quality layers, points.ply, points.laz, matches.csv, geometry.json, "
            "report.json and report.html into OUT (atomically: the folder appears complete or not at all). A "
            "folder with a third image (third.*, tiepoints_third.csv) runs on all three views: match triples "
            "checked by trifocal transfer and by each image in turn as reference, points from every view that "
            "sees them, and matches_third.csv and matches_right_third.csv besides. The run checks itself with figures "
            "that need no truth (report.json's quality: good, suspect or failed): suspect is a warning, "
            "failed an error unless --keep-failed."
        ),
    )
    parser.add_argument("pair", help="pair folder")
    parser.add_argument("--out", required=True, help="output folder (must not exist, unless --force)")
    parser.add_argument("--config", help="config YAML over the defaults (`stereo config --defaults` prints them)")
    parser.add_argument("--resolution", type=float, metavar="M",
                        help="DEM cell size in metres, over the config's dem.resolution and pair.yaml's "
                             "dem_resolution (default: those, else the ground sample distance)")
    parser.add_argument("--crs", metavar="EPSG:CODE",
                        help="CRS of the DEM and the point clouds, a projected CRS in metres: the points are "
                             "reprojected to it before gridding; the GCPs, the orientation and geometry.json stay "
                             "in the pair's CRS (default: the pair's crs)")
    parser.add_argument("--nodata", type=float, default=float("nan"), metavar="V",
                        help="value of the DEM's empty cells, e.g. -9999 (default: NaN)")
    parser.add_argument("--force", action="store_true",
                        help="replace an earlier output of stereo run (never the pair folder, one of its "
                             "ancestors, the current folder or a folder holding other files)")
    parser.add_argument("--views", nargs="+", metavar="VIEW",
                        help="the views to use: 'left right' (a triplet folder run as a pair) or "
                             "'left right third' (default: the third too when the folder has one)")
    parser.add_argument("--max-memory", metavar="SIZE",
                        help="memory ceiling of the run's processes, e.g. 2GB: above a few megapixels, or when the "
                             "whole image would not fit, the dense matching runs by tiles read by window, their "
                             "size and --workers chosen to stay under it; a ceiling too small for one tile is "
                             "refused (default: the config's tiling.max_memory_gb, else half the machine's memory)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="processes matching tiles at once in a tiled run (fewer when --max-memory allows "
                             "fewer; default: one per core)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="match a tiled run's tiles on Dask: 'local' (a LocalCluster of --workers processes) "
                             "or a scheduler's address, e.g. tcp://host:8786 (needs the extra stereo[dist])")
    parser.add_argument("--no-report", action="store_true", help="skip report.html (faster)")
    parser.add_argument("--strict", action="store_true",
                        help="exit status 1 when the run's self-check calls the result suspect (the output is "
                             "written)")
    parser.add_argument("--keep-failed", action="store_true",
                        help="write the output even when the self-check fails the run (exit status 1); by "
                             "default a failed run writes nothing and exits with 2")
    add_noise_flags(parser, "each stage's time, the counts and the residuals")
    parser.set_defaults(func=run)


# Units of report.json's figures, by the ending of their keys.
_UNITS = {"_px": "px", "_m": "m", "_s": "s", "_pct": "%"}


def figure_lines(figures: dict, prefix: str = "") -> list[str]:
    """``figures`` (nested) as ``name: value unit`` lines: numbers rounded to
    four significant digits, the unit from the key's ending, lists joined."""
    lines = []
    for key, value in figures.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            lines += figure_lines(value, name + ".")
            continue
        end = next((e for e in _UNITS if key.endswith(e)), "")
        if isinstance(value, float):
            text = f"{value:.4g}"
        elif isinstance(value, list):
            text = ", ".join(map(str, value)) or "none"
        else:
            text = str(value)
        lines.append(f"{name.removesuffix(end)}: {text} {_UNITS.get(end, '')}".rstrip())
    return lines


def _share(cells: int, counts: dict) -> str:
    """``cells`` with their share of the DEM's valid cells."""
    return f"{cells} ({100.0 * cells / max(counts['dem_cells_valid'], 1):.0f} %)"


def run(args: argparse.Namespace) -> int:
    stages = [s for s in STAGES if not (args.no_report and s == "report")]
    reporter = Reporter(args.quiet)
    bar = reporter.bar(len(stages), "stereo run", "stage")
    log = reporter.say
    if bar is not None:
        bar.set_postfix_str(stages[0])

    running = stages[0]

    def on_stage(name: str, seconds: float) -> None:
        # The bar names the stage now running: the one after the stage that just ended.
        nonlocal running
        if bar is not None:
            later = stages[stages.index(name) + 1:] if name in stages else []
            running = later[0] if later else "done"
            bar.set_postfix_str(running)
            bar.update(1)
        else:
            verbose_log().info(f"{name}: {seconds:.2f} s")

    def within_stage(message: str) -> None:
        if bar is not None:
            bar.set_postfix_str(f"{running}, {message}")

    try:
        with listening(within_stage):
            result = run_pair(args.pair, args.out, args.config, views=args.views, force=args.force,
                              write_report_html=not args.no_report, log=log, on_stage=on_stage,
                              keep_failed=args.keep_failed, resolution=args.resolution, crs=args.crs,
                              nodata=args.nodata, max_memory=args.max_memory, workers=args.workers,
                              scheduler=args.scheduler)
    finally:
        reporter.close()
    report = result.report
    for section in ("counts", "residuals"):
        for line in figure_lines(report[section]):
            verbose_log().info(f"  {line}")
    c = report["counts"]
    log(f"wrote {args.out}/dem.tif ({c['dem_cells_valid']} cells at {report['dem_resolution_m']:g} m: "
        f"{_share(c['dem_cells_measured'], c)} measured"
        + (f" ({c['dem_cells_fill_points']} by fill points alone)" if c.get("dem_cells_fill_points") else "")
        + f", {_share(c['dem_cells_filled'], c)} filled, "
        f"{c['dem_cells_empty']} empty) in {report['timings_s']['total']:.1f} s")
    return 1 if result.verdict == FAILED or (args.strict and result.verdict == SUSPECT) else 0
