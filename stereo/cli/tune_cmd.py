"""``stereo tune <pairs...> --space FILE --out <dir>``: search config values for the best DEMs."""

from __future__ import annotations

import argparse

from stereo.batch.batch import Progress
from stereo.batch.tune import OBJECTIVES, SEARCHES, leaderboard_table, run_tune
from stereo.cli.batch_cmd import MEMORY_NOTE
from stereo.cli.flags import add_force_flag, add_noise_flags
from stereo.cli.progress import Reporter, verbose_log

DEFAULT_BUDGET = 100


def register(subparsers: argparse._SubParsersAction) -> None:
    objectives = "; ".join(f"{name}: {meaning} ({better} is better)"
                           for name, (better, meaning) in OBJECTIVES.items())
    parser = subparsers.add_parser(
        "tune",
        help="search a space of config values for the best DEMs over some pairs",
        description=(
            "Run trials of the config values of a search space (YAML: for each config key a list of values, "
            "or a range {from: A, to: B, step: S}; see configs/tune_space_example.yaml) over the pairs, "
            "through the same executor as `stereo batch`: the whole grid when it fits --budget runs (a trial "
            "on a pair is one run), otherwise successive halving over the pairs (random points when there is "
            "one pair). The base config (--config, or the defaults) is run too, as trial `base`. Writes "
            "OUT/leaderboard.csv (best first, every figure), OUT/best.yaml (a ready config file), "
            "OUT/objective.png (objective against each parameter), OUT/tune.json and the trials' outputs in "
            f"OUT/trials/. Objectives: {objectives}. " + MEMORY_NOTE
        ),
    )
    parser.add_argument("pairs", nargs="+", help="pair folders, or folders of pair folders")
    parser.add_argument("--space", required=True, metavar="FILE", help="search space YAML")
    parser.add_argument("--out", required=True, help="tuning folder (created; an earlier run's trials are reused)")
    parser.add_argument("--config", help="base config YAML (default: the defaults)")
    parser.add_argument("--budget", type=int, default=DEFAULT_BUDGET, metavar="N",
                        help=f"most runs (trials x pairs) of the search, the base apart (default {DEFAULT_BUDGET})")
    parser.add_argument("--search", choices=SEARCHES, default="auto",
                        help="auto (grid if it fits the budget, else halving), grid, random or halving")
    parser.add_argument("--objective", choices=tuple(OBJECTIVES),
                        help="what to optimise (default: combined when every pair has truth, else self)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random draw of points (default 0)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="runs at once: local processes, or LocalCluster workers (default: the cores); "
                             "a scheduler address brings its own workers")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="run on Dask: a scheduler address (tcp://host:8786), or `local` for a LocalCluster")
    add_force_flag(parser, "the trials' earlier outputs in OUT: run every trial again instead of reusing them")
    add_noise_flags(parser, "every run as it ends, even under the progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    reporter = Reporter(args.quiet)
    say = reporter.say

    def on_start(executor: str, method: str, runs: int) -> None:
        say(f"{method} search: up to {runs} run(s) on {executor}")

    def on_progress(p: Progress) -> None:
        if args.quiet:
            return
        shown = reporter.advance(p.done, p.total, "stereo tune", "run",
                                 f"ok {p.ok + p.skipped}, failed {p.failed}, running {p.running}")
        if p.record is not None:
            r = p.record
            line = f"[{p.done}/{p.total}] {r['name']} {r['status']}" + (f": {r['reason']}" if r["reason"] else "")
            if not shown:
                say(line)
            else:
                verbose_log().info(line)

    try:
        result = run_tune(args.pairs, args.space, args.out, config=args.config, budget=args.budget,
                          search=args.search, objective=args.objective, workers=args.workers,
                          scheduler=args.scheduler, seed=args.seed, on_start=on_start, on_progress=on_progress,
                          force=args.force)
    finally:
        reporter.close()
    for warning in result.warnings:
        say(f"warning: {warning}")
    if not args.quiet:
        print(f"objective: {result.objective} = {OBJECTIVES[result.objective][1]} "
              f"({OBJECTIVES[result.objective][0]} is better); {result.method} search")
        print(leaderboard_table(result.trials, result.keys))
    if result.best is None:
        say("no trial succeeded on every pair; see the reasons in the leaderboard")
        return 1
    if not args.quiet:
        best, base = result.best, result.base
        versus = ""
        if base is not None and base.objective is not None and base is not best:
            versus = f" (base config: {base.objective:.4g})"
        print(f"best: trial {best.id}, objective {best.objective:.4g}{versus} -> {result.files['best']}")
        print(f"leaderboard {result.files['leaderboard']}, plot {result.files['plot']}")
    return 0
