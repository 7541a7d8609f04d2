#!/usr/bin/env python
"""Figures of `stereo batch` and `stereo tune` (issue 8), printed; not a test.

* Peak resident memory of one run of ``sample_pairs/hills`` (1024 x 1024
  images), measured in a fresh worker process (``resource.getrusage``), with
  and without report.html: the figure ``stereo batch --help`` states.
* Speed-up of a batch of 8 pairs (copies of the three sample pairs in turn:
  quick, hills, urban, quick, ...) with 2 workers against 1, on local
  processes and on a Dask LocalCluster (``--scheduler local``); without
  report.html; wall time includes starting the workers. The timings are
  repeated, interleaved, and the best and the median given, since other
  work on the machine slows some repeats.
* A tuning run over ``sample_pairs/`` with ``configs/tune_space_example.yaml``
  (12 points, objective ``combined``): the best point's NMAD against the
  default config's, mean over the pairs and pair by pair.

The figures go to this script's section of ``BENCHMARKS.md`` (``--no-write``
to only print them, ``--md PATH`` to write another file).

Run: ``python scripts/bench_batch.py [--keep DIR] [--skip-dask] [--repeat N] [--no-write] [--md PATH]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from stereo.batch import run_batch
from stereo.batch.executor import LocalExecutor
from stereo.batch.jobs import Job, run_job
from stereo.batch.tune import run_tune

import benchmarks_md

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_pairs"
KINDS = ("quick", "hills", "urban")
N_PAIRS = 8
SPACE = ROOT / "configs" / "tune_space_example.yaml"


def peak_memory(base: Path) -> list[list[str]]:
    rows = []
    for html in (True, False):
        executor = LocalExecutor(1)  # a fresh process: its peak is this run's alone
        job = Job("hills", str(SAMPLES / "hills"), str(base / f"rss_hills_{html}"), None, force=True,
                  report_html=html)
        (_, record, error), = executor.map_unordered(run_job, [job])
        if error is not None or record["status"] != "ok":
            raise SystemExit(f"hills run failed: {error or record['reason']}")
        print(f"hills, {'with' if html else 'without'} report.html: peak RSS {record['peak_rss_mb']:.0f} MB, "
              f"{record['wall_s']:.2f} s")
        rows.append([f"hills, one run {'with' if html else 'without'} report.html", "peak RSS, wall",
                     f"{record['peak_rss_mb']:.0f} MB, {record['wall_s']:.2f} s"])
    return rows


def speed_up(base: Path, dask: bool, repeat: int) -> list[list[str]]:
    pairs = base / "pairs8"
    for i in range(N_PAIRS):
        kind = KINDS[i % len(KINDS)]
        shutil.copytree(SAMPLES / kind, pairs / f"p{i}_{kind}")
    print(f"batch of {N_PAIRS} pairs ({', '.join(sorted(p.name for p in pairs.iterdir()))}) on "
          f"{os.cpu_count()} cores, no report.html, best and median of {repeat} interleaved repeats "
          f"(the machine is shared: load average {os.getloadavg()[0]:.1f} at the start):")
    setups = [(scheduler, workers) for scheduler in ((None, "local") if dask else (None,)) for workers in (1, 2)]
    walls: dict = {setup: [] for setup in setups}
    names = {}
    for rep in range(repeat):
        for scheduler, workers in setups:
            out = base / f"batch_{scheduler or 'processes'}_{workers}_{rep}"
            result = run_batch([pairs], out, workers=workers, scheduler=scheduler, report_html=False)
            if result.tallies["ok"] != N_PAIRS:
                raise SystemExit(f"batch failed: {result.tallies}")
            walls[(scheduler, workers)].append(result.wall_s)
            names[(scheduler, workers)] = result.executor
    rows = []
    for scheduler, workers in setups:
        w = walls[(scheduler, workers)]
        print(f"  {names[(scheduler, workers)]}: best {min(w):.1f} s, median {statistics.median(w):.1f} s "
              f"({', '.join(f'{x:.1f}' for x in w)})")
        rows.append([f"batch of {N_PAIRS} pairs, {names[(scheduler, workers)]}", f"wall, best and median of {repeat}",
                     f"{min(w):.1f} s, {statistics.median(w):.1f} s"])
    for scheduler in dict.fromkeys(s for s, _ in setups):
        one, two = walls[(scheduler, 1)], walls[(scheduler, 2)]
        print(f"  -> speed-up 2 vs 1 worker ({'--scheduler local' if scheduler else 'local processes'}): "
              f"{min(one) / min(two):.2f}x on the best times, "
              f"{statistics.median(one) / statistics.median(two):.2f}x on the medians")
        rows.append([f"batch of {N_PAIRS} pairs, {'--scheduler local' if scheduler else 'local processes'}",
                     "speed-up of 2 workers over 1, best and median",
                     f"{min(one) / min(two):.2f}x, {statistics.median(one) / statistics.median(two):.2f}x"])
    print(f"  (load average {os.getloadavg()[0]:.1f} at the end)")
    return rows


def tuning(base: Path) -> list[list[str]]:
    result = run_tune([SAMPLES], SPACE, base / "tune", workers=2)
    best, default = result.best, result.base
    print(f"tuning over {', '.join(sorted(best.records))} with {SPACE.name} ({result.method}, "
          f"{len(result.trials)} trials, objective {result.objective}): {result.wall_s:.0f} s on 2 workers")
    rows = [[f"tune over {', '.join(sorted(best.records))}, {SPACE.name}",
             f"wall ({result.method}, {len(result.trials)} trials, 2 workers)", f"{result.wall_s:.0f} s"]]
    for label, trial in (("best", best), ("default", default)):
        per_pair = ", ".join(f"{name} {r['eval']['nmad_m']:.3f}" for name, r in sorted(trial.records.items()))
        values = ", ".join(f"{k} = {v}" for k, v in trial.overrides.items()) or "defaults"
        print(f"  {label:8s} {trial.id} ({values}): objective {trial.objective:.4f}, mean NMAD "
              f"{trial.figures['nmad_m']:.3f} m, completeness {trial.figures['completeness_pct']:.1f} %; "
              f"NMAD by pair: {per_pair}")
        rows.append([f"tune: {label} trial {trial.id} ({values})", f"objective {result.objective}; mean NMAD, "
                     "completeness; NMAD by pair",
                     f"{trial.objective:.4f}; {trial.figures['nmad_m']:.3f} m, "
                     f"{trial.figures['completeness_pct']:.1f} %; {per_pair} m"])
    print(f"  leaderboard: {result.files['leaderboard']}")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", help="write the outputs here instead of a temporary folder")
    parser.add_argument("--skip-dask", action="store_true", help="skip the --scheduler local figures")
    parser.add_argument("--repeat", type=int, default=3, help="repeats of each batch timing (default 3)")
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    start = time.perf_counter()
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_batch_"))
    base.mkdir(parents=True, exist_ok=True)
    rows = peak_memory(base)
    rows += speed_up(base, dask=not args.skip_dask, repeat=args.repeat)
    rows += tuning(base)
    print(f"outputs in {base}")
    name = "bench_batch.py" + (" --skip-dask" if args.skip_dask else "")
    benchmarks_md.write_section(name, benchmarks_md.table(["what", "figure", "value"], rows), args,
                                time.perf_counter() - start)


if __name__ == "__main__":
    main()
