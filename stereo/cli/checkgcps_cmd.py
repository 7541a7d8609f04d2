"""``stereo check-gcps <pair>``: check the ground control from its observations alone, before a run.

Exit status 0 when no GCP is a blunder, 1 when one is (by the invariants or the resection),
2 on bad input (the CLI's rule for every :class:`~stereo.errors.StereoError`), which includes
GCPs that do not fit the pair's CRS: reading the pair checks them first (:mod:`stereo.io.crs`:
degrees, swapped x and y, outside the CRS's area of use).
"""

from __future__ import annotations

import argparse
import json
import math

from stereo.cli.flags import add_force_flag, add_noise_flags, check_json_target
from stereo.cli.progress import Reporter, verbose_log
from stereo.errors import ConfigError
from stereo.gcpcheck import (
    HEIGHT_THRESHOLD,
    INVARIANT_THRESHOLD,
    RESECTION_THRESHOLD,
    GcpCheck,
    check_gcps,
    read_run_fundamental,
)
from stereo.io.atomic import atomic_write_text
from stereo.io.pairfolder import read_pair

EXIT_CLEAN = 0
EXIT_BLUNDERS = 1


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "check-gcps",
        help="find blundered ground control points without matching (exit 1 when one is found)",
        description=(
            "For every six GCPs seen in both images, compare the six-point invariant computed from the images "
            "(via Q from the GCPs, each judged with a Q fitted without it, or the Q of a run) with the one from "
            "the surveyed coordinates; a GCP whose image position or coordinates are wrong makes every set "
            "containing it disagree. Independently, each GCP's position in each image is predicted by the "
            "camera resected from the other GCPs, and its height by the two such cameras; a GCP far from "
            "either is a blunder. Reports per GCP its invariant score, its resection residuals and height "
            "error, its verdict, and its reprojection residual under the absolute transform. Exit status 0: "
            "no blunder; 1: blunders found; 2: bad input, including GCP coordinates that do not fit the pair's "
            "CRS (degrees, swapped x and y, outside its area of use), checked first."
        ),
    )
    parser.add_argument("pair", help="pair folder (its gcps.csv; a third image is ignored)")
    parser.add_argument("--run", metavar="RUN_OUT", help="output folder of `stereo run`: use Q of its geometry.json")
    parser.add_argument("--out", dest="old_run", metavar="RUN_OUT",
                        help="deprecated name of --run (--out is an output folder everywhere else)")
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    add_force_flag(parser, "a --json FILE that is not an earlier `stereo check-gcps --json` output")
    add_noise_flags(parser, "the thresholds and where Q comes from (--quiet: the exit status alone tells)")
    parser.add_argument("--threshold", metavar="X", type=float, default=INVARIANT_THRESHOLD,
                        help=f"invariant score above which a GCP is a blunder (default {INVARIANT_THRESHOLD:g})")
    parser.add_argument("--resection-threshold", metavar="X", type=float, default=RESECTION_THRESHOLD,
                        help="resection image score above which a GCP is a blunder "
                             f"(default {RESECTION_THRESHOLD:g})")
    parser.add_argument("--height-threshold", metavar="X", type=float, default=HEIGHT_THRESHOLD,
                        help=f"resection height score above which a GCP is a blunder (default {HEIGHT_THRESHOLD:g})")
    parser.set_defaults(func=run)


def _number(value: float, fmt: str) -> str:
    return fmt.format(value) if math.isfinite(value) else "-"


def format_report(check: GcpCheck, pair: str) -> str:
    """The per-GCP table, notes and a summary line."""
    both = int((check.in_left & check.in_right).sum())
    source = "the run's Q" if check.q_source == "run" else "Q of the GCPs, each GCP judged with Q fitted without it"
    lines = [
        (f"ground control of {pair}: {len(check.ids)} GCPs, {both} in both images; invariants from {source}, "
         f"{check.n_subsets} six-point sets ({check.n_degenerate} degenerate, skipped)"),
        (f"  {'id':<10} {'seen in':<7} {'inv. score':>10}  {'resect. px L':>12} {'R':>6} {'dz m':>7}  "
         f"{'verdict':<10} {'residual px':>11}  residual"),
    ]
    for k, gcp in enumerate(check.ids):
        seen = "both" if check.in_left[k] and check.in_right[k] else ("left" if check.in_left[k] else "right")
        if not math.isfinite(check.residual_px[k]):
            opinion = "-"
        else:
            opinion = "high" if check.residual_flag[k] else "ok"
        lines.append(
            f"  {gcp!s:<10} {seen:<7} {_number(check.invariant_score[k], '{:.2f}'):>10}  "
            f"{_number(check.resection_px[k, 0], '{:.2f}'):>12} {_number(check.resection_px[k, 1], '{:.2f}'):>6} "
            f"{_number(check.height_error_m[k], '{:+.1f}'):>7}  "
            f"{check.verdict[k]!s:<10} {_number(check.residual_px[k], '{:.2f}'):>11}  {opinion}"
        )
    if check.invariant_note:
        lines.append(f"note: invariant check not run: {check.invariant_note}")
    if check.resection_note:
        lines.append(f"note: resection check not run: {check.resection_note}")
    if check.residual_note:
        lines.append(f"note: residual check not run: {check.residual_note}")
    lines.extend(f"note: {note}" for note in check.notes)
    lines.extend(f"blunder {gcp}: {why}" for gcp, why in check.reasons())
    unchecked = int((check.verdict == "unchecked").sum())
    flags = ", ".join(check.residual_flags) or "none"
    if check.blunders:
        result = f"{len(check.blunders)} blunder(s): {', '.join(check.blunders)}"
    else:
        result = "no blunder"
    lines.append(
        f"result: {result} (invariant score > {check.threshold:g}, resection image score > "
        f"{check.resection_threshold:g} or height score > {check.height_threshold:g}); {unchecked} unchecked; "
        f"residual opinion (> {check.residual_threshold:g} x median) flags: {flags}"
    )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.old_run is not None:
        if args.run is not None:
            raise ConfigError("check-gcps: --out is the old name of --run; give only --run")
        Reporter(args.quiet).say(f"warning: check-gcps --out is deprecated (it names the run folder read); "
                                 f"use --run {args.old_run}")
        args.run = args.old_run
    pair = read_pair(args.pair, views=("left", "right"))
    Q = read_run_fundamental(args.run) if args.run else None
    log = verbose_log()
    log.info(f"Q: {'geometry.json of ' + str(args.run) if Q is not None else 'from the GCPs'}; thresholds: "
             f"invariant {args.threshold:g}, resection {args.resection_threshold:g}, height {args.height_threshold:g}")
    check = check_gcps(pair, Q=Q, threshold=args.threshold, resection_threshold=args.resection_threshold,
                       height_threshold=args.height_threshold)
    figures = {"pair": str(args.pair), **check.to_dict()}
    if args.json:
        check_json_target(args.json, figures, args.force, "stereo check-gcps")
    if not args.quiet:
        print(format_report(check, args.pair))
    if args.json:
        atomic_write_text(args.json, json.dumps(figures, indent=1) + "\n")
    return EXIT_BLUNDERS if check.blunders else EXIT_CLEAN
