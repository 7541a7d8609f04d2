#!/usr/bin/env python
"""Where a synthetic pair's height error comes from, printed; not a test.

Matches the pair (default ``sample_pairs/urban``, the pair whose NMAD target
of issue 5 is missed), then, against the pair's truth:

* the matches' error along the true epipolar lines (px), as an NMAD, split by
  the distance in the first image to the nearest sloping surface (a wall
  face, a roof's pitch, any cell where the true height changes by more than
  0.3 m per pixel): window matching degrades near them;
* the height NMAD of the DEM triangulated with the true cameras from the same
  matches (the orientation's share left out), then with parts of the matches
  replaced by their exact positions: all those within 1 px of the truth (what
  the sub-pixel errors cost), and only those 9 px or more from a slope.

Run: ``python scripts/error_budget.py [PAIR] [--config FILE]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from scipy import ndimage

from stereo.config import Config, load_config
from stereo.dem import make_dem
from stereo.eval import score_dem
from stereo.eval.metrics import NMAD_FACTOR
from stereo.geometry import fundamental_from_cameras
from stereo.io.geotiff import read_geotiff, write_geotiff
from stereo.io.pairfolder import read_pair
from stereo.match.pipeline import match_pair
from stereo.memory import keep_freed_memory
from stereo.recon.points import world_points
from stereo.synth.cameras import project
from stereo.synth.raycast import RayCaster
from stereo.synth.visibility import visible
from stereo.synth.terrain import Heightfield

ROOT = Path(__file__).resolve().parents[1]
SLOPE_M_PER_PX = 0.3
FAR_PX = 9.0


def nmad(x: np.ndarray) -> float:
    return float(NMAD_FACTOR * np.median(np.abs(x - np.median(x))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pair", nargs="?", default=str(ROOT / "sample_pairs" / "urban"))
    parser.add_argument("--config", default=None)
    args = parser.parse_args()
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
    height = caster.cast_pixels(P1, np.column_stack([u.ravel(), v.ravel()]).astype(float))[:, 2].reshape(h, w)
    slope = np.nan_to_num(np.hypot(*np.gradient(height)), nan=np.inf) > SLOPE_M_PER_PX
    to_slope = ndimage.distance_transform_edt(~slope)[m.uv1[:, 1].astype(int), m.uv1[:, 0].astype(int)]

    print(f"{Path(args.pair).name}: {len(m.uv1)} matches, {int(seen.sum())} of them on ground both cameras see")
    print(f"  error along the true epipolar lines, NMAD: {nmad(along[seen]):.3f} px")
    for lo, hi in ((0, 3), (3, FAR_PX), (FAR_PX, np.inf)):
        s = seen & (to_slope >= lo) & (to_slope < hi)
        print(f"    {lo:g}-{hi:g} px from a slope: {nmad(along[s]):.3f} px over {int(s.sum())} matches")

    def dem_nmad(uv2: np.ndarray) -> float:
        pts = world_points(P1, P2, m.uv1, uv2, pair.gcps.world_xyz)
        product = make_dem(pts.xyz[pts.keep], pair.dem_resolution or 1.0, fill_max_px=config.dem.fill_max_px,
                           epsg=pair.crs_epsg)
        with tempfile.TemporaryDirectory() as out:
            write_geotiff(Path(out) / "dem.tif", product.dem, product.grid)
            return score_dem(args.pair, out)["nmad_m"]

    print("  height NMAD with the true cameras:")
    print(f"    as matched: {dem_nmad(m.uv2):.3f} m")
    for label, s in (("within 1 px of the truth", seen & (np.abs(along) < 1.0)),
                     (f"{FAR_PX:g} px or more from a slope", seen & (to_slope >= FAR_PX))):
        uv2 = m.uv2.copy()
        uv2[s] = exact2[s]
        print(f"    the matches {label} exact ({int(s.sum())}): {dem_nmad(uv2):.3f} m")


if __name__ == "__main__":
    main()
