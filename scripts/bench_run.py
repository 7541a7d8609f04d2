#!/usr/bin/env python
"""Figures of `stereo run` (issue 5), printed; not a test.

For each pair: the run's wall time (whole run, and without report.html), and
the DEM scored by `stereo eval` (against the synthetic truth, or against the
reference DSM of the real Pleiades pair):

* ``sample_pairs/hills``: targets completeness >= 95 %, NMAD <= 0.3 m,
  RMSE <= 1.0 m, 99th percentile |e| <= 3 m, whole run (no report) < 5 s;
* ``sample_pairs/urban``: completeness >= 85 %, NMAD <= 0.5 m;
* ``../shared/data/pleiades_pair``: NMAD <= 0.45 m, completeness >= 95 %;
* ``../shared/data/mountain_b8``: an independent renderer's steep mountain
  (issue 16), against the OpenCV pipeline's 74 % and 0.32 m.

Also, for the synthetic pairs, the same DEM computed with the true cameras
in place of the orientation (what the ground control's noise costs).

Then the triplets (issue 6): each triplet run on its three views, and each of
its three pairs run alone (two-view pair folders made from the triplet's
files: left-right, left-third, right-third, their tie points the triplet's,
for right-third the GCPs that both images see; GCP rows, truth cameras and
the reference renamed to the pair's views), all scored on the same cells
(``stereo eval`` of the triplet folder: the reference DSM's valid cells, or
the ground the left and right cameras see; for a synthetic triplet also on
all the ground, that the left camera and at least one other see):

* ``../shared/data/pleiades_triplet``: completeness and NMAD both better than
  the best of its three pairs;
* a synthetic triplet of ``stereo synth --views 3`` (hills, 1024 px, seed 0):
  completeness higher than the best pair, NMAD no worse.

Each DEM's NMAD is over the cells it has, and a pair that covers little of
the ground (the synthetic right-third pair, 56 %) may cover its easier part;
so the triplet is also scored against each pair on the cells both have
(``score_dem``'s ``cells``), and "no worse" is judged there.

The figures go to this script's section of ``BENCHMARKS.md`` (one section
per ``--config`` and ``--triplets-only`` choice; ``--no-write`` to only print
them, ``--md PATH`` to write another file).

Run: ``python scripts/bench_run.py [--keep DIR] [--triplets-only] [--config FILE] [--no-write] [--md PATH]``
(``--config configs/close_range.yaml``: the figures of that configuration).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from stereo.dem import make_dem
from stereo.eval import resample_to_grid, score_dem, visible_cells
from stereo.io.geotiff import read_geotiff, write_geotiff
from stereo.io.pairfolder import GroundControl, read_pair, write_pair
from stereo.memory import keep_freed_memory
from stereo.recon.points import world_points
from stereo.run import run_pair
from stereo.synth import SynthSpec, synthesize

import benchmarks_md

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"

PAIRS = [
    ("hills", ROOT / "sample_pairs" / "hills"),
    ("urban", ROOT / "sample_pairs" / "urban"),
    ("pleiades_pair", SHARED / "pleiades_pair"),
    ("mountain_b8", SHARED / "mountain_b8"),
]

# A folder, or None for the synthetic triplet made into the output folder.
TRIPLETS = [
    ("pleiades_triplet", SHARED / "pleiades_triplet"),
    ("synthetic_triplet", None),
]
SYNTHETIC_TRIPLET = SynthSpec(views=3)

TRIPLET_PAIRS = (("left", "right"), ("left", "third"), ("right", "third"))


def with_true_cameras(result, folder: Path, base: Path) -> dict:
    """The DEM triangulated with the truth cameras from the same matches,
    scored as ``stereo eval`` scores the run's (on the cells both cameras see)."""
    cams = result.pair.truth_cameras
    m = result.match
    pts = world_points(cams["left"], cams["right"], m.uv1, m.uv2, result.pair.gcps.world_xyz)
    product = make_dem(pts.xyz[pts.keep], result.dem.grid.resolution, result.config.dem, epsg=result.pair.crs_epsg)
    out = base / f"{folder.name}_true_cameras"
    out.mkdir(exist_ok=True)
    write_geotiff(out / "dem.tif", product.dem, product.grid)
    return score_dem(folder, out)


def pair_folder_of_triplet(triplet, a: str, b: str, folder: Path) -> Path:
    """The two-view pair folder of views ``a`` and ``b`` of a triplet (``a``
    becomes left, ``b`` right), with the truth and the reference renamed."""
    p = read_pair(triplet)
    g = p.gcps
    rows = np.isin(g.image, (a, b))
    gcps = GroundControl(g.ids[rows], g.world_xyz[rows], np.where(g.image[rows] == a, "left", "right"), g.uv[rows])
    if (a, b) == ("left", "right"):
        ties = p.tiepoints
    elif (a, b) == ("left", "third"):
        ties = p.tiepoints_third
    else:  # no clicked right-third tie points: the GCPs both images see
        ga, gb = g.select(a), g.select(b)
        _, ia, ib = np.intersect1d(ga.ids, gb.ids, return_indices=True)
        ties = (ga.uv[ia], gb.uv[ib])
    if folder.exists():
        shutil.rmtree(folder)
    write_pair(folder, getattr(p, a), getattr(p, b), ties, gcps, crs=p.crs_epsg, dem_resolution=p.dem_resolution,
               extra_yaml=p.config_overrides or None)
    (folder / "truth").mkdir(exist_ok=True)
    for path in (p.truth_dem, p.ref_dsm):
        if path is not None:
            shutil.copy(path, folder / "truth" / path.name)
    if p.truth_cameras is not None:
        cameras = {"left": p.truth_cameras[a].tolist(), "right": p.truth_cameras[b].tolist()}
        (folder / "truth" / p.truth_cameras_path.name).write_text(json.dumps(cameras))
    return folder


def stereo_ground(folder: Path) -> np.ndarray:
    """The cells of a synthetic triplet's truth that the left camera and at
    least one other see: the ground a DEM of any of its pairs can be made of
    (the truth itself reaches further, to what hides that ground)."""
    pair = read_pair(folder)
    truth, grid = read_geotiff(pair.truth_dem)
    sizes = {view: (image.width, image.height) for view, image in zip(pair.views, pair.images)}
    return np.logical_or.reduce([visible_cells(truth, grid, pair.truth_cameras, sizes, views=("left", view))
                                 for view in pair.views if view != "left"])


def triplet_figures(name: str, folder: Path, base: Path, config: str | None) -> tuple[list, list]:
    """A triplet's run and its three pairs' runs, scored on common cells: the
    rows of the runs' table and of the same-cells table."""
    rows, same_cells = [], []
    runs = {"triplet": folder}
    for a, b in TRIPLET_PAIRS:
        runs[f"{a}-{b}"] = pair_folder_of_triplet(folder, a, b, base / f"{name}_{a}_{b}")
    truth = read_pair(folder).truth_dem
    ground = stereo_ground(folder) if truth is not None else None
    figures = {}
    for label, source in runs.items():
        out = base / f"{name}_{label}_out"
        t = time.perf_counter()
        result = run_pair(source, out, config, force=True, write_report_html=False)
        wall = time.perf_counter() - t
        scores = {"common": score_dem(folder, out)}
        if truth is not None:
            scores["all ground"] = score_dem(folder, out, ref=truth, cells=ground)
        figures[label] = scores
        line = ", ".join(f"{mask}: completeness {s['completeness_pct']:.2f} %, NMAD {s['nmad_m']:.3f} m, "
                         f"RMSE {s['rmse_m']:.3f} m, bias {s['bias_m']:+.3f} m" for mask, s in scores.items())
        print(f"  {label:12s} {wall:5.1f} s  {line}")
        rows += [[name, label, mask, f"{s['completeness_pct']:.2f}", f"{s['nmad_m']:.3f}", f"{s['rmse_m']:.3f}",
                  f"{s['bias_m']:+.3f}", f"{wall:.1f}"] for mask, s in scores.items()]
        if label == "triplet":
            checks = result.report["counts"]["triple_checks"]
            print(f"               triple checks: {json.dumps(checks)}")
            print(f"               tracks: {json.dumps(result.report['counts']['tracks'])}")
    for mask in figures["triplet"]:
        three = figures["triplet"][mask]
        pairs = [figures[label][mask] for label in runs if label != "triplet"]
        best_c = max(s["completeness_pct"] for s in pairs)
        print(f"  {mask}: triplet completeness {three['completeness_pct']:.2f} % vs best pair {best_c:.2f} % "
              f"({'better' if three['completeness_pct'] > best_c else 'NOT better'})")
        # Each DEM's NMAD is over its own cells; a pair that covers less
        # (right-third sees a part of the ground) may cover the easier part,
        # so each pair is also compared with the triplet on the cells both have.
        reference = truth if mask == "all ground" else None
        _, ref_grid = read_geotiff(three["reference"])
        has = {label: np.isfinite(resample_to_grid(*read_geotiff(base / f"{name}_{label}_out" / "dem.tif"), ref_grid))
               for label in runs}
        worse = []
        for label in runs:
            if label == "triplet":
                continue
            both = has["triplet"] & has[label] & (ground if mask == "all ground" else True)
            s3 = score_dem(folder, base / f"{name}_triplet_out", ref=reference, cells=both)
            s2 = score_dem(folder, base / f"{name}_{label}_out", ref=reference, cells=both)
            print(f"    on the {s3['cells_scored']} scored cells the triplet and {label} both have: "
                  f"NMAD {s3['nmad_m']:.3f} m against {s2['nmad_m']:.3f} m")
            same_cells.append([name, mask, label, s3["cells_scored"], f"{s3['nmad_m']:.3f}", f"{s2['nmad_m']:.3f}"])
            if s3["nmad_m"] > s2["nmad_m"]:
                worse.append(label)
        own = ", ".join(f"{p['nmad_m']:.3f}" for p in pairs)
        verdict = "no worse than every pair" if not worse else "WORSE than " + ", ".join(worse)
        print(f"  {mask}: triplet NMAD {three['nmad_m']:.3f} m over its cells, the pairs' {own} m over theirs; "
              f"on the same cells {verdict}")
    return rows, same_cells


def main() -> None:
    keep_freed_memory()  # as the command line does (stereo.memory)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", help="write the outputs here instead of a temporary folder")
    parser.add_argument("--triplets-only", action="store_true", help="only the triplet figures")
    parser.add_argument("--config", help="a config file for every run (default: the built-in defaults)")
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    start = time.perf_counter()
    pair_rows, triplet_rows, same_cells = [], [], []
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_run_"))
    base.mkdir(parents=True, exist_ok=True)
    for name, folder in [] if args.triplets_only else PAIRS:
        if not folder.is_dir():
            print(f"{name}: {folder} absent, skipped")
            continue
        out = base / name
        t = time.perf_counter()
        run_pair(folder, base / f"{name}_noreport", args.config, force=True, write_report_html=False)
        wall_plain = time.perf_counter() - t
        t = time.perf_counter()
        result = run_pair(folder, out, args.config, force=True)
        wall_full = time.perf_counter() - t
        scores = score_dem(folder, out)
        print(f"{name}: {scores['reference']}")
        report_kb = (out / "report.html").stat().st_size / 1024
        report_s = result.report["timings_s"]["report"]
        print(f"  wall: {wall_plain:.2f} s without the report, {wall_full:.2f} s with it; report.html "
              f"{report_kb:.0f} KB, built in {report_s:.2f} s")
        print(f"  stages: {result.report['timings_s']}")
        for key in ("completeness_pct", "bias_m", "rmse_m", "nmad_m", "p99_abs_m", "within_1m_pct",
                    "q_epipolar_rms_px", "cells_scored"):
            value = scores.get(key)
            print(f"  {key:20s} {value:.3f}" if isinstance(value, float) else f"  {key:20s} {value}")
        print(f"  gcp rms: {result.report['residuals']['gcp_rms_px']:.3f} px, "
              f"{result.report['residuals']['gcp_rms_m']:.3f} m; blunders {result.report['residuals']['blunder_ids']}")
        if result.pair.truth_cameras is not None and result.pair.truth_dem is not None:
            true = with_true_cameras(result, folder, base)
            print(f"  with the true cameras: NMAD {true['nmad_m']:.3f} m, bias {true['bias_m']:+.3f} m")
        residuals = result.report["residuals"]
        pair_rows.append([name, f"{scores['completeness_pct']:.2f}", f"{scores['nmad_m']:.3f}",
                          f"{scores['rmse_m']:.3f}",
                          f"{scores['bias_m']:+.3f}", f"{scores['p99_abs_m']:.3f}", f"{scores['within_1m_pct']:.2f}",
                          f"{residuals['gcp_rms_px']:.3f} px, {residuals['gcp_rms_m']:.3f} m",
                          f"{true['nmad_m']:.3f}" if result.pair.truth_cameras is not None
                          and result.pair.truth_dem is not None else "",
                          f"{wall_plain:.2f}", f"{wall_full:.2f}",
                          f"{report_kb:.0f}", f"{report_s:.2f}"])
    for name, folder in TRIPLETS:
        if folder is None:
            folder = base / name
            if not folder.is_dir():
                synthesize(folder, SYNTHETIC_TRIPLET, command=SYNTHETIC_TRIPLET.command(str(folder)))
        elif not folder.is_dir():
            print(f"{name}: {folder} absent, skipped")
            continue
        print(f"{name}: {folder}")
        rows, cells = triplet_figures(name, folder, base, args.config)
        triplet_rows += rows
        same_cells += cells
    print(f"outputs in {base}")
    parts = []
    if pair_rows:
        parts.append("Pairs, scored by `stereo eval` (NMAD, RMSE, bias, p99 in m; wall in s, without and\n"
                     "with report.html; the report's size and its build time, the run's `report` stage):\n\n"
                     + benchmarks_md.table(
                         ["pair", "completeness %", "NMAD", "RMSE", "bias", "p99 abs", "within 1 m %", "GCP RMS",
                          "NMAD, true cameras", "wall", "wall with report", "report.html KB",
                          "report build s"], pair_rows))
    if triplet_rows:
        parts.append("Triplets and their three pairs on the triplet's cells (`common`) and, for a synthetic\n"
                     "triplet, on all the ground the left camera and another see (`all ground`); NMAD, RMSE,\n"
                     "bias in m, wall in s:\n\n"
                     + benchmarks_md.table(["triplet", "run", "cells", "completeness %", "NMAD", "RMSE", "bias",
                                            "wall"], triplet_rows))
        parts.append("The triplet against each pair on the cells both have (NMAD in m):\n\n" + benchmarks_md.table(
            ["triplet", "cells", "pair", "cells scored", "triplet NMAD", "pair NMAD"], same_cells))
    name = "bench_run.py" + (" --triplets-only" if args.triplets_only else "")
    if args.config:
        name += f" --config {Path(args.config).name}"
    benchmarks_md.write_section(name, "\n\n".join(parts), args, time.perf_counter() - start)


if __name__ == "__main__":
    main()
