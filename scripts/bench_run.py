#!/usr/bin/env python
"""Figures of `stereo run` (issue 5), printed; not a test.

For each pair: the run's wall time (whole run, and without report.html), and
the DEM scored by `stereo eval` (against the synthetic truth, or against the
reference DSM of the real Pleiades pair):

* ``sample_pairs/hills``: targets completeness >= 95 %, NMAD <= 0.3 m,
  RMSE <= 1.0 m, 99th percentile |e| <= 3 m, whole run (no report) < 5 s;
* ``sample_pairs/urban``: completeness >= 85 %, NMAD <= 0.5 m;
* ``../shared/data/pleiades_pair``: NMAD <= 0.45 m, completeness >= 95 %.

Also, for the synthetic pairs, the same DEM computed with the true cameras
in place of the orientation (what the ground control's noise costs).

Run: ``python scripts/bench_run.py [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from stereo.dem import make_dem
from stereo.eval import score_dem
from stereo.eval.score import resample_to_grid
from stereo.io.geotiff import read_geotiff
from stereo.recon.points import world_points
from stereo.run import run_pair

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"

PAIRS = [
    ("hills", ROOT / "sample_pairs" / "hills"),
    ("urban", ROOT / "sample_pairs" / "urban"),
    ("pleiades_pair", SHARED / "pleiades_pair"),
]


def with_true_cameras(result) -> dict:
    """NMAD of the DEM triangulated with the truth cameras from the same matches."""
    cams = result.pair.truth_cameras
    m = result.match
    pts = world_points(cams["left"], cams["right"], m.uv1, m.uv2, result.pair.gcps.world_xyz)
    product = make_dem(pts.xyz[pts.keep], result.dem.grid.resolution, fill_max_px=result.config.dem.fill_max_px,
                       epsg=result.pair.crs_epsg)
    truth, grid = read_geotiff(result.pair.truth_dem)
    e = resample_to_grid(product.dem, product.grid, grid) - truth
    e = e[np.isfinite(e)]
    return {"nmad_m": 1.4826 * float(np.median(np.abs(e - np.median(e)))), "bias_m": float(np.mean(e))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", help="write the outputs here instead of a temporary folder")
    args = parser.parse_args()
    base = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_run_"))
    for name, folder in PAIRS:
        if not folder.is_dir():
            print(f"{name}: {folder} absent, skipped")
            continue
        out = base / name
        t = time.perf_counter()
        run_pair(folder, base / f"{name}_noreport", force=True, write_report_html=False)
        wall_plain = time.perf_counter() - t
        t = time.perf_counter()
        result = run_pair(folder, out, force=True)
        wall_full = time.perf_counter() - t
        scores = score_dem(folder, out)
        print(f"{name}: {scores['reference']}")
        print(f"  wall: {wall_plain:.2f} s without the report, {wall_full:.2f} s with it")
        print(f"  stages: {result.report['timings_s']}")
        for key in ("completeness_pct", "bias_m", "rmse_m", "nmad_m", "p99_abs_m", "within_1m_pct",
                    "q_epipolar_rms_px", "cells_scored"):
            value = scores.get(key)
            print(f"  {key:20s} {value:.3f}" if isinstance(value, float) else f"  {key:20s} {value}")
        print(f"  gcp rms: {result.report['residuals']['gcp_rms_px']:.3f} px, "
              f"{result.report['residuals']['gcp_rms_m']:.3f} m; blunders {result.report['residuals']['blunder_ids']}")
        if result.pair.truth_cameras is not None and result.pair.truth_dem is not None:
            true = with_true_cameras(result)
            print(f"  with the true cameras: NMAD {true['nmad_m']:.3f} m, bias {true['bias_m']:+.3f} m")
    print(f"outputs in {base}")


if __name__ == "__main__":
    main()
