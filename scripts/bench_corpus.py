#!/usr/bin/env python
"""A corpus of synthetic scenes, each run by `stereo batch` and by an OpenCV baseline (issue 16, item 4); not a test.

:func:`make_corpus` renders the scenes of :data:`CORPUS` (or of :data:`SLICE`,
the small ones that ``tests/synth/test_corpus_slice.py`` runs in CI, or of
:data:`MOUNTAINS`, issue 16's five angle sets over mountains) with
``stereo synth`` into a folder the user names, one pair folder per scene,
and keeps them between runs: a scene is rendered again only when its spec
(recorded in its ``truth/scene.json``) changed. The scenes are drawn over
terrain, parallax range off the best plane, off-nadir angle, roll
difference, scale ratio, base-to-height ratio, sample depth, GCP click noise
and size; each row of the table names a scene's draw, from which
:func:`scene_spec` makes its ``SynthSpec``:

* the relief is the parallax range asked times the GSD over the
  base-to-height ratio (``--relief``);
* the focal length is the renderer's default, or longer when that relief
  would exceed :data:`RELIEF_OF_HEIGHT` of the flying height (``--focal``:
  the cameras fly higher, as a satellite does, so that the terrain stays
  far below them);
* the overlap is the first of :data:`OVERLAPS` that the angles reach (a
  small base with a scale ratio far from 1 covers all of the finer image).

Every scene is then run through ``stereo batch`` (its own processes,
``--workers``) and scored by ``stereo eval`` (the batch's ``eval`` record),
and through :func:`opencv_baseline`: SIFT, USAC F (MAGSAC), OpenCV's
uncalibrated rectification and semi-global matching on the rectified pair,
the disparities mapped back to the original images, then the project's own
orientation from F and the GCPs, triangulation and gridding, scored by
``stereo eval`` as well. One row a scene (its draw in short, and for each
pipeline the failure, or completeness, NMAD in metres and in parallax pixels
(NMAD x base-to-height / GSD, so that scenes of different scales compare)
and seconds per megapixel of the left image), then a summary; the table goes
to this script's section of ``BENCHMARKS.md``. Beside our NMAD, the matching's
share of it (:func:`matching_nmad`): the run's own matches triangulated
through the true cameras and gridded as the run grids them, so that the rest
is what the orientation from the noisy GCP clicks costs.

Run: ``python scripts/bench_corpus.py --corpus DIR [--workers N] [--slice] [--no-baseline] [--no-write] [--md PATH]``
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereo.batch import run_batch
from stereo.config import load_config
from stereo.dem import make_dem
from stereo.errors import ConfigError, StereoError, first_line
from stereo.eval import score_dem
from stereo.geometry import project
from stereo.geometry.projection import inside_image
from stereo.io.geotiff import read_geotiff, write_geotiff
from stereo.io.pairfolder import read_pair
from stereo.memory import keep_freed_memory
from stereo.recon.orientation import GroundObservations, orient
from stereo.recon.points import world_points
from stereo.synth import SynthSpec, synthesize
from stereo.synth.cameras import FOCAL_PER_PIXEL, flying_height
from stereo.synth.scene import frame_and_rig

sys.path.insert(0, str(Path(__file__).resolve().parent))
import benchmarks_md  # the bench scripts' shared writer, beside this file

# The relief of a scene stays below this fraction of the flying height (the
# focal length grows to keep it there); a tenth of a metre of GSD at most.
RELIEF_OF_HEIGHT = 0.15
OVERLAPS = (0.7, 0.8, 0.9, 1.0, 0.6, 0.5)


@dataclass(frozen=True)
class Draw:
    """One scene of the corpus: what it is drawn over (see the module docstring)."""

    terrain: str
    seed: int
    size: int
    parallax_px: float  # the parallax range asked for, off the best plane
    off_nadir: float
    roll_diff: float
    scale: float
    base_height: float
    bits: int
    gcp_noise: float
    gsd: float

    @property
    def name(self) -> str:
        return f"{self.terrain[0]}{self.seed:03d}"

    def short(self) -> str:
        """The draw in a few words, for the table."""
        return (f"{self.terrain} {self.size}px {self.parallax_px:g}px-par on{self.off_nadir:g} rd{self.roll_diff:g} "
                f"s{self.scale:g} bh{self.base_height:g} {self.bits}b n{self.gcp_noise:g}")


D = Draw
# terrain, seed, size, parallax range px, off-nadir, roll difference, scale, B/H, bits, GCP noise px, GSD m.
# h111 asked 120 px at B/H 0.1 and m205 300 px at 0.5 m GSD: reliefs (600 m, 214 m) that leave no ground both
# views see at these angles, which stereo synth refuses; they ask 60 px and 1 m GSD instead.
CORPUS = (
    D("hills", 101, 512, 10, 15, 0, 1.0, 0.3, 8, 0.3, 1.0),
    D("hills", 102, 640, 30, 30, 45, 1.2, 0.5, 16, 0.5, 0.5),
    D("hills", 103, 768, 60, 20, 90, 0.8, 0.15, 8, 0.2, 0.5),
    D("hills", 104, 512, 100, 35, 135, 1.5, 0.6, 8, 1.0, 1.0),
    D("hills", 105, 640, 150, 25, 180, 0.7, 0.3, 16, 0.3, 0.4),
    D("hills", 106, 768, 200, 35, -60, 1.3, 0.4, 8, 0.1, 0.5),
    D("hills", 107, 768, 300, 30, 20, 1.0, 0.5, 8, 0.3, 0.5),
    D("hills", 108, 512, 400, 45, -150, 1.1, 0.8, 16, 0.5, 1.0),
    D("hills", 109, 640, 20, 10, 10, 0.9, 0.08, 8, 0.7, 0.5),
    D("hills", 110, 768, 80, 30, 170, 1.6, 0.2, 8, 0.3, 0.3),
    D("hills", 111, 768, 60, 20, -30, 0.6, 0.1, 16, 0.2, 0.5),
    D("mountain", 201, 512, 40, 25, 30, 1.2, 0.4, 8, 0.3, 1.0),
    D("mountain", 202, 640, 100, 40, 90, 1.5, 0.5, 16, 0.3, 0.4),
    D("mountain", 203, 768, 150, 40, 0, 1.0, 0.5, 8, 0.3, 0.4),
    D("mountain", 204, 512, 200, 25, 90, 1.0, 0.6, 8, 0.5, 1.0),
    D("mountain", 205, 640, 300, 30, -120, 0.8, 0.7, 8, 1.0, 1.0),
    D("mountain", 206, 768, 400, 35, 180, 1.2, 0.8, 16, 0.3, 0.5),
    D("mountain", 207, 768, 250, 45, 60, 1.4, 0.3, 8, 0.1, 0.3),
    D("mountain", 208, 512, 60, 15, -45, 0.7, 0.12, 16, 0.3, 1.0),
    D("mountain", 209, 640, 120, 20, 150, 1.0, 0.2, 8, 0.6, 0.5),
    D("mountain", 210, 768, 350, 30, -90, 0.6, 0.6, 8, 0.2, 0.4),
    D("mountain", 211, 768, 80, 10, 0, 1.1, 0.1, 8, 0.4, 0.5),
    D("urban", 301, 512, 15, 30, 40, 1.2, 0.5, 8, 0.3, 1.0),
    D("urban", 302, 640, 30, 20, 0, 1.0, 0.3, 16, 0.2, 0.5),
    D("urban", 303, 768, 50, 35, 90, 0.8, 0.4, 8, 0.5, 0.5),
    D("urban", 304, 512, 80, 40, 180, 1.3, 0.6, 8, 1.0, 0.5),
    D("urban", 305, 640, 25, 15, -135, 1.0, 0.1, 8, 0.3, 0.3),
    D("urban", 306, 768, 100, 30, 60, 1.5, 0.5, 16, 0.1, 0.4),
    D("urban", 307, 512, 40, 25, -90, 0.7, 0.2, 8, 0.3, 0.5),
    D("urban", 308, 640, 60, 45, 120, 1.1, 0.8, 8, 0.7, 1.0),
    D("urban", 309, 768, 12, 10, -20, 0.9, 0.08, 16, 0.3, 0.5),
    D("urban", 310, 768, 70, 30, 30, 1.2, 0.3, 8, 0.3, 0.5),
)
# The CI slice: one scene of each terrain, small, within what the matcher
# handles today (the corpus holds the harder draws).
SLICE = (
    D("hills", 901, 256, 40, 30, 90, 1.3, 0.5, 8, 0.3, 1.0),
    D("mountain", 902, 320, 60, 35, 40, 1.2, 0.5, 16, 0.5, 1.0),
    D("urban", 903, 384, 20, 25, -45, 1.1, 0.3, 8, 0.3, 0.5),
)
# Issue 16's five angle sets (its table of an independent renderer's scenes:
# off-nadir, roll difference, scale ratio, bits) over mountains at 0.4 m GSD
# with a parallax range of 150 px asked, 1024 px: seeds of their own.
MOUNTAINS = (
    D("mountain", 951, 1024, 150, 40, 90, 1.5, 0.5, 16, 0.3, 0.4),
    D("mountain", 952, 1024, 150, 40, 90, 1.5, 0.5, 8, 0.3, 0.4),
    D("mountain", 953, 1024, 150, 40, 0, 1.0, 0.5, 8, 0.3, 0.4),
    D("mountain", 954, 1024, 150, 25, 90, 1.5, 0.5, 8, 0.3, 0.4),
    D("mountain", 955, 1024, 150, 25, 90, 1.0, 0.5, 8, 0.3, 0.4),
)


def scene_spec(draw: Draw) -> SynthSpec:
    """The ``SynthSpec`` of ``draw`` (relief, focal length and overlap as the module docstring says)."""
    relief = draw.parallax_px * draw.gsd / draw.base_height
    focal = FOCAL_PER_PIXEL
    per_focal = flying_height(draw.size, draw.gsd, draw.off_nadir, 1.0)
    if relief > RELIEF_OF_HEIGHT * focal * per_focal:
        focal = round(relief / (RELIEF_OF_HEIGHT * per_focal), 2)
    base = dict(terrain=draw.terrain, seed=draw.seed, size=draw.size, off_nadir=float(draw.off_nadir),
                roll_diff=float(draw.roll_diff), scale=float(draw.scale), bits=draw.bits, gsd=float(draw.gsd),
                base_height=float(draw.base_height), relief=round(relief, 1), gcp_noise=float(draw.gcp_noise),
                focal=float(focal))
    for overlap in OVERLAPS:
        spec = SynthSpec(**base, overlap=overlap)
        try:
            frame_and_rig(spec)
        except ConfigError:
            continue
        return spec
    raise ConfigError(f"{draw.name}: no overlap of {OVERLAPS} can be reached with these angles")


def _render(item: tuple[str, SynthSpec]) -> tuple[str, float, str | None]:
    folder, spec = item
    started = time.perf_counter()
    try:
        synthesize(folder, spec, force=True, command=spec.command(folder))
    except StereoError as exc:
        return folder, time.perf_counter() - started, f"render: {first_line(exc)}"
    return folder, time.perf_counter() - started, None


# Scenes that ``stereo synth`` could not render, by name: their rows say why.
RENDER_FAILED: dict[str, str] = {}


def make_corpus(folder, draws=CORPUS, workers: int = 1) -> dict[str, Path]:
    """Render the scenes of ``draws`` into ``folder`` (one pair folder per
    scene, named after it), keeping those whose recorded spec is the one
    asked; returns ``{name: pair folder}`` (a scene that cannot be rendered
    is left out and its reason kept in :data:`RENDER_FAILED`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    todo = []
    pairs = {}
    for draw in draws:
        spec = scene_spec(draw)
        pair = folder / draw.name
        pairs[draw.name] = pair
        if not spec.rendered_in(pair):
            todo.append((str(pair), spec))
    if todo:
        print(f"rendering {len(todo)} of {len(draws)} scenes into {folder}")
        with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
            for path, seconds, error in pool.map(_render, todo):
                print(f"  {Path(path).name}: {seconds:.1f} s" + (f", {error}" if error else ""))
                if error:
                    RENDER_FAILED[Path(path).name] = error
    return {name: pair for name, pair in pairs.items() if name not in RENDER_FAILED}


def parallax_range(pair_folder) -> float:
    """Range (px) of the true parallax off the best plane: the right image
    positions of the truth DEM's cells inside both images minus the
    homography fitted to them (least squares), along the residuals' main
    direction, from the 0.5th to the 99.5th percentile."""
    pair = read_pair(pair_folder)
    dem, grid = read_geotiff(pair.truth_dem)
    rows, cols = np.nonzero(np.isfinite(dem))
    x, y = grid.colrow_to_xy(cols, rows)
    X = np.column_stack([x, y, dem[rows, cols]])
    ul, ur = project(pair.truth_cameras["left"], X), project(pair.truth_cameras["right"], X)
    both = (inside_image(ul, (pair.left.width, pair.left.height))
            & inside_image(ur, (pair.right.width, pair.right.height)))
    step = max(1, int(both.sum()) // 40_000)
    ul, ur = ul[both][::step], ur[both][::step]
    H, _ = cv2.findHomography(ul, ur, 0)
    mapped = cv2.perspectiveTransform(ul[None].astype(np.float64), H)[0]
    r = ur - mapped
    direction = np.linalg.svd(r - r.mean(axis=0), full_matrices=False)[2][0]
    signed = r @ direction
    lo, hi = np.percentile(signed, [0.5, 99.5])
    return float(hi - lo)


# --- the OpenCV baseline ------------------------------------------------------------------------------------------

SIFT_RATIO = 0.8  # Lowe's ratio test
F_THRESHOLD_PX = 1.0  # MAGSAC's inlier threshold
DISPARITY_MARGIN = 0.15  # of the SIFT disparities' range, on each side, and at least MIN_MARGIN_PX
MIN_MARGIN_PX = 16
SGBM_BLOCK = 5
# The rectified canvas is scaled down to at most this many times the left
# image's pixels (a rectification that stretches an image costs memory).
MAX_CANVAS_RATIO = 3.0


def _eight_bit(image: np.ndarray) -> np.ndarray:
    """An image as 8 bits: 16-bit samples stretched between their 0.5th and
    99.5th percentiles (of the pixels that see terrain)."""
    if image.dtype == np.uint8:
        return image
    valid = image[image > 0]
    lo, hi = np.percentile(valid, [0.5, 99.5]) if valid.size else (0.0, 1.0)
    return np.clip((image.astype(np.float64) - lo) * 255.0 / max(hi - lo, 1.0), 1, 255).astype(np.uint8) * \
        (image > 0)


def _canvas(H1: np.ndarray, H2: np.ndarray, shapes) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """The rectifying homographies moved (and scaled if needed) so that both
    rectified images fit one canvas, rows kept in correspondence."""
    boxes = []
    for H, (h, w) in zip((H1, H2), shapes, strict=True):
        corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64)
        boxes.append(cv2.perspectiveTransform(corners[None], H)[0])
    pts = np.concatenate(boxes)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    width, height = hi - lo + 1
    area = shapes[0][0] * shapes[0][1]
    s = min(1.0, math.sqrt(MAX_CANVAS_RATIO * area / (width * height)))
    T = np.array([[s, 0, -s * lo[0]], [0, s, -s * lo[1]], [0, 0, 1.0]])
    return T @ H1, T @ H2, (math.ceil(s * width), math.ceil(s * height))


def opencv_matches(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Dense matches of the OpenCV pipeline: ``(F, uv_left, uv_right, counts)``
    with ``u_right^T F u_left = 0``, the matches (M, 2) in the original images."""
    a, b = _eight_bit(left), _eight_bit(right)
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(a, (a > 0).astype(np.uint8))
    kb, db = sift.detectAndCompute(b, (b > 0).astype(np.uint8))
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        raise StereoError("SIFT: fewer than 8 keypoints in an image")
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < SIFT_RATIO * m[1].distance]
    if len(good) < 8:
        raise StereoError(f"SIFT: {len(good)} matches pass the ratio test")
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    F, mask = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, F_THRESHOLD_PX, 0.999, 10000)
    if F is None or F.shape != (3, 3):
        raise StereoError(f"USAC F: no fundamental matrix from {len(good)} SIFT matches")
    inl = mask.ravel().astype(bool)
    pa, pb = pa[inl], pb[inl]
    ok, H1, H2 = cv2.stereoRectifyUncalibrated(pa, pb, F, (a.shape[1], a.shape[0]))
    if not ok:
        raise StereoError("stereoRectifyUncalibrated failed")
    H1, H2, size = _canvas(H1, H2, (a.shape, b.shape))
    ra = cv2.warpPerspective(a, H1, size)
    rb = cv2.warpPerspective(b, H2, size)
    seen = cv2.warpPerspective((a > 0).astype(np.uint8), H1, size, flags=cv2.INTER_NEAREST) > 0
    qa = cv2.perspectiveTransform(pa[None], H1)[0]
    qb = cv2.perspectiveTransform(pb[None], H2)[0]
    d = qa[:, 0] - qb[:, 0]
    lo, hi = np.percentile(d, [1, 99])
    margin = max(MIN_MARGIN_PX, DISPARITY_MARGIN * (hi - lo))
    d_min = math.floor(lo - margin)
    n_disp = math.ceil((hi - lo + 2 * margin) / 16.0) * 16
    sgbm = cv2.StereoSGBM_create(minDisparity=d_min, numDisparities=n_disp, blockSize=SGBM_BLOCK,
                                 P1=8 * SGBM_BLOCK**2, P2=32 * SGBM_BLOCK**2, disp12MaxDiff=1, uniquenessRatio=10,
                                 speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    disp = sgbm.compute(ra, rb).astype(np.float32) / 16.0  # OpenCV's disparities are in 1/16 px
    valid = (disp >= d_min) & seen & (ra > 0)
    rows, cols = np.nonzero(valid)
    xa = np.column_stack([cols, rows]).astype(np.float64)
    xb = np.column_stack([cols - disp[rows, cols], rows]).astype(np.float64)
    ua = cv2.perspectiveTransform(xa[None], np.linalg.inv(H1))[0]
    ub = cv2.perspectiveTransform(xb[None], np.linalg.inv(H2))[0]
    inside = np.all((ua >= 0) & (ua <= [a.shape[1] - 1, a.shape[0] - 1]), axis=1) & \
        np.all((ub >= 0) & (ub <= [b.shape[1] - 1, b.shape[0] - 1]), axis=1)
    counts = {"sift_matches": len(good), "f_inliers": int(inl.sum()), "disparity_range": [d_min, d_min + n_disp],
              "dense": int(inside.sum())}
    return F, ua[inside], ub[inside], counts


def opencv_baseline(pair_folder, out) -> dict:
    """The OpenCV pipeline on one pair, into ``out`` (its ``dem.tif``):
    ``{"status", "reason", "wall_s", "eval", "counts"}``."""
    started = time.perf_counter()
    out = Path(out)
    record = {"status": "failed", "reason": None, "wall_s": None, "eval": None, "counts": None}
    try:
        pair = read_pair(pair_folder, views=("left", "right"))
        F, ua, ub, counts = opencv_matches(pair.left.data, pair.right.data)
        record["counts"] = counts
        g = pair.gcps
        used = np.isin(g.image, ("left", "right"))
        obs = GroundObservations(g.ids[used], g.world_xyz[used], (g.image[used] == "right").astype(int), g.uv[used])
        config = load_config(None)
        orientation = orient(F, ua, ub, obs, config.gcp)
        pts = world_points(orientation.A1, orientation.A2, ua, ub, obs.xyz)
        product = make_dem(pts.xyz[pts.keep], pair.dem_resolution, config.dem, epsg=pair.crs_epsg)
        out.mkdir(parents=True, exist_ok=True)
        write_geotiff(out / "dem.tif", product.dem, product.grid)
        record["wall_s"] = time.perf_counter() - started
        scores = score_dem(pair_folder, out)
        record.update(status="ok", eval={k: scores[k] for k in ("completeness_pct", "nmad_m")})
    except (StereoError, cv2.error, np.linalg.LinAlgError, ValueError) as exc:
        record["reason"] = f"{type(exc).__name__}: {first_line(exc)}"
    if record["wall_s"] is None:
        record["wall_s"] = time.perf_counter() - started
    return record


def _baseline(item: tuple[str, str]) -> dict:
    return opencv_baseline(*item)


def matching_nmad(pair_folder, out, config: str | None = None) -> float | None:
    """The height NMAD (m) of the run in ``out``'s matches (its
    ``matches.csv``) triangulated through the pair's true cameras and
    gridded with the run's DEM settings (``config`` over the defaults), as
    ``stereo eval`` scores it; None where the run wrote no matches, the pair
    has no true cameras or the matches give no DEM to score (the table then
    reads "-"). What the run's NMAD would be with a perfect orientation: the
    difference is the GCP clicks' noise carried through ``H``."""
    matches = Path(out) / "matches.csv"
    pair = read_pair(pair_folder, views=("left", "right"))
    if not matches.exists() or pair.truth_cameras is None:
        return None
    uv = np.loadtxt(matches, delimiter=",", skiprows=1, usecols=(0, 1, 2, 3), ndmin=2)
    P1, P2 = (np.asarray(pair.truth_cameras[v], float) for v in ("left", "right"))
    try:
        pts = world_points(P1, P2, uv[:, :2], uv[:, 2:], pair.gcps.world_xyz)
        product = make_dem(pts.xyz[pts.keep], pair.dem_resolution, load_config(config).dem, epsg=pair.crs_epsg)
        with tempfile.TemporaryDirectory() as scratch:
            write_geotiff(Path(scratch) / "dem.tif", product.dem, product.grid)
            return score_dem(pair_folder, scratch)["nmad_m"]
    except StereoError:
        return None


def _matching_nmad(item: tuple[str, str, str | None]) -> float | None:
    return matching_nmad(*item)


# --- the table ----------------------------------------------------------------------------------------------------


@dataclass
class Row:
    """One scene's figures through both pipelines."""

    name: str
    draw: Draw
    parallax_px: float
    ours: dict
    opencv: dict
    px_per_m: float  # base-to-height / GSD: parallax pixels per metre of height
    mpx: float

    def figures(self, which: str) -> dict | None:
        """``{completeness, nmad_m, nmad_px, s_per_mpx}`` of pipeline ``which``, or None if it failed."""
        rec = self.ours if which == "ours" else self.opencv
        ev = rec.get("eval") or {}
        if rec.get("status") not in ("ok", "skipped") or ev.get("nmad_m") is None:
            return None
        seconds = rec.get("run_s") if which == "ours" else rec.get("wall_s")
        matching = rec.get("matching_nmad_m")
        return {"completeness": ev["completeness_pct"], "nmad_m": ev["nmad_m"],
                "nmad_px": ev["nmad_m"] * self.px_per_m, "s_per_mpx": seconds / self.mpx,
                "matching_px": None if matching is None else matching * self.px_per_m}


def _verdict(out: Path) -> str | None:
    try:
        report = json.loads((out / "report.json").read_text())
    except (OSError, ValueError):
        return None
    quality = report.get("quality")
    return quality.get("verdict") if isinstance(quality, dict) else None


def run_corpus(pairs: dict[str, Path], draws, work, workers: int = 1, baseline: bool = True,
               config: str | None = None) -> list[Row]:
    """Run every pair through ``stereo batch`` (with the ``config`` file over
    the defaults, if given) and the OpenCV baseline (both afresh, in
    ``work``; not the baseline unless ``baseline``) and gather one
    :class:`Row` per scene."""
    work = Path(work)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    runs = work / "pairs"
    runs.mkdir()
    for name, pair in pairs.items():  # batch takes a folder of pairs: links to the cached scenes
        (runs / name).symlink_to(pair.resolve(), target_is_directory=True)
    started = time.perf_counter()
    result = run_batch([runs], work / "ours", config, workers=workers, report_html=False)
    print(f"stereo batch: {result.wall_s:.0f} s, {result.tallies}")
    records = {r["name"]: r for r in result.records}
    with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
        shares = dict(zip(pairs, pool.map(_matching_nmad, [(str(p), str(work / "ours" / n), config)
                                                           for n, p in pairs.items()]), strict=True))
    started = time.perf_counter()
    if not baseline:
        baselines = {n: {"status": "not run", "reason": "not run (--no-baseline)", "wall_s": None} for n in pairs}
    else:
        with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
            baselines = dict(zip(pairs, pool.map(_baseline, [(str(p), str(work / "opencv" / n))
                                                              for n, p in pairs.items()]), strict=True))
        print(f"OpenCV baseline: {time.perf_counter() - started:.0f} s")
    rows = []
    for draw in draws:
        if draw.name not in pairs:
            failed = {"status": "failed", "reason": RENDER_FAILED.get(draw.name, "not rendered"), "wall_s": None}
            rows.append(Row(draw.name, draw, math.nan, failed, failed, math.nan, draw.size**2 / 1e6))
            continue
        pair = pairs[draw.name]
        scene = json.loads((pair / "truth" / "scene.json").read_text())
        ours = dict(records[draw.name])
        ours["run_s"] = (ours.get("timings_s") or {}).get("total", ours.get("wall_s"))
        ours["verdict"] = _verdict(work / "ours" / draw.name)
        ours["matching_nmad_m"] = shares[draw.name]
        px_per_m = scene["measured"]["base_to_height"]["right"] / scene["gsd_m"]
        rows.append(Row(draw.name, draw, parallax_range(pair), ours, baselines[draw.name], px_per_m,
                        draw.size**2 / 1e6))
    return rows


def _fmt(figures: dict | None, record: dict, matching: bool = False) -> list[str]:
    if figures is None:
        return ["FAILED: " + (record.get("reason") or record.get("eval_note") or "?")[:90]] + [""] * (3 + matching)
    share = [] if not matching else ["-" if figures["matching_px"] is None else f"{figures['matching_px']:.3f}"]
    return [f"{figures['completeness']:.1f}", f"{figures['nmad_m']:.3f}", f"{figures['nmad_px']:.3f}", *share,
            f"{figures['s_per_mpx']:.1f}"]


def table_rows(rows: list[Row]) -> list[list[str]]:
    """One table row per scene: the draw, the true parallax range, then each pipeline's figures (ours with the
    matching's share of its NMAD)."""
    return [[r.name, r.draw.short(), f"{r.parallax_px:.0f}", r.ours.get("verdict") or "-",
             *_fmt(r.figures("ours"), r.ours, matching=True), *_fmt(r.figures("opencv"), r.opencv)] for r in rows]


HEADER = ["scene", "draw", "parallax range px", "verdict", "ours complete %", "ours NMAD m", "ours NMAD px",
          "ours NMAD px, true cameras", "ours s/Mpx", "OpenCV complete %", "OpenCV NMAD m", "OpenCV NMAD px",
          "OpenCV s/Mpx"]


def summary(rows: list[Row]) -> dict:
    """Failures, verdicts, median and worst NMAD (parallax px) and
    completeness, median time per megapixel, per pipeline; and the scenes
    where ours beats the baseline in both NMAD and completeness."""
    out: dict = {"scenes": len(rows)}
    for which in ("ours", "opencv"):
        figs = [r.figures(which) for r in rows]
        done = [f for f in figs if f is not None]
        s = {"failures": sum(f is None for f in figs)}
        if done:
            px = [f["nmad_px"] for f in done]
            comp = [f["completeness"] for f in done]
            share = [f["matching_px"] for f in done if f.get("matching_px") is not None]
            s.update(nmad_px_median=statistics.median(px), nmad_px_worst=max(px),
                     matching_px_median=statistics.median(share) if share else None,
                     completeness_median=statistics.median(comp), completeness_worst=min(comp),
                     s_per_mpx_median=statistics.median(f["s_per_mpx"] for f in done))
        out[which] = s
    verdicts: dict = {}
    for r in rows:
        verdicts[r.ours.get("verdict") or "none"] = verdicts.get(r.ours.get("verdict") or "none", 0) + 1
    out["verdicts"] = verdicts
    better = None  # not counted without the baseline (--no-baseline)
    for r in rows:
        if r.opencv.get("status") == "not run":
            continue
        a, b = r.figures("ours"), r.figures("opencv")
        better = better or 0
        if a is not None and (b is None or (a["nmad_m"] < b["nmad_m"] and a["completeness"] > b["completeness"])):
            better += 1
    out["ours_better_in_both"] = better
    return out


def summary_rows(s: dict) -> list[list[str]]:
    def cell(which: str, key: str, fmt: str) -> str:
        value = s[which].get(key)
        return "-" if value is None else format(value, fmt)

    keys = (("failures", "failures", "d"), ("median NMAD, parallax px", "nmad_px_median", ".3f"),
            ("worst NMAD, parallax px", "nmad_px_worst", ".3f"),
            ("median NMAD with the true cameras (the matching's share), parallax px", "matching_px_median", ".3f"),
            ("median completeness %", "completeness_median", ".1f"),
            ("worst completeness %", "completeness_worst", ".1f"),
            ("median s per Mpx (left image)", "s_per_mpx_median", ".1f"))
    rows = [[label, cell("ours", key, fmt), cell("opencv", key, fmt)] for label, key, fmt in keys]
    rows.append(["verdicts", ", ".join(f"{k} {v}" for k, v in sorted(s["verdicts"].items())), "-"])
    better = s["ours_better_in_both"]
    rows.append(["better than OpenCV in NMAD and completeness", "-" if better is None else f"{better} of {s['scenes']}",
                 "-"])
    return rows


def print_table(header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(str(row[j])) for row in (header, *rows)) for j in range(len(header))]
    for row in (header, ["-" * w for w in widths], *rows):
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())


def main() -> None:
    keep_freed_memory()  # as the command line does (stereo.memory)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpus", required=True, help="folder of the rendered scenes (kept between runs)")
    parser.add_argument("--workers", type=int, default=2, help="processes for rendering and running (default 2)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--slice", action="store_true", help="only the small CI slice")
    which.add_argument("--mountains", action="store_true", help="only issue 16's five mountain scenes (1024 px)")
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the OpenCV baseline (its columns read 'not run')")
    parser.add_argument("--config",
                        help="a config file over the defaults for our runs (to try a default on the corpus)")
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    start = time.perf_counter()
    draws = SLICE if args.slice else MOUNTAINS if args.mountains else CORPUS
    corpus = Path(args.corpus)
    pairs = make_corpus(corpus, draws, args.workers)
    rendered = time.perf_counter() - start
    rows = run_corpus(pairs, draws, corpus / "_runs", args.workers, baseline=not args.no_baseline, config=args.config)
    print_table(HEADER, table_rows(rows))
    s = summary(rows)
    print()
    print_table(["summary", "ours", "OpenCV"], summary_rows(s))
    wall = time.perf_counter() - start
    print(f"corpus: {len(rows)} scenes, {rendered:.0f} s to render (or check) them, {wall:.0f} s in all")
    chosen = "SLICE" if args.slice else "MOUNTAINS" if args.mountains else "CORPUS"
    body = (f"Scenes of `stereo synth` (the draws of `{chosen}` in the script: terrain, size, parallax range asked, "
            "off-nadir,\nroll difference, scale ratio, base-to-height, bits, GCP noise), each through `stereo batch` "
            "(ours) and the\nscript's OpenCV pipeline (SIFT, USAC F, `stereoRectifyUncalibrated`, SGBM, then the "
            "project's orientation\nand gridding); NMAD px = NMAD x base-to-height / GSD; s/Mpx per megapixel of the "
            f"left image; {args.workers} workers.\n\n"
            + benchmarks_md.table(HEADER, table_rows(rows)) + "\n\nSummary:\n\n"
            + benchmarks_md.table(["", "ours", "OpenCV"], summary_rows(s)))
    name = "bench_corpus.py" + (" --slice" if args.slice else " --mountains" if args.mountains else "")
    if args.config:
        name += f" --config {Path(args.config).name}"
    benchmarks_md.write_section(name, body, args, wall)


if __name__ == "__main__":
    main()
