"""``stereo batch <pairs...|folder> --out <dir>``: `stereo run` on many pairs, in parallel, resumable."""

from __future__ import annotations

import argparse

from stereo.batch.batch import (
    BATCH_CSV,
    BATCH_JSON,
    Progress,
    run_batch,
    summary_table,
    verdict_tally,
)
from stereo.cli.flags import add_force_flag, add_noise_flags
from stereo.cli.progress import Reporter, verbose_log

MEMORY_NOTE = (
    "Memory: a worker runs one pair at a time, and a pair's peak grows roughly in proportion to its image area "
    "(BENCHMARKS.md gives a measured pair's, from scripts/bench_batch.py), so N workers need about N times "
    "that. On a Dask cluster a worker runs as many pairs at once as it has threads: start its workers with "
    "--nthreads 1 (--scheduler local does)."
)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "batch",
        help="run `stereo run` on many pairs in parallel, resumably",
        description=(
            "Run every pair folder given (or found one level below a folder) into OUT/<pair name>/, in "
            "parallel: local processes (one per core by default) or a Dask distributed cluster. A failing pair "
            "does not stop the others. OUT/batch.json and OUT/batch.csv record every pair: status (ok, failed "
            "with the reason, skipped), the run's verdict on itself (good, suspect, failed), timings, counts, "
            "self-consistency figures and, when the pair has truth, "
            "the figures of `stereo eval`. Resumable: run again with the same arguments, it does only the pairs "
            "not complete (a complete pair has OUT/<name>/report.json made with the same config and output "
            "options). "
            "Exit status 1 when a pair failed. " + MEMORY_NOTE
        ),
    )
    parser.add_argument("pairs", nargs="+", help="pair folders, or folders of pair folders")
    parser.add_argument("--out", required=True, help="batch folder (created; an earlier batch in it is resumed)")
    parser.add_argument("--config", help="config YAML over the defaults for every pair (`stereo config --defaults` "
                                         "prints them)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="pairs at once: local processes, or LocalCluster workers (default: the cores); "
                             "a scheduler address brings its own workers")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on Dask: a scheduler address (tcp://host:8786), or `local` for a LocalCluster "
                             "(needs the extra: pip install 'stereo[dist]')")
    parser.add_argument("--retry-failed", action="store_true", help="run again the pairs that failed before")
    parser.add_argument("--no-report", action="store_true", help="skip report.html in every output (faster)")
    parser.add_argument("--resolution", type=float, metavar="M",
                        help="every DEM's cell size in metres, as `stereo run --resolution`")
    parser.add_argument("--crs", metavar="EPSG:CODE", help="every output's CRS, as `stereo run --crs`")
    parser.add_argument("--nodata", type=float, default=float("nan"), metavar="V",
                        help="the DEMs' empty cells, as `stereo run --nodata` (default: NaN)")
    add_force_flag(parser, "the outputs of earlier runs: run every pair again, complete ones too (never a folder "
                           "that is not a `stereo run` output)")
    add_noise_flags(parser, "each pair's output folder, verdict and scores as it ends")
    parser.set_defaults(func=run)


def _postfix(p: Progress) -> str:
    return f"ok {p.ok}, failed {p.failed}, skipped {p.skipped}, running {p.running}"


def run(args: argparse.Namespace) -> int:
    reporter = Reporter(args.quiet)
    say = reporter.say

    def on_start(executor: str, jobs: int) -> None:
        say(f"{jobs} pair(s) to do on {executor}" if jobs else
            "nothing to run: complete pairs are not run again (and failed ones only with --retry-failed)")

    def on_progress(p: Progress) -> None:
        if args.quiet:
            return
        reporter.advance(p.done, p.total, "stereo batch", "pair", _postfix(p))
        if p.record is not None:
            r = p.record
            if r["status"] == "failed":
                detail = f": {r['reason']}"
            elif r.get("ran_now") and r.get("wall_s") is not None:
                detail = f" ({r['wall_s']:.1f} s)"
            else:
                detail = ""
            say(f"[{p.done}/{p.total}] {r['name']} {r['status']}{detail}")
            scores = r.get("eval") or {}
            verbose_log().info(f"  {r['name']}: {r['out']}, verdict {r.get('verdict') or 'none'}"
                               + (f", NMAD {scores['nmad_m']:.3f} m, completeness {scores['completeness_pct']:.1f} %"
                                  if scores.get("nmad_m") is not None else ""))

    try:
        result = run_batch(args.pairs, args.out, args.config, workers=args.workers, scheduler=args.scheduler,
                           retry_failed=args.retry_failed, report_html=not args.no_report,
                           on_start=on_start, on_progress=on_progress, force=args.force,
                           resolution=args.resolution, crs=args.crs, nodata=args.nodata)
    finally:
        reporter.close()
    if not args.quiet:
        print(summary_table(result.records))
        t, v = result.tallies, verdict_tally(result.records)
        print(f"{t['ok']} ok, {t['failed']} failed, {t['skipped']} skipped ({v['good']} good, {v['suspect']} "
              f"suspect, {v['failed']} failed by their self-check) in {result.wall_s:.1f} s "
              f"({result.executor}); records in {args.out}/{BATCH_JSON} and {args.out}/{BATCH_CSV}")
    return 1 if result.tallies["failed"] else 0
