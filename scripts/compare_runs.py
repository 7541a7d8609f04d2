#!/usr/bin/env python
"""Two sets of runs of the same scenes scored on the ground both cover, printed; not a test.

A scene's height NMAD over the cells a DEM covers moves when a change adds or drops cells (the added ones are often
the hard ones), and the corpus's orientation moves it by several per cent when a few matches change. To tell what a
matcher change does to the DEMs, this script scores both runs of every scene on the cells both DEMs have
(:func:`stereo.eval.score_dem` with ``cells``), beside each run's own completeness, and prints the ratio of the
NMADs per scene and over all. A completeness gain is only worth its cells if they are as good as the rest: each scene's
row also scores the cells only B has (added) and those only A has (lost), so that a change which adds the edges of
wrong matches shows.

``RUNS_A`` and ``RUNS_B`` are folders with one `stereo run` output folder per scene, named as the scene's pair folder
in ``--pairs`` (as ``scripts/bench_corpus.py`` leaves them in ``CORPUS/_runs/ours``, overwritten by its next run:
copy it first). Scenes missing from either are listed and skipped.

Run: ``python scripts/compare_runs.py RUNS_A RUNS_B --pairs CORPUS``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from stereo.errors import InputError, StereoError
from stereo.eval.score import resample_to_grid, score_dem
from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair

# Ratios within this of 1 count as neither better nor worse.
SAME = 0.005


def coverage(pair_folder: Path, run_a: Path, run_b: Path) -> tuple[np.ndarray, np.ndarray]:
    """The cells of the pair's reference grid where each run's DEM has a value."""
    pair = read_pair(pair_folder)
    reference = pair.truth_dem if pair.truth_dem is not None else pair.ref_dsm
    if reference is None:
        raise StereoError(f"{pair_folder}: no truth/dem.tif or truth/ref_dsm.tif to score against")
    _, grid = read_geotiff(reference)
    have_a, have_b = (np.isfinite(resample_to_grid(*read_geotiff(run / "dem.tif"), grid)) for run in (run_a, run_b))
    return have_a, have_b


def _scored_on(pair: Path, run: Path, cells: np.ndarray) -> tuple[int, float]:
    """Cells scored and NMAD (m) of ``run`` on ``cells``; (0, NaN) where none of them is scored (score_dem
    refuses an empty set)."""
    if not cells.any():
        return 0, float("nan")
    try:
        result = score_dem(pair, run, cells=cells)
    except InputError:
        return 0, float("nan")
    return result["cells_scored"], result["nmad_m"]


def compare(pairs: Path, runs_a: Path, runs_b: Path) -> tuple[list[dict], list[str]]:
    """One row per scene both run folders hold (scene, cells, NMAD of each on the common cells, their ratio, each
    run's completeness; the count and NMAD of the cells only B has, ``added`` and ``nmad_added``, and of those only
    A has, ``lost`` and ``nmad_lost``), and the scenes skipped."""
    for folder in (pairs, runs_a, runs_b):
        if not folder.is_dir():
            raise StereoError(f"{folder}: folder not found")
    rows, skipped = [], []
    for pair in sorted(p for p in pairs.iterdir() if p.is_dir() and not p.name.startswith("_")):
        run_a, run_b = runs_a / pair.name, runs_b / pair.name
        if not ((run_a / "dem.tif").is_file() and (run_b / "dem.tif").is_file()):
            skipped.append(pair.name)
            continue
        have_a, have_b = coverage(pair, run_a, run_b)
        cells = have_a & have_b
        a, b = score_dem(pair, run_a, cells=cells), score_dem(pair, run_b, cells=cells)
        added, nmad_added = _scored_on(pair, run_b, have_b & ~have_a)
        lost, nmad_lost = _scored_on(pair, run_a, have_a & ~have_b)
        rows.append({"scene": pair.name, "cells": a["cells_scored"], "nmad_a": a["nmad_m"], "nmad_b": b["nmad_m"],
                     "ratio": b["nmad_m"] / a["nmad_m"] if a["nmad_m"] else float("nan"),
                     "complete_a": score_dem(pair, run_a)["completeness_pct"],
                     "complete_b": score_dem(pair, run_b)["completeness_pct"],
                     "added": added, "nmad_added": nmad_added, "lost": lost, "nmad_lost": nmad_lost})
    return rows, skipped


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs_a", type=Path)
    parser.add_argument("runs_b", type=Path)
    parser.add_argument("--pairs", type=Path, required=True, help="the folder of the scenes' pair folders")
    args = parser.parse_args(argv)
    try:
        rows, skipped = compare(args.pairs, args.runs_a, args.runs_b)
    except StereoError as error:
        print(f"compare_runs: error: {error}", file=sys.stderr)
        return 2
    print(f"{'scene':8} {'common cells':>12} {'NMAD A m':>9} {'NMAD B m':>9} {'B / A':>6} {'A %':>6} {'B %':>6} "
          f"{'B added':>8} {'NMAD m':>7} {'B lost':>7} {'NMAD m':>7}")
    for r in rows:
        print(f"{r['scene']:8} {r['cells']:12d} {r['nmad_a']:9.3f} {r['nmad_b']:9.3f} {r['ratio']:6.3f} "
              f"{r['complete_a']:6.1f} {r['complete_b']:6.1f} {r['added']:8d} {r['nmad_added']:7.3f} "
              f"{r['lost']:7d} {r['nmad_lost']:7.3f}")
    if rows:
        ratio = np.array([r["ratio"] for r in rows])
        better, worse = int(np.sum(ratio < 1 - SAME)), int(np.sum(ratio > 1 + SAME))
        print(f"on the common cells: median B / A {np.nanmedian(ratio):.3f}, B better on {better}, worse on {worse} "
              f"of {len(rows)} scenes, worst {np.nanmax(ratio):.3f}")
    if skipped:
        print(f"skipped (not in both): {', '.join(skipped)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
