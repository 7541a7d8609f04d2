#!/usr/bin/env python
"""Where a synthetic pair's height error comes from, printed; not a test.

Matches the pair (default ``sample_pairs/urban``, the pair with the tightest
NMAD target of issue 5), then, against the pair's truth:

* the matches' error along the true epipolar lines (px), as an NMAD, split by
  the distance in the first image to the nearest sloping surface (a wall
  face, a roof's pitch, any cell where the true height changes by more than
  0.3 m per pixel): window matching degrades near them;
* the height NMAD of the DEM triangulated with the true cameras from the same
  matches (the orientation's share left out), then with parts of the matches
  replaced by their exact positions: all those within 1 px of the truth (what
  the sub-pixel errors cost), and only those 9 px or more from a slope;
* the ceiling of window correlation on the pair: the height NMAD, with the
  true cameras, when every grid point's window (of the matcher's size) is
  sampled in the second image at each of its pixels' true matches, the
  window shifted as a whole by -1, 0 and +1 px along the true epipolar lines
  and the parabola's vertex taken as the match's error. A matcher that knew
  each window's shape exactly, steps and all, would measure this well: what
  is left between it and "as matched" is the cost of not knowing the shapes.

The figures go to this script's section of ``BENCHMARKS.md``, one section per
pair and ``--config`` (``--no-write`` to only print them, ``--md PATH`` to write
another file).

Run: ``python scripts/error_budget.py [PAIR] [--config FILE] [--no-write] [--md PATH]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from stereo.config import Config, load_config
from stereo.dem import make_dem
from stereo.eval import score_dem
from stereo.geometry import fundamental_from_cameras
from stereo.io.geotiff import read_geotiff, write_geotiff
from stereo.io.pairfolder import read_pair
from stereo.match.correlate import parabola_offset, window_offsets
from stereo.match.pipeline import match_pair
from stereo.match.slanted import shifted_ncc
from stereo.memory import keep_freed_memory
from stereo.recon.points import world_points
from stereo.robust import nmad
from stereo.geometry.projection import project
from stereo.synth.raycast import RayCaster
from stereo.synth.visibility import visible
from stereo.synth.terrain import Heightfield

import benchmarks_md

ROOT = Path(__file__).resolve().parents[1]
SLOPE_M_PER_PX = 0.3
FAR_PX = 9.0


def window_ceiling(image1: np.ndarray, image2: np.ndarray, exact2: np.ndarray, along_dir: np.ndarray,
                   seen: np.ndarray, uv1: np.ndarray, window: int) -> np.ndarray:
    """The error (px, along the lines) of a window match at the pixels
    ``uv1`` (N, 2) of ``image1`` when the window's pixels are sampled in
    ``image2`` at their true matches ``exact2`` (h, w, 2) moved together along
    their true lines ``along_dir`` (h, w, 2): the parabola's vertex through
    the NCCs at -1, 0 and +1 px (:func:`stereo.match.slanted.shifted_ncc`),
    over the pixels the second camera sees (``seen``, (h, w)); 0 where the
    middle NCC is not the largest."""
    h, w = image1.shape
    du, dv = window_offsets(window // 2).astype(np.intp).T
    exact2, along_dir = exact2.astype(np.float32), along_dir.astype(np.float32)  # cv2.remap's maps
    whole = np.ones(image2.shape, np.float32)
    offsets = []
    for start in range(0, len(uv1), 4096):  # cv2.remap takes maps of fewer than 32767 rows
        r = uv1[start : start + 4096, 1].astype(np.intp)[:, None] + dv
        c = uv1[start : start + 4096, 0].astype(np.intp)[:, None] + du
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        r, c = np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)
        lines = ((exact2[r, c, 0], exact2[r, c, 1], None), (along_dir[r, c, 0], along_dir[r, c, 1], None))
        (left, middle, right), _ = shifted_ncc(image1[r, c], image2, whole, lines, np.zeros(r.shape, np.float32),
                                               inside & seen[r, c])
        offsets.append(np.where((middle >= left) & (middle >= right), parabola_offset(left, middle, right), 0.0))
    return np.concatenate(offsets)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pair", nargs="?", default=str(ROOT / "sample_pairs" / "urban"))
    parser.add_argument("--config", default=None)
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    start = time.perf_counter()
    keep_freed_memory()
    pair = read_pair(args.pair)
    if pair.truth_cameras is None or pair.truth_dem is None:
        raise SystemExit(f"{args.pair}: needs truth/cameras.json and truth/dem.tif")
    config = load_config(args.config) if args.config else Config()
    P1, P2 = pair.truth_cameras["left"], pair.truth_cameras["right"]
    caster = RayCaster(Heightfield(*read_geotiff(pair.truth_dem)))
    m = match_pair(pair.left.data, pair.right.data, *pair.tiepoints, config=config)

    truth_xyz = caster.cast_pixels(P1, m.uv1)
    exact2 = project(P2, np.nan_to_num(truth_xyz))
    seen = visible(caster, P2, (pair.right.width, pair.right.height), truth_xyz, tolerance=0.5)
    lines = np.column_stack([m.uv1, np.ones(len(m.uv1))]) @ fundamental_from_cameras(P1, P2).T
    along_dir = np.column_stack([lines[:, 1], -lines[:, 0]])
    along_dir /= np.linalg.norm(along_dir, axis=1, keepdims=True)
    along = np.sum((m.uv2 - exact2) * along_dir, axis=1)

    h, w = pair.left.data.shape
    v, u = np.mgrid[0:h, 0:w]
    pix = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    pix_xyz = caster.cast_pixels(P1, pix)  # every pixel's ground point, for the slopes and the ceiling
    height = pix_xyz[:, 2].reshape(h, w)
    slope = np.nan_to_num(np.hypot(*np.gradient(height)), nan=np.inf) > SLOPE_M_PER_PX
    to_slope = ndimage.distance_transform_edt(~slope)[m.uv1[:, 1].astype(int), m.uv1[:, 0].astype(int)]

    print(f"{Path(args.pair).name}: {len(m.uv1)} matches, {int(seen.sum())} of them on ground both cameras see")
    print(f"  error along the true epipolar lines, NMAD: {nmad(along[seen]):.3f} px")
    rows = [["matches on ground both cameras see", "error along the true lines, NMAD",
             f"{nmad(along[seen]):.3f} px over {int(seen.sum())} of {len(m.uv1)}"]]
    for lo, hi in ((0, 3), (3, FAR_PX), (FAR_PX, np.inf)):
        s = seen & (to_slope >= lo) & (to_slope < hi)
        print(f"    {lo:g}-{hi:g} px from a slope: {nmad(along[s]):.3f} px over {int(s.sum())} matches")
        rows.append([f"matches {lo:g}-{hi:g} px from a slope", "error along the true lines, NMAD",
                     f"{nmad(along[s]):.3f} px over {int(s.sum())}"])

    def dem_nmad(uv2: np.ndarray) -> float:
        pts = world_points(P1, P2, m.uv1, uv2, pair.gcps.world_xyz)
        product = make_dem(pts.xyz[pts.keep], pair.dem_resolution or 1.0, config.dem, epsg=pair.crs_epsg)
        with tempfile.TemporaryDirectory() as out:
            write_geotiff(Path(out) / "dem.tif", product.dem, product.grid)
            return score_dem(args.pair, out)["nmad_m"]

    print("  height NMAD with the true cameras:")
    as_matched = dem_nmad(m.uv2)
    print(f"    as matched: {as_matched:.3f} m")
    rows.append(["as matched", "height NMAD, true cameras", f"{as_matched:.3f} m"])
    for label, s in (("within 1 px of the truth", seen & (np.abs(along) < 1.0)),
                     (f"{FAR_PX:g} px or more from a slope", seen & (to_slope >= FAR_PX))):
        uv2 = m.uv2.copy()
        uv2[s] = exact2[s]
        exact = dem_nmad(uv2)
        print(f"    the matches {label} exact ({int(s.sum())}): {exact:.3f} m")
        rows.append([f"the matches {label} exact ({int(s.sum())})", "height NMAD, true cameras", f"{exact:.3f} m"])

    # The ceiling, on the same grid: every pixel's true match and line.
    pix_seen = visible(caster, P2, (pair.right.width, pair.right.height), pix_xyz, tolerance=0.5).reshape(h, w)
    pix2 = project(P2, np.nan_to_num(pix_xyz)).reshape(h, w, 2)
    pix_lines = np.column_stack([pix, np.ones(len(pix))]) @ fundamental_from_cameras(P1, P2).T
    pix_dir = np.column_stack([pix_lines[:, 1], -pix_lines[:, 0]])
    pix_dir = (pix_dir / np.linalg.norm(pix_dir, axis=1, keepdims=True)).reshape(h, w, 2)
    window = config.matching.window
    offset = window_ceiling(pair.left.data.astype(np.float32), pair.right.data.astype(np.float32), pix2, pix_dir,
                            pix_seen, m.uv1[seen], window)
    uv2 = m.uv2.copy()
    uv2[seen] = exact2[seen] + offset[:, None] * along_dir[seen]
    ceiling = dem_nmad(uv2)
    print(f"  the ceiling of {window} px windows that know their shapes: {nmad(offset):.3f} px along the lines, "
          f"height NMAD {ceiling:.3f} m with the true cameras")
    rows.append([f"the ceiling of {window} px windows that know their shapes",
                 "error along the lines, NMAD; height NMAD, true cameras", f"{nmad(offset):.3f} px; {ceiling:.3f} m"])
    name = f"error_budget.py {Path(args.pair).name}" + (f" --config {Path(args.config).name}" if args.config else "")
    benchmarks_md.write_section(name, benchmarks_md.table(["what", "figure", "value"], rows), args,
                                time.perf_counter() - start)


if __name__ == "__main__":
    main()
