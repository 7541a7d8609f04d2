#!/usr/bin/env python
"""Figures of the matcher (issue 4), printed; not a test.

* ``sample_pairs/hills`` (1024x1024 synthetic oblique pair with exact truth):
  the share of the overlap matched at grid step 2, the error of accepted
  matches against the truth cameras and DEM (a first-image pixel's ray is cast
  into the truth DEM and the hit projected into the second image), and Q's
  symmetric epipolar RMS over true correspondences.

* Middlebury's motorcycle (``skimage.data.stereo_motorcycle``, rectified, with
  ground-truth disparity): density and the share of accepted pixels with
  disparity error > 1 px and > 2 px, with the default configuration and with
  ``configs/close_range.yaml`` (made for such scenes).
* The Pleiades pair of ``../shared/data`` (when present): Q's symmetric
  epipolar RMS over the ground-control observations, and the matched share of
  the image.
* Speed and peak memory: wall time of ``match_pair`` at 512, 1024 and 2048 px
  (the Pleiades left/right images resampled to each size, or the
  motorcycle when the shared data is absent), and the peak resident memory.

The figures go to this script's section of ``BENCHMARKS.md`` (``--no-write``
to only print them, ``--md PATH`` to write another file).

Run: ``python scripts/bench_match.py [--no-write] [--md PATH]``.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import cv2
import numpy as np
from skimage import data

from stereo.config import load_config
from stereo.memory import keep_freed_memory
from stereo.geometry.projection import project
from stereo.geometry.residuals import epipolar_distance
from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.match.pipeline import match_pair
from stereo.synth.raycast import RayCaster
from stereo.synth.terrain import Heightfield

import benchmarks_md

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


def hills() -> list[list[str]]:
    folder = ROOT / "sample_pairs" / "hills"
    pair = read_pair(folder)
    P1, P2 = pair.truth_cameras["left"], pair.truth_cameras["right"]
    caster = RayCaster(Heightfield(*read_geotiff(folder / "truth" / "dem.tif")))
    t = time.perf_counter()
    result = match_pair(pair.left.data, pair.right.data, *pair.tiepoints)
    wall = time.perf_counter() - t
    # The overlap: grid points whose ground point the second camera sees.
    grid_uv = np.concatenate([result.uv1, result.rejected_uv1])
    X = caster.cast_pixels(P1, grid_uv)
    seen = np.isfinite(X[:, 0])
    uv2 = project(P2, np.where(seen[:, None], X, 0.0))
    h2, w2 = pair.right.data.shape
    inside = seen & (uv2[:, 0] >= 0) & (uv2[:, 1] >= 0) & (uv2[:, 0] <= w2 - 1) & (uv2[:, 1] <= h2 - 1)
    back = caster.cast_pixels(P2, np.where(inside[:, None], uv2, 0.0))
    overlap = inside & (np.linalg.norm(np.nan_to_num(back, nan=1e9) - np.where(inside[:, None], X, 0), axis=1) < 0.5)
    n_acc = len(result.uv1)
    accepted_in_overlap = overlap[:n_acc]
    err = np.linalg.norm(result.uv2 - uv2[:n_acc], axis=1)[accepted_in_overlap]
    sel = np.flatnonzero(overlap)[:: max(1, overlap.sum() // 20000)]
    q_rms = np.sqrt(np.mean(epipolar_distance(result.Q, grid_uv[sel], uv2[sel]) ** 2))
    print("hills (sample pair, 1024x1024, exact truth)")
    print(f"  overlap matched    {100 * accepted_in_overlap.sum() / overlap.sum():6.1f} %   (target >= 90 %)")
    print(f"  median error       {np.median(err):6.3f} px  (target < 0.15)")
    print(f"  errors > 2 px      {100 * np.mean(err > 2):6.2f} %   (target < 0.5 %)")
    print(f"  Q epipolar RMS     {q_rms:6.3f} px  over true correspondences (target < 0.2)")
    print(f"  wall               {wall:6.2f} s   stages {result.timings}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak memory        {peak:6.0f} MB  (process so far: reading, rendering truth, this match)")
    return [["hills", "overlap matched", f"{100 * accepted_in_overlap.sum() / overlap.sum():.1f} %", ">= 90 %"],
            ["hills", "median match error", f"{np.median(err):.3f} px", "< 0.15 px"],
            ["hills", "match errors > 2 px", f"{100 * np.mean(err > 2):.2f} %", "< 0.5 %"],
            ["hills", "Q epipolar RMS, true correspondences", f"{q_rms:.3f} px", "< 0.2 px"],
            ["hills", "match_pair wall", f"{wall:.2f} s", ""],
            ["hills", "peak memory (reading, truth, match)", f"{peak:.0f} MB", ""]]


def motorcycle(config_name: str | None = None) -> list[list[str]]:
    left, right, disp = data.stereo_motorcycle()
    g1 = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    g2 = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY).astype(np.float32)
    rng = np.random.default_rng(0)
    tie1 = np.array([[150, 100], [600, 120], [200, 400], [620, 420], [380, 250]], float)
    known = np.isfinite(disp)
    for row in tie1:  # move each tie point right until it has a true disparity
        while not known[int(row[1]), int(row[0])]:
            row[0] += 7
    d_tie = disp[tie1[:, 1].astype(int), tie1[:, 0].astype(int)]
    tie2 = tie1 - np.column_stack([d_tie, np.zeros(5)]) + rng.normal(0, 2.0, (5, 2))
    t = time.perf_counter()
    config = load_config(None if config_name is None else ROOT / "configs" / config_name)
    result = match_pair(g1, g2, tie1, tie2, config)
    wall = time.perf_counter() - t
    rows, cols = result.uv1[:, 1].astype(int), result.uv1[:, 0].astype(int)
    truth = disp[rows, cols]
    scored = np.isfinite(truth)
    grid = result.measured[scored]  # the grid's matches; the fill points (matching.fill_points_px) apart
    err_all = np.abs(result.uv1[:, 0] - result.uv2[:, 0] - truth)[scored]
    err, err_fill = err_all[grid], err_all[~grid]
    step = 2
    density = result.counts["accepted"] / result.counts["grid_points"]
    fill_bad = f"{100 * np.mean(err_fill > 2):.2f} % of {len(err_fill)}" if len(err_fill) else "none"
    print(f"motorcycle (741x500, Middlebury truth), config {config_name or 'default'}")
    print(f"  density            {100 * density:6.1f} %   (accepted grid points / all grid points, step {step})")
    print(f"  error > 1 px       {100 * np.mean(err > 1):6.2f} %")
    print(f"  error > 2 px       {100 * np.mean(err > 2):6.2f} %   (target < 4 % at >= 75 % density)")
    print(f"  median |error|     {np.median(err):6.3f} px")
    print(f"  fill points > 2 px {fill_bad}")
    print(f"  wall               {wall:6.2f} s")
    name = f"motorcycle ({config_name or 'default'})"
    return [[name, f"density (step {step})", f"{100 * density:.1f} %", ">= 75 %"],
            [name, "disparity error > 1 px", f"{100 * np.mean(err > 1):.2f} %", ""],
            [name, "disparity error > 2 px", f"{100 * np.mean(err > 2):.2f} %", "< 4 %"],
            [name, "median disparity error", f"{np.median(err):.3f} px", ""],
            [name, "fill points' disparity error > 2 px", fill_bad, ""],
            [name, "match_pair wall", f"{wall:.2f} s", ""]]


def pleiades(rows: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    folder = SHARED / "pleiades_pair"
    if not folder.is_dir():
        print("pleiades_pair: ../shared/data absent, skipped")
        return None
    pair = read_pair(folder)
    t = time.perf_counter()
    result = match_pair(pair.left.data, pair.right.data, *pair.tiepoints)
    wall = time.perf_counter() - t
    g = pair.gcps
    left = {i: k for k, i in zip(np.flatnonzero(g.image == "left"), g.ids[g.image == "left"])}
    both = [(left[i], k) for k, i in zip(np.flatnonzero(g.image == "right"), g.ids[g.image == "right"]) if i in left]
    a = np.array(both)
    rms = np.sqrt(np.mean(epipolar_distance(result.Q, g.uv[a[:, 0]], g.uv[a[:, 1]]) ** 2))
    print("pleiades_pair (real, 1024x1024, 12-bit)")
    print(f"  Q epipolar RMS     {rms:6.3f} px  over {len(a)} GCPs (target < 0.5)")
    matched = 100 * result.counts['accepted'] / result.counts['grid_points']
    print(f"  matched            {matched:6.1f} % of the image (target >= 85 %)")
    print(f"  wall               {wall:6.2f} s   stages {result.timings}")
    matched = 100 * result.counts['accepted'] / result.counts['grid_points']
    rows += [["pleiades_pair", f"Q epipolar RMS over {len(a)} GCPs", f"{rms:.3f} px", "< 0.5 px"],
             ["pleiades_pair", "matched share of the image", f"{matched:.1f} %", ">= 85 %"],
             ["pleiades_pair", "match_pair wall", f"{wall:.2f} s", ""]]
    return pair.left.data, pair.right.data, *pair.tiepoints


def scaling(images, source: str) -> list[list[str]]:
    left, right, tie1, tie2 = images
    print("speed (all stages, grid step 2)")
    rows = []
    for size in (512, 1024, 2048):
        f = size / left.shape[0]  # resampled copies: the same scene at each size
        a = cv2.resize(left, None, fx=f, fy=f, interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_CUBIC)
        b = cv2.resize(right, None, fx=f, fy=f, interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_CUBIC)
        t1, t2 = tie1 * f, tie2 * f
        t = time.perf_counter()
        result = match_pair(a, b, t1, t2)
        wall = time.perf_counter() - t
        mpx = a.size / 1e6
        print(f"  {a.shape[1]:5d}x{a.shape[0]:<5d} {wall:6.2f} s  {wall / mpx:5.2f} s/Mpx  "
              f"accepted {result.counts['accepted']}")
        rows.append([f"{source} at {a.shape[1]}x{a.shape[0]}", "match_pair wall",
                     f"{wall:.2f} s ({wall / mpx:.2f} s/Mpx, {result.counts['accepted']} accepted)", ""])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak resident memory {peak:.0f} MB (whole script)")
    rows.append(["whole script", "peak resident memory", f"{peak:.0f} MB", ""])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    keep_freed_memory()  # as the command line does (stereo.memory)
    start = time.perf_counter()
    rows = hills()
    rows += motorcycle()
    rows += motorcycle("close_range.yaml")
    images = pleiades(rows)
    source = "pleiades_pair"
    if images is None:
        source = "motorcycle"
        left, right, disp = data.stereo_motorcycle()
        g1 = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float32)
        g2 = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY).astype(np.float32)
        tie1 = np.array([[150, 100], [600, 120], [200, 400], [620, 420], [380, 250]], float)
        images = (g1, g2, tie1, tie1 - [40.0, 0.0])
    rows += scaling(images, source)
    body = benchmarks_md.table(["pair", "figure", "value", "target"], rows)
    benchmarks_md.write_section("bench_match.py", body, args, time.perf_counter() - start)


if __name__ == "__main__":
    main()
