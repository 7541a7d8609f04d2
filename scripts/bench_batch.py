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

Run: ``python scripts/bench_batch.py [--keep DIR] [--skip-dask] [--repeat N]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
from pathlib import Path

from stereo.batch import run_batch
from stereo.batch.executor import LocalExecutor
from stereo.batch.jobs import Job, run_job
from stereo.batch.tune import run_tune

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_pairs"
KINDS = ("quick", "hills", "urban")
N_PAIRS = 8
SPACE = ROOT / "configs" / "tune_space_example.yaml"


def peak_memory(base: Path) -> None:
    for html in (True, False):
        executor = LocalExecutor(1)  # a fresh process: its peak is this run's alone
        job = Job("hills", str(SAMPLES / "hills"), str(base / f"rss_hills_{html}"), None, force=True,
                  report_html=html)
        (_, record, error), = executor.map_unordered(run_job, [job])
        if error is not None or record["status"] != "ok":
            raise SystemExit(f"hills run failed: {error or record['reason']}")
        print(f"hills, {'with' if html else 'without'} report.html: peak RSS {record['peak_rss_mb']:.0f} MB, "
              f"{record['wall_s']:.2f} s")


def speed_up(base: Path, dask: bool, repeat: int) -> None:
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
    for scheduler, workers in setups:
        w = walls[(scheduler, workers)]
        print(f"  {names[(scheduler, workers)]}: best {min(w):.1f} s, median {statistics.median(w):.1f} s "
              f"({', '.join(f'{x:.1f}' for x in w)})")
    for scheduler in dict.fromkeys(s for s, _ in setups):
        one, two = walls[(scheduler, 1)], walls[(scheduler, 2)]
        print(f"  -> speed-up 2 vs 1 worker ({'--scheduler local' if scheduler else 'local processes'}): "
              f"{min(one) / min(two):.2f}x on the best times, "
              f"{statistics.median(one) / statistics.median(two):.2f}x on the medians")
    print(f"  (load average {os.getloadavg()[0]:.1f} at the end)")


def tuning(base: Path) -> None:
    result = run_tune([SAMPLES], SPACE, base / "tune", workers=2)
    best, default = result.best, result.base
    print(f"tuning over {', '.join(sorted(best.records))} with {SPACE.name} ({result.method}, "
          f"{len(result.trials)} trials, objective {result.objective}): {result.wall_s:.0f} s on 2 workers")
    for label, trial in (("best", best), ("default", default)):
        per_pair = ", ".join(f"{name} {r['eval']['nmad_m']:.3f}" for name, r in sorted(trial.records.items()))
        values = ", ".join(f"{k} = {v}" for k, v in trial.overrides.items()) or "defaults"
        print(f"  {label:8s} {trial.id} ({values}): objective {trial.objective:.4f}, mean NMAD "
              f"{trial.figures['nmad_m']:.3f} m, completeness {trial.figures['completeness_pct']:.1f} %; "
              f"NMAD by pair: {per_pair}")
    print(f"  leaderboard: {result.files['leaderboard']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", help="write the outputs here instead of a temporary folder")
    parser.add_argument("--skip-dask", action="store_true", help="skip the --scheduler local figures")
    parser.add_argument("--repeat", type=int, default=3, help="repeats of each batch timing (default 3)")
    args = parser.parse_args()
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_batch_"))
    base.mkdir(parents=True, exist_ok=True)
    peak_memory(base)
    speed_up(base, dask=not args.skip_dask, repeat=args.repeat)
    tuning(base)
    print(f"outputs in {base}")


if __name__ == "__main__":
    main()
