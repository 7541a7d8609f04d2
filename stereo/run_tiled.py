"""The main job for a pair matched by tiles: the stages of :mod:`stereo.run`
on images read by window, in memory bounded by the tile, not the image (issue 18).

Owns the order of the tiled run: match by tiles (:func:`stereo.match.tiled.match_files`,
the tiles' matches in files under a cache folder beside the output, removed
at the end); orient from a regular sample of the matches and every match near
a GCP; check the run (:func:`stereo.quality.assess_run` on the sample and its
points) before anything is written; then tile by tile (on the workers that
matched them, :func:`tile_points`): move the matches onto the final epipolar
lines, triangulate and filter them, and append them, in the tiles' order, to
matches.csv, points.ply, points.laz and an on-disk point store
(:class:`stereo.io.pointstore.PointStore`); finally the DEM grid tile by grid
tile from the store (:func:`stereo.dem.tiled.make_dem_tiled`, on the workers
too), and the reports from the coarse level the geometry was found on. The output folder
is the contract's, written atomically as :mod:`stereo.run` writes it.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import tifffile

from stereo.config import Config
from stereo.dem.tiled import make_dem_tiled
from stereo.errors import InputError
from stereo.geometry import cameras_from_fundamental
from stereo.io.atomic import atomic_output_dir, write_text
from stereo.io.crs import check_extent, crs_wkt, reproject_xy
from stereo.io.images import IMAGE_TILE, TIFF_SUFFIXES, ImageSource
from stereo.io.las import LasWriter, intensity_from_grey
from stereo.io.matches import MatchesWriter, format_rows
from stereo.io.pairfolder import Pair
from stereo.io.ply import PlyWriter
from stereo.io.pointstore import PointStore
from stereo.match.tiled import TiledMatch, final_matches, match_files
from stereo.quality import assess_run
from stereo.recon.points import isolation_threshold, neighbour_spacing, world_points
from stereo.tasks import run_tasks
from stereo.timing import stage_seconds

# DEM tiles of this many cells a side: the point store's blocks, and the
# windows the DEM is made in (stereo.dem.tiled).
DEM_TILE_CELLS = 1024


def run_tiled(pair: Pair, config: Config, out: Path, *, force: bool, protect: tuple, options, plan, executor,
              write_report_html: bool, keep_failed: bool, say, clock):
    """:func:`stereo.run.run_pair`'s stages for a two-view ``pair`` read by
    window (its images :class:`~stereo.io.images.ImageFile`), with the tiles
    of ``plan`` (:class:`~stereo.budget.TilingPlan`) matched on ``executor``
    (None: in this process). Returns a :class:`~stereo.run.RunResult`
    whose ``match`` and ``points`` are the sample's and whose ``dem`` is the
    decimated preview of the DEM written."""
    from stereo import run as whole

    lap, timings = clock.lap, clock.timings
    if pair.third is not None:
        raise InputError(f"{pair.folder}: three views are matched whole, and these images need tiles under the "
                         f"memory ceiling of {plan.ceiling / 1e9:.3g} GB; run with --views left right, or raise "
                         "--max-memory")
    views = pair.views
    gcps = whole.ground_observations(pair, views)
    names = (str(pair.left.path), str(pair.right.path))
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.tiles-", dir=out.parent) as cache:
        cache = Path(cache)
        paths = tuple(windowed(image.path, cache) for image in (pair.left, pair.right))
        tm = match_files(paths, *(pair.tiepoints or (None, None)), config, plan.tile_px, cache, executor,
                         (gcps.uv[gcps.view == 0], gcps.uv[gcps.view == 1]), names)
        sample = tm.sample
        for note in sample.warnings:
            say(f"warning: {note}")
        timings.update({f"match.{k}": v for k, v in tm.timings.items()})
        lap("match")

        matches = whole.ViewMatches(views, {"left_right": sample}, cameras_from_fundamental(tm.Q),
                                    (sample.uv1, sample.uv2), sample.score, np.ones(len(sample.score), bool),
                                    dict(sample.counts), list(sample.warnings), dict(tm.timings),
                                    precision=(None, sample.precision))
        near = tm.near_gcps
        orientation, used_uv = whole.orient_views(matches, gcps, config, {"left_right": (near.uv1, near.uv2)})
        if orientation.blunder_ids:
            say(f"warning: ground control points {', '.join(map(str, orientation.blunder_ids))} look like blunders"
                + (" and were dropped" if orientation.dropped_ids else " (gcp.reject_blunders: true drops them)"))
        lap("orientation")

        sample_points = whole.triangulate_views(orientation, matches, gcps, pair)
        quality = assess_run(matches.pairs, views, gcps, orientation, sample_points, seed=config.geometry.seed)
        whole._say_quality(quality, pair, keep_failed, say)
        xyz_sample = sample_points.xyz[sample_points.keep]
        resolution, where, key, gsd = whole.dem_resolution(xyz_sample, orientation, pair, config,
                                                            "--resolution" if options.resolution else None)
        pair.check_dem_extent(xyz_sample)
        epsg = options.epsg if options.epsg is not None else pair.crs_epsg
        if epsg != pair.crs_epsg:
            xyz_sample = reproject_xy(xyz_sample, pair.crs_epsg, epsg)
            check_extent((*xyz_sample[:, :2].min(axis=0), *xyz_sample[:, :2].max(axis=0)), epsg, "--crs",
                         "the DEM's points")
        whole._check_grid_size(xyz_sample, resolution, where, key, gsd, tiled=True)
        orientation_sigma = whole.orientation_height_m(orientation, sample_points)

        with atomic_output_dir(out, force, kind=whole.RUN_OUTPUT, protect=protect) as tmp:
            store, counts = _points_by_tile(tm, orientation, gcps, pair, paths[0], epsg, tmp, cache, resolution,
                                            executor)
            lap("triangulation")
            try:
                dem = make_dem_tiled(store, resolution, config.dem, orientation_sigma=orientation_sigma, epsg=epsg,
                                     out_dir=tmp, nodata=options.nodata, tile_cells=DEM_TILE_CELLS,
                                     executor=executor,
                                     footprint=whole.view_footprint(orientation, matches.views, pair, epsg))
            finally:
                store.close()
            lap("dem")

            gcp_table = whole._gcp_table(gcps, views, orientation, used_uv)
            residuals = whole._residuals(matches, orientation, sample_points)
            counts = {**matches.counts, **counts,
                      **whole.dem_cells(dem.cells_valid, dem.cells_filled, dem.grid.width * dem.grid.height,
                                        dem.cells_fill_points)}
            report = whole.run_report(pair, views, config, dem.grid, options, counts, residuals, dem.error_summary,
                                      gcp_table, quality, matches.warnings, timings)
            report["tiling"] = {"tile_px": plan.tile_px, "workers": plan.workers,
                                "memory_ceiling_gb": round(plan.ceiling / 1e9, 3),
                                "memory_estimate_gb": round(plan.estimate / 1e9, 3)}
            write_text(tmp / "geometry.json", json.dumps(whole._geometry(matches, orientation, gcp_table, residuals),
                                                         indent=1))
            lap("write")
            if write_report_html:
                _write_report(tmp, pair, tm, dem.preview, report)
                lap("report")
            timings["total"] = round(sum(stage_seconds(timings)), 4)
            write_text(tmp / "report.json", json.dumps(report, indent=1))
    return whole.RunResult(pair, config, sample, orientation, sample_points, dem.preview, report)


@dataclass(frozen=True)
class PointsTask:
    """One tile's points, picklable: the tile's matches (``matches``, a
    :func:`~stereo.match.tiled.match_tile` file) and ``region``, the final
    ``Q`` and absolute cameras ``A1``, ``A2``, the GCPs' world points (the
    height filter), the first image (``left``, its ``bits``) for the points'
    grey values, the CRS to reproject to (``crs``, from ``working_crs``) and
    the file to write the points to (``out``)."""

    matches: str
    region: tuple[int, int, int, int]
    Q: np.ndarray
    A1: np.ndarray
    A2: np.ndarray
    gcp_xyz: np.ndarray
    left: str
    bits: int
    working_crs: int | None
    crs: int | None
    out: str


_POINT_FIELDS = ("xyz", "score", "sigma", "intensity", "fill", "rows")


# Every ISOLATION_SAMPLE-th point's neighbour spacing goes back to the parent,
# which decides the isolation threshold over the whole image from them.
ISOLATION_SAMPLE = 16


def tile_points(task: PointsTask) -> dict:
    """A tile's matches moved onto ``Q``'s lines, triangulated and filtered
    but for isolation (:func:`~stereo.recon.points.world_points`), written to
    ``task.out`` (``.npz``: the points' :data:`_POINT_FIELDS` and their
    ``spacing``, :func:`~stereo.recon.points.neighbour_spacing`; ``rows``
    the tile's rows of matches.csv as bytes); returns the counts and a
    regular sample of the spacings."""
    kept = final_matches(task.matches, task.Q)
    points = world_points(task.A1, task.A2, kept.uv1, kept.uv2, task.gcp_xyz, kept.precision, isolate=False)
    keep = points.keep
    xyz = points.xyz[keep]
    measured = ~kept.fill[keep]
    spacing = neighbour_spacing(xyz, measured=measured).astype(np.float32)
    if task.crs != task.working_crs and len(xyz):
        xyz = reproject_xy(xyz, task.working_crs, task.crs)
    with ImageSource(task.left) as left:
        grey = _grey_at(left, task.region, kept.uv1[keep])
    rows = format_rows(kept.uv1, kept.uv2, kept.score, "matches.csv")
    np.savez(task.out, xyz=xyz, score=kept.score[keep].astype(np.float32),
             sigma=points.sigma[keep].astype(np.float32), intensity=intensity_from_grey(grey, task.bits),
             spacing=spacing, fill=kept.fill[keep], rows=np.frombuffer(rows, np.uint8))
    return {"triangulated": len(keep), "filtered": points.removed, "spacing": spacing[measured][::ISOLATION_SAMPLE]}


def _points_by_tile(tm: TiledMatch, orientation, gcps, pair: Pair, left: Path, epsg: int | None, folder: Path,
                    cache: Path, resolution: float, executor) -> tuple[PointStore, dict]:
    """Every tile's points (:func:`tile_points`, on ``executor``'s workers
    or here), those isolated over the whole image left out
    (:func:`~stereo.recon.points.isolation_threshold` of the tiles'
    samples), appended in the tiles' order to matches.csv, points.ply and
    points.laz in ``folder`` and to a point store under ``cache`` (returned
    open, with the counts of report.json)."""
    tasks = [PointsTask(path, tile.region, tm.Q, orientation.A1, orientation.A2, gcps.xyz, str(left),
                        pair.left.bits, pair.crs_epsg, epsg, str(cache / f"points_{tile.index:05d}.npz"))
             for tile, path in zip(tm.tiles, tm.files)]
    results = _computed(tasks, executor)
    threshold = isolation_threshold(np.concatenate([r["spacing"] for r in results]))
    store = PointStore(cache / "points", block_m=DEM_TILE_CELLS * resolution)
    counts = {"triangulated": sum(r["triangulated"] for r in results), "points_kept": 0,
              "filtered": {name: sum(r["filtered"][name] for r in results) for name in results[0]["filtered"]}}
    near = gcps.xyz if epsg == pair.crs_epsg else reproject_xy(gcps.xyz, pair.crs_epsg, epsg)
    fields = ("score", "sigma")
    try:
        with (MatchesWriter(folder / "matches.csv", "u_left,v_left,u_right,v_right,score") as table,
              PlyWriter(folder / "points.ply", fields=fields, rgb=True) as ply,
              LasWriter(folder / "points.laz", offsets_from=near, extra_names=fields, crs_wkt=crs_wkt(epsg)) as las):
            for task in tasks:
                with np.load(task.out) as data:
                    table.append_rows(data["rows"].tobytes())
                    ok = data["spacing"] <= threshold
                    counts["filtered"]["isolated"] += int(np.count_nonzero(~ok))
                    counts["points_kept"] += int(np.count_nonzero(ok))
                    if not ok.any():
                        continue
                    xyz, intensity = data["xyz"][ok], data["intensity"][ok]
                    extra = {"score": data["score"][ok], "sigma": data["sigma"][ok]}
                    store.append(xyz, sigma=extra["sigma"], fill=data["fill"][ok])
                    grey8 = (intensity >> 8).astype(np.uint8)
                    ply.append(xyz, rgb=np.column_stack([grey8, grey8, grey8]), **extra)
                    las.append(xyz, intensity, extra)
                Path(task.out).unlink()
    except BaseException:
        store.close()
        raise
    if counts["points_kept"] < 3:
        store.close()
        raise InputError(f"{pair.folder}: no world points survive the filters; check the ground control points")
    return store, counts


def _computed(tasks: list[PointsTask], executor) -> list[dict]:
    """Every task's :func:`tile_points` counts, in the tasks' order, computed
    on ``executor`` (any order; their files wait on disk) or here; a tile
    that fails is an error naming it."""
    def where(i: int) -> str:
        c0, r0, c1, r1 = tasks[i].region
        return (f"triangulation: tile {i + 1} of {len(tasks)} (rows {r0}-{r1 - 1}, columns {c0}-{c1 - 1} of the "
                "first image)")

    results: list = [None] * len(tasks)
    for i, result in run_tasks(tile_points, tasks, executor, where):
        results[i] = result
    return results


def windowed(path: Path, cache: Path) -> Path:
    """``path`` itself when it is a TIFF (read by window), else the image
    decoded once into a tiled TIFF in ``cache`` (PNG and JPEG cannot be read
    by window, and every tile would decode them whole again)."""
    if path.suffix.lower() in TIFF_SUFFIXES:
        return path
    with ImageSource(path) as source:
        samples = source.read_samples(slice(None), slice(None))
    target = cache / f"{path.stem}.tif"
    tifffile.imwrite(target, samples, tile=(IMAGE_TILE, IMAGE_TILE), compression="zlib",
                     photometric="rgb" if samples.ndim == 3 else "minisblack")
    return target


def _grey_at(source: ImageSource, region: tuple[int, int, int, int], uv: np.ndarray) -> np.ndarray:
    """Grey values of the first image at the points ``uv`` (grid points of the tile ``region``)."""
    c0, r0, c1, r1 = region
    window = source.read(slice(r0, r1), slice(c0, c1))
    col = np.clip(np.rint(uv[:, 0]).astype(int) - c0, 0, c1 - c0 - 1)
    row = np.clip(np.rint(uv[:, 1]).astype(int) - r0, 0, r1 - r0 - 1)
    return window[row, col]


def _write_report(folder: Path, pair: Pair, tm: TiledMatch, preview, report: dict) -> None:
    """report.html drawn on the coarse level the geometry was found on: the
    images of that level, the sample's matches and the GCPs scaled to it,
    ``M_I`` and ``Q`` conjugated to it, the DEM's decimated preview."""
    from stereo.match.pyramid import level_scale
    from stereo.report import ReportContent, write_report

    level = tm.coarse[0].level
    S = level_scale(level)
    Sinv = np.linalg.inv(S)
    k = 2.0**-level
    sample = tm.sample
    scaled = replace(sample, uv1=sample.uv1 * k, uv2=sample.uv2 * k, M_I=S @ tm.M_I @ Sinv,
                     Q=Sinv @ tm.Q @ Sinv)
    shown = dict(report, gcps=[dict(row, u=row["u"] * k, v=row["v"] * k) for row in report["gcps"]])
    title = f"stereo run: {pair.folder.name} (large pair: images and matches shown at 1/{2**level} scale)"
    content = ReportContent.from_run(tm.coarse[0].image, tm.coarse[1].image, scaled, preview, shown, title)
    write_report(folder / "report.html", content)
