#!/usr/bin/env python
"""Peak memory and wall time of the tiled DEM stage against the grid's size (issue 18), printed; not a test.

For each grid side (``--sides``, cells of 1 m; 8000 is a 64-megapixel pair's
64 M-cell grid), a child process of its own:

* makes points on a synthetic surface (hills, flat roofs 12 m high, round
  holes and long strips without points) at ``--density`` points per cell (a
  64-megapixel pair matched every second pixel gives about 0.25), in chunks
  of 512 x 512 cells in a shuffled order, as image tiles would give them,
  appended to a :class:`~stereo.io.pointstore.PointStore` as they are made;
* runs :func:`~stereo.dem.tiled.make_dem_tiled` over the store with
  ``--tile`` cells a side and the default ``dem`` config, writing the four
  layers into a temporary folder;
* reports its wall time (points and DEM apart) and its peak resident
  memory (``ru_maxrss`` of the child, the whole process: Python, numpy,
  OpenCV and the stage).

It then runs :func:`~stereo.dem.layers.make_dem` on the points of the
smallest side in a child of its own (same surface and density) for the
whole-grid stage's peak memory per cell, the figure the tiles are there to
avoid. The figures go to this script's section of ``BENCHMARKS.md``
(``--no-write`` to only print them, ``--md PATH`` to write another file).

Run: ``nice -n 5 python scripts/bench_dem_tiles.py [--sides 2000 8000] [--density 0.25] [--tile N]
[--no-write] [--md PATH]``
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchmarks_md  # the bench scripts' shared writer, beside this file

X0, Y0 = 500_000.0, 4_200_000.0
CHUNK = 512  # cells a side of the chunks the points are made in


def surface(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Hills with flat roofs 12 m high on a 200 m pattern (metres from the grid's corner)."""
    roofs = ((x % 200) < 60) & ((y % 150) < 50)
    return 300 + 30 * np.sin(x / 450) * np.cos(y / 350) + 8 * np.sin(x / 45) + 12 * roofs


def kept(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """No points in round holes 16 m across every 300 m and strips 6 m wide every 700 m."""
    holes = np.hypot((x % 300) - 150, (y % 300) - 150) < 8
    strips = ((x + 0.5 * y) % 700) < 6
    return ~holes & ~strips


def chunks(side: int, density: float, seed: int = 0):
    """``(xyz, sigma, reliable)`` chunk by chunk, in a shuffled order of the chunks."""
    rng = np.random.default_rng(seed)
    origins = [(r, c) for r in range(0, side, CHUNK) for c in range(0, side, CHUNK)]
    for k in rng.permutation(len(origins)):
        r, c = origins[k]
        h, w = min(CHUNK, side - r), min(CHUNK, side - c)
        n = rng.poisson(density * h * w)
        x, y = c + rng.random(n) * w, r + rng.random(n) * h
        keep = kept(x, y)
        x, y = x[keep], y[keep]
        z = surface(x, y) + rng.normal(0, 0.1, len(x))
        yield (np.column_stack([X0 + x, Y0 + y, z]), rng.uniform(0.05, 0.2, len(x)).astype(np.float32),
               rng.random(len(x)) < 0.8)


def child(side: int, density: float, tile: int, whole: bool) -> dict:
    """One measurement, in this (child) process: the figures as a dict."""
    from stereo.dem import make_dem
    from stereo.dem.tiled import make_dem_tiled
    from stereo.io.pointstore import PointStore

    started = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=Path(__file__).resolve().parents[1]) as folder:
        if whole:
            parts = list(chunks(side, density))
            xyz, sigma, reliable = (np.concatenate([p[i] for p in parts]) for i in range(3))
            del parts
            points_s = time.perf_counter() - started
            product = make_dem(xyz, 1.0, sigma=sigma, reliable=reliable)
            cells, valid, tiles = product.dem.size, product.cells_valid, 1
            n = len(xyz)
        else:
            with PointStore(Path(folder) / "points", 256.0) as store:
                for xyz, sigma, reliable in chunks(side, density):
                    store.append(xyz, sigma=sigma, reliable=reliable)
                points_s = time.perf_counter() - started
                result = make_dem_tiled(store, 1.0, out_dir=folder, tile_cells=tile)
                cells = result.grid.width * result.grid.height
                valid, tiles, n = result.cells_valid, result.tiles, store.count
        dem_s = time.perf_counter() - started - points_s
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"cells": cells, "points": n, "valid": valid, "tiles": tiles, "points_s": points_s, "dem_s": dem_s,
            "peak_bytes": peak}


def run_child(side: int, density: float, tile: int, whole: bool) -> dict:
    command = [sys.executable, __file__, "--child", str(side), "--density", str(density), "--tile", str(tile)]
    if whole:
        command.append("--whole")
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"bench_dem_tiles.py: the child for side {side} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    from stereo.dem.tiled import TILE_CELLS

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sides", type=int, nargs="+", default=[2000, 8000], help="grid sides in cells of 1 m")
    parser.add_argument("--density", type=float, default=0.25, help="points per cell (default 0.25)")
    parser.add_argument("--tile", type=int, default=TILE_CELLS, help=f"tile side in cells (default {TILE_CELLS})")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--whole", action="store_true", help=argparse.SUPPRESS)
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.density, args.tile, args.whole)))
        return
    started = time.perf_counter()
    header = ["stage", "grid (cells)", "points", "tiles", "points made (s)", "DEM (s)", "peak RSS (MB)",
              "peak per cell (B)"]
    rows = []
    runs = [(side, False) for side in args.sides] + [(min(args.sides), True)]
    for side, whole in runs:
        f = run_child(side, args.density, args.tile, whole)
        label = "make_dem (whole grid)" if whole else f"make_dem_tiled (tile {args.tile})"
        rows.append([label, f"{side} x {side} = {f['cells'] / 1e6:.1f} M", f"{f['points'] / 1e6:.2f} M", f["tiles"],
                     f"{f['points_s']:.1f}", f"{f['dem_s']:.1f}", f"{f['peak_bytes'] / 1e6:.0f}",
                     f"{f['peak_bytes'] / f['cells']:.0f}"])
        print(" | ".join(str(cell) for cell in rows[-1]), flush=True)
    body = (f"Synthetic points at {args.density} per 1 m cell (`scripts/bench_dem_tiles.py`'s surface), default "
            "`dem` config; peak RSS of the child process doing the stage (points made in chunks of 512 x 512 "
            "cells and, for the tiled stage, appended to a PointStore as made).\n\n"
            + benchmarks_md.table(header, rows))
    benchmarks_md.write_section("bench_dem_tiles.py", body, args, time.perf_counter() - started)


if __name__ == "__main__":
    main()
