#!/usr/bin/env python
"""How well ``dem_error.tif`` predicts the DEM's real error (issue 19), printed; not a test.

Renders synthetic pairs with ``stereo synth`` (into ``--folder``, default a
temporary folder), runs ``stereo run`` on each (:func:`stereo.run.run_pair`)
and compares, on the cells that both true cameras see, the DEM's real error
``DEM - truth`` with the error layer's predicted sigma:

* the share of cells whose ``|DEM - truth|`` is within 1, 2 and 3 sigmas
  (a calibrated Gaussian layer gives 68.3, 95.4 and 99.7 %), for the
  measured cells, the filled ones and all together;
* Spearman's rank correlation of sigma with ``|DEM - truth|`` (``abs(e)`` in the tables).

The scenes (:data:`BENCH`) are a hills, an urban and a mountain scene of
seeds that :data:`CALIBRATION` does not use. ``--fit`` fits the constants of
:mod:`stereo.dem.uncertainty` instead, by maximum likelihood on the
calibration scenes (three seeds of each terrain, with other angles, scales
and base-to-height ratios), every scene weighing the same, and prints them
(to be copied into the module); the figures then are those of the fitted
constants on the calibration scenes.

The figures go to this script's section of ``BENCHMARKS.md`` (``--no-write``
to only print them, ``--md PATH`` to write another file).

Run: ``python scripts/bench_error.py [--folder DIR] [--fit] [--no-write] [--md PATH]``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import optimize, stats

from stereo.dem import uncertainty
from stereo.dem.grid import rasterize
from stereo.eval import resample_to_grid, visible_cells
from stereo.geometry import fundamental_from_cameras, project
from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.run import orientation_height_m, run_pair
from stereo.synth.raycast import RayCaster
from stereo.synth.terrain import Heightfield
from stereo.synth.visibility import visible

import benchmarks_md

ROOT = Path(__file__).resolve().parents[1]
SIZE = 512

# (name, stereo synth options)
BENCH = [
    ("hills", ["--terrain", "hills", "--seed", "10"]),
    ("urban", ["--terrain", "urban", "--seed", "10"]),
    ("mountain", ["--terrain", "mountain", "--seed", "10", "--roll-diff", "90", "--scale", "1.5"]),
]
CALIBRATION = [
    ("hills_0", ["--terrain", "hills", "--seed", "0"]),
    ("hills_1", ["--terrain", "hills", "--seed", "1", "--off-nadir", "20", "--roll-diff", "90"]),
    ("hills_2", ["--terrain", "hills", "--seed", "2", "--off-nadir", "40", "--scale", "0.8"]),
    ("urban_0", ["--terrain", "urban", "--seed", "0"]),
    ("urban_1", ["--terrain", "urban", "--seed", "1", "--off-nadir", "20", "--roll-diff", "-60"]),
    ("urban_2", ["--terrain", "urban", "--seed", "5", "--off-nadir", "35", "--scale", "1.5"]),
    ("mountain_0", ["--terrain", "mountain", "--seed", "0"]),
    ("mountain_1", ["--terrain", "mountain", "--seed", "1", "--roll-diff", "90", "--scale", "1.5"]),
    ("mountain_2", ["--terrain", "mountain", "--seed", "2", "--off-nadir", "25", "--base-height", "0.3"]),
]
GAUSSIAN_SHARES = (68.27, 95.45, 99.73)


@dataclass
class Cells:
    """One scene's scored cells: the real error, the predicted sigma,
    whether filled, and the error layer's terms (for the fit); ``matches``:
    the matches' real errors and precisions (:func:`match_errors`)."""

    name: str
    error: np.ndarray
    sigma: np.ndarray
    filled: np.ndarray
    terms: dict
    matches: tuple | None = None


def render(folder: Path, name: str, options: list[str]) -> Path:
    """The pair ``name`` rendered by ``stereo synth`` into ``folder`` (kept when there)."""
    pair = folder / name
    if not (pair / "truth" / "dem.tif").is_file():
        cmd = [sys.executable, "-m", "stereo", "synth", str(pair), "--size", str(SIZE), *options, "--force"]
        subprocess.run(cmd, check=True, capture_output=True)
    return pair


def scene_cells(folder: Path, name: str, options: list[str], fit: bool = False) -> Cells:
    """Run the scene and gather its scored cells (and with ``fit`` its matches' errors)."""
    pair_dir = render(folder, name, options)
    result = run_pair(pair_dir, folder / f"{name}_out", force=True, write_report_html=False)
    dem = result.dem
    grid = dem.grid
    pair = read_pair(pair_dir)
    truth, truth_grid = read_geotiff(pair.truth_dem)
    sizes = {view: (img.width, img.height) for view, img in zip(pair.views, pair.images)}
    seen = visible_cells(truth, truth_grid, pair.truth_cameras, sizes)
    true_z = resample_to_grid(truth, truth_grid, grid)
    scored = resample_to_grid(seen.astype(np.float32), truth_grid, grid) > 0.999
    scored &= np.isfinite(dem.dem) & np.isfinite(true_z) & np.isfinite(dem.error)
    kept = result.points.keep
    raster = rasterize(result.points.xyz[kept], grid, result.points.sigma[kept])
    terms = uncertainty.error_terms(raster.dem, raster.error, orientation_height_m(result.orientation, result.points))
    return Cells(name, (dem.dem - true_z)[scored].astype(float), dem.error[scored].astype(float),
                 dem.filled[scored].astype(bool), {k: v[scored] for k, v in terms.items()},
                 match_errors(pair, result.match) if fit else None)


def match_errors(pair, match) -> tuple[np.ndarray, np.ndarray]:
    """The matches' real errors along the true epipolar lines (px of the
    second image; the truth's ground point of each first-image pixel,
    projected by the true second camera, as ``scripts/error_budget.py``
    finds them), and their predicted precision, for the matches on ground
    the second camera sees."""
    P1, P2 = pair.truth_cameras["left"], pair.truth_cameras["right"]
    caster = RayCaster(Heightfield(*read_geotiff(pair.truth_dem)))
    ground = caster.cast_pixels(P1, match.uv1)
    seen = visible(caster, P2, (pair.right.width, pair.right.height), ground, tolerance=0.5)
    seen &= np.all(np.isfinite(ground), axis=1)
    lines = np.column_stack([match.uv1, np.ones(len(match.uv1))]) @ fundamental_from_cameras(P1, P2).T
    along = np.column_stack([lines[:, 1], -lines[:, 0]])
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    error = np.sum((match.uv2 - project(P2, np.nan_to_num(ground))) * along, axis=1)
    return error[seen], match.precision[seen]


def shares(error: np.ndarray, sigma: np.ndarray) -> list[float]:
    """Percent of cells within 1, 2 and 3 sigmas."""
    ratio = np.abs(error) / sigma
    return [100.0 * float(np.mean(ratio <= k)) for k in (1, 2, 3)]


def rows_of(cells: Cells) -> list[list[object]]:
    """Table rows of one scene: measured, filled, all."""
    rows = []
    for part, which in (("measured", ~cells.filled), ("filled", cells.filled), ("all", np.ones_like(cells.filled))):
        e, s = cells.error[which], cells.sigma[which]
        if len(e) < 10:
            rows.append([cells.name, part, len(e), "", "", "", "", "", ""])
            continue
        rho = stats.spearmanr(s, np.abs(e)).statistic
        rows.append([cells.name, part, len(e), *(f"{v:.1f}" for v in shares(e, s)), f"{rho:.2f}",
                     f"{np.median(s):.3f}", f"{np.median(np.abs(e)):.3f}"])
    return rows


def fit(scenes: list[Cells]) -> dict[str, float]:
    """The constants of maximum likelihood: each scene's mean Gaussian
    negative log-likelihood of its errors under the predicted sigmas, summed
    over the scenes (so each weighs the same), minimised over the logs of
    the constants."""
    names = uncertainty.CONSTANTS

    def cost(logs: np.ndarray) -> float:
        constants = dict(zip(names, np.exp(logs)))
        total = 0.0
        for c in scenes:
            sigma = uncertainty.combine(c.terms, constants)
            total += float(np.mean(np.log(sigma) + 0.5 * np.square(c.error / sigma)))
        return total

    fits = [optimize.minimize(cost, np.full(len(names), np.log(start)), method="L-BFGS-B",
                              bounds=[(-12.0, 3.0)] * len(names)) for start in (1.0, 0.3, 0.1)]
    return dict(zip(names, np.exp(min(fits, key=lambda r: r.fun).x)))


def match_rows(scenes: list[Cells]) -> list[list[object]]:
    """Per scene, the matches' precision against their real errors: the share
    within one precision, the multiple of it that holds 68.3 % of them, and
    the rank correlation."""
    rows = []
    for c in scenes:
        error, precision = c.matches
        ratio = np.abs(error) / precision
        rows.append([c.name, len(error), f"{100 * np.mean(ratio <= 1):.1f}", f"{np.quantile(ratio, 0.6827):.2f}",
                     f"{stats.spearmanr(precision, np.abs(error)).statistic:.2f}", f"{np.median(precision):.3f}",
                     f"{np.median(np.abs(error)):.3f}"])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", help="where to render the pairs and runs (default: a temporary folder)")
    parser.add_argument("--fit", action="store_true", help="fit the constants on the calibration scenes")
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(args.folder) if args.folder else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        scenes = [scene_cells(folder, name, options, args.fit)
                  for name, options in (CALIBRATION if args.fit else BENCH)]
    notes = []
    if args.fit:
        header = ["scene", "matches", "within 1 precision %", "68.3 % within (x precision)",
                  "Spearman of precision with abs(e)", "median precision (px)", "median abs(e) (px)"]
        notes.append("The matches' precision (`stereo.match.epipolar.precision_along`) against their real errors "
                     "along the true epipolar lines:\n\n" + benchmarks_md.table(header, match_rows(scenes)))
        constants = fit(scenes)
        print("fitted constants:", ", ".join(f"{k} = {v:.4g}" for k, v in constants.items()))
        notes.append("The error layer's constants fitted (`stereo.dem.uncertainty`): "
                     + ", ".join(f"`{k} = {v:.3g}`" for k, v in constants.items()) + "; the shares below are "
                     "those of the fitted constants.")
        for c in scenes:
            c.sigma = uncertainty.combine(c.terms, constants)
    header = ["scene", "which cells", "cells", "within 1 sigma %", "within 2 sigma %", "within 3 sigma %",
              "Spearman of sigma with abs(e)", "median sigma (m)", "median abs(e) (m)"]
    rows = [row for c in scenes for row in rows_of(c)]
    together = Cells("all scenes", np.concatenate([c.error for c in scenes]),
                     np.concatenate([c.sigma for c in scenes]), np.concatenate([c.filled for c in scenes]), {})
    rows += rows_of(together)
    body = "\n\n".join([
        ("Calibration scenes (`--fit`)" if args.fit else "Bench scenes") + f", {SIZE} px pairs of `stereo synth`: "
        + "; ".join(f"{name}: `{' '.join(options)}`" for name, options in (CALIBRATION if args.fit else BENCH))
        + f". A calibrated layer has {', '.join(f'{s:g}' for s in GAUSSIAN_SHARES)} % within 1, 2, 3 sigmas.",
        *notes,
        benchmarks_md.table(header, rows),
    ])
    print(body)
    name = "bench_error.py calibration" if args.fit else "bench_error.py"
    benchmarks_md.write_section(name, body, args, time.perf_counter() - start)


if __name__ == "__main__":
    main()
