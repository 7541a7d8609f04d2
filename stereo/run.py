"""The main job: a pair folder in, an absolute elevation model out (002 sections 2 to 4).

Owns the order of the stages (read, match, orient, triangulate and filter,
grid, write) and the output folder of ``../shared/CONTRACT.md``, written
atomically: it appears complete or not at all. Every stage is a library
function of its own package; this module only threads the typed config
through them and records timings and counts. A folder with a third image
runs the three-view form of every stage (002 section 4): match triples
(:mod:`stereo.match.threeway`), three cameras, points from every view that
sees them; the outputs gain the third view's matches and camera.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from stereo import __version__
from stereo.budget import TilingPlan, parse_memory, plan_tiling
from stereo.config import Config, asdict, load_config
from stereo.dem import LAYER_FILES, DemProduct, make_dem, write_layers
from stereo.dem.footprint import ViewFootprint
from stereo.dem.grid import MAX_CELLS, grid_shape
from stereo.dem.layers import INTERPOLATED
from stereo.errors import (
    ConfigError,
    DegenerateError,
    InputError,
    NotEnoughMatchesError,
    OutOfMemoryError,
    QualityError,
    StereoError,
)
from stereo.geometry import cameras_from_fundamental, project
from stereo.io.atomic import (
    OutputKind,
    atomic_output_dir,
    check_free_space,
    check_output_dir,
    check_output_writable,
    write_text,
)
from stereo.io.crs import check_extent, crs_wkt, output_crs, reproject_xy
from stereo.io.images import read_image
from stereo.io.las import intensity_from_grey, write_las
from stereo.io.matches import write_matches
from stereo.io.pairfolder import GroundControl, Pair, read_pair
from stereo.io.ply import write_ply
from stereo.match.pipeline import MatchResult, match_pair
from stereo.match.threeway import TripletMatch, match_triplet
from stereo.memory import available_memory
from stereo.quality import FAILED, SUSPECT, Quality, assess_run
from stereo.recon.gcp_refine import refine_gcp_observations
from stereo.recon.orientation import (
    GroundObservations,
    Orientation,
    ground_sample_distance,
    orient_cameras,
)
from stereo.recon.points import WorldPoints, world_points, world_points_many
from stereo.timing import Clock, stage_seconds

Log = Callable[[str], None]

STAGES = ("read", "match", "orientation", "triangulation", "dem", "write", "report")

# What a run writes: ``--force`` replaces only a folder of exactly these files
# (``eval.json`` is where the README's ``stereo eval --json`` puts its figures).
RUN_OUTPUT = OutputKind(
    what="a `stereo run` output", maker="`stereo run`", marker="report.json",
    marker_keys=("stereo_version", "config"),
    names=(*LAYER_FILES.values(), "points.ply", "points.laz", "matches.csv", "matches_third.csv",
           "matches_right_third.csv", "geometry.json", "report.json", "report.html", "eval.json"),
)
# What to change when a stage runs out of memory.
_MEMORY_ADVICE = {
    "read": "the images do not fit in the free memory: free memory, or lower io.max_pixels to refuse such images",
    "match": "matching holds several hundred bytes per pixel of the first image: free memory, use smaller images, "
             "or run fewer pairs at once (stereo batch --workers)",
    "orientation": "free memory, or use smaller images",
    "triangulation": "free memory, or use smaller images",
    "dem": "choose a coarser dem.resolution",
    "write": "free memory",
    "report": "free memory, or skip the report (--no-report)",
}
# The DEM stage's peak memory per cell of a mostly empty grid (the fill's
# temporaries, two tiers), measured by gridding random points; a grid that
# would need more than the available memory is refused before it is made.
DEM_BYTES_PER_CELL = 256
# A grid of fewer cells than this is no elevation model.
MIN_DEM_CELLS = 16
# Output bytes per pixel of the first image and view pair, and a fixed part
# (report.html), for the free-space check; a run writes less than this.
_OUTPUT_BYTES_PER_PIXEL = 32
_OUTPUT_BYTES_FIXED = 8_000_000
# A tiled run's cache beside the output (the tiles' matches and the point
# store) per pixel of the first image.
_CACHE_BYTES_PER_PIXEL = 32


@dataclass(frozen=True)
class RunResult:
    """What a run produced, in memory (the files say the same).

    ``match`` is the left-right matching; a three-view run also has
    ``triplet``, the whole three-view matching (its tracks are the points'
    image points)."""

    pair: Pair
    config: Config
    match: MatchResult
    orientation: Orientation
    points: WorldPoints
    dem: DemProduct
    report: dict
    triplet: TripletMatch | None = None

    @property
    def verdict(self) -> str:
        """The run's self-assessment (:mod:`stereo.quality`): ``good``, ``suspect`` or ``failed``."""
        return self.report["quality"]["verdict"]


def effective_config(pair: Pair, config_path: str | Path | None) -> Config:
    """The config file (or the defaults) with the pair's ``pair.yaml`` overrides on top."""
    return with_pair_overrides(load_config(config_path), pair)


def with_pair_overrides(config: Config, pair: Pair) -> Config:
    """``config`` with the pair's ``pair.yaml`` overrides on top. The ``io``
    section applies before the pair is read, so pair.yaml may not set it."""
    if pair.config_overrides:
        source = str(Path(pair.folder) / "pair.yaml")
        early = [key for key in pair.config_overrides if key.partition(".")[0] == "io"]
        if early:
            raise ConfigError(f"{source}: {early[0]}: set the io keys in the --config file; they apply before "
                              "the pair folder is read")
        config = config.replace(pair.config_overrides, source=source)
    return config


@dataclass(frozen=True)
class ViewMatches:
    """The matching stage's result in one shape for two or three views.

    ``views``: the view names, ``left`` first; ``pairs``: the pairwise
    matchings by name (``left_right`` first; with a third view also
    ``left_third`` and ``right_third``); ``cameras``: one projective camera
    per view, in one frame; ``uv``: the points' image positions, one (N, 2)
    array per view, NaN rows where a view does not see a point; ``score``
    (N,); ``reliable`` (N,) bool, the points the DEM is made of first (the
    confirmed triples of three views; every point of a pair); ``triplet``:
    the three-view matching, when there is one; ``precision``: one (N,) array
    per view (None for ``left`` of a pair), the 1-sigma precision (px) of each
    view's position along the epipolar line of the point's first view.
    """

    views: tuple[str, ...]
    pairs: dict[str, MatchResult]
    cameras: tuple[np.ndarray, ...]
    uv: tuple[np.ndarray, ...]
    score: np.ndarray
    reliable: np.ndarray
    counts: dict
    warnings: list
    timings: dict
    triplet: TripletMatch | None = None
    precision: tuple = ()

    @property
    def first(self) -> MatchResult:
        """The left-right matching."""
        return self.pairs["left_right"]

    @property
    def measured(self) -> np.ndarray:
        """(N,) bool: the points of grid matches, not a pair's fill points
        (:attr:`~stereo.match.pipeline.MatchResult.fill`, which move no
        geometry and do not enter the self-check)."""
        return self.first.measured if self.triplet is None else np.ones(len(self.score), bool)

    @property
    def seen(self) -> np.ndarray:
        """(V, N) bool: which views see each point."""
        return np.array([np.all(np.isfinite(uv), axis=1) for uv in self.uv])


def ground_observations(pair: Pair, views: tuple[str, ...]) -> GroundObservations:
    """The rows of ``pair``'s gcps.csv whose image is one of ``views``."""
    g = pair.gcps
    used = np.isin(g.image, views)
    view = np.array([views.index(name) for name in g.image[used]], dtype=int)
    return GroundObservations(g.ids[used], g.world_xyz[used], view, g.uv[used])


def match_views(pair: Pair, config: Config) -> ViewMatches:
    """Match the pair's views (002 sections 2.1 to 2.4; three views: 002 section 4)."""
    names = tuple(str(image.path) if image.path is not None else f"{view} image"
                  for view, image in zip(pair.views, pair.images))
    if pair.third is None:
        m = match_pair(pair.left.data, pair.right.data, *(pair.tiepoints or (None, None)), config, names=names)
        return ViewMatches(pair.views, {"left_right": m}, cameras_from_fundamental(m.Q), (m.uv1, m.uv2), m.score,
                           np.ones(len(m.score), bool), dict(m.counts), list(m.warnings), dict(m.timings),
                           precision=(None, m.precision))
    t = match_triplet(pair.left.data, pair.right.data, pair.third.data, pair.tiepoints, pair.tiepoints_third,
                      config, names)
    counts = {**t.pairs["left_right"].counts, **t.counts}
    return ViewMatches(pair.views, t.pairs, t.cameras, t.uv, t.score, t.confirmed, counts, list(t.warnings),
                       dict(t.timings), t, t.precision)


def orient_views(matches: ViewMatches, gcps: GroundObservations, config: Config, fields: dict | None = None
                 ) -> tuple[Orientation, np.ndarray]:
    """Absolute cameras from the matches and the ground control (002 section 2.5),
    and the GCP observations they were fitted to (moved onto the match fields
    with ``gcp.refine_with_matches``: ``fields``, ``{pair name: (uv_a,
    uv_b)}``, by default every match of ``matches.pairs``)."""
    uv, ties = gcps.uv, None
    if config.gcp.refine_with_matches:
        index = {name: i for i, name in enumerate(matches.views)}
        fields = fields or {name: _first_searches(m) for name, m in matches.pairs.items()}
        fields = [((index[a], index[b]), *fields[name], matches.pairs[name].Q)
                  for name, (a, b) in ((name, name.split("_")) for name in matches.pairs)]
        uv, ties = refine_gcp_observations(gcps.ids, gcps.view, gcps.uv, fields, config.matching.grid_step)
        # Three views orient without the ties: on synthetic triplets (stereo
        # synth --views 3 over hills, urban and mountain, nine seeds, and
        # scripts/bench_run.py's) they made six of nine DEMs worse, whether
        # tied to the pairs' fields or to the triples' tracks; the pairs of
        # the same scenes gained on five, lost on two.
        ties = ties if len(matches.views) == 2 else None
    try:
        measured = matches.measured
        orientation = orient_cameras(list(matches.cameras), [view_uv[measured] for view_uv in matches.uv],
                                     replace(gcps, uv=uv, ties=ties),
                                     config.gcp, seed=config.geometry.seed)
    except (DegenerateError, NotEnoughMatchesError) as exc:
        raise type(exc)(f"{exc}{_blunders_named(gcps, matches.views)}") from None
    return orientation, uv


def _first_searches(m: MatchResult) -> tuple[np.ndarray, np.ndarray]:
    """The matches of ``m`` found by the first searches on the grid, not by
    retries nor fill points: what the GCPs are moved onto
    (:class:`~stereo.match.dense.DenseMatches`)."""
    first = (~m.retried if len(m.retried) == len(m.uv1) else np.ones(len(m.uv1), bool)) & m.measured
    return m.uv1[first], m.uv2[first]


def _blunders_named(gcps: GroundObservations, views: tuple[str, ...]) -> str:
    """The GCPs that the ground-control check (:func:`~stereo.gcpcheck.check_gcps`,
    from the clicks alone) calls blunders, as text to add to an orientation
    that failed; empty when it names none or cannot judge."""
    from stereo.gcpcheck import check_gcps

    control = GroundControl(gcps.ids, gcps.xyz, np.array(views)[gcps.view], gcps.uv)
    try:
        check = check_gcps(control)
    except StereoError:
        return ""
    named = [f"{gid} ({why})" if why else str(gid)
             for gid, why in zip(check.ids, check.resection_reason) if str(gid) in check.blunders]
    return f"; stereo check-gcps names blunders: {'; '.join(named)}" if named else ""


def triangulate_views(orientation: Orientation, matches: ViewMatches, gcps: GroundObservations,
                      pair: Pair) -> WorldPoints:
    """The world points of the matches, filtered (002 section 2.5; three views:
    the point closest to all its rays, 002 section 4); too few left is an
    input error."""
    if len(matches.views) == 2:
        points = world_points(orientation.A1, orientation.A2, *matches.uv, gcps.xyz, matches.precision[1],
                              measured=matches.measured)
    else:
        points = world_points_many(orientation.absolute_cameras, matches.uv, gcps.xyz, matches.precision)
    if points.keep.sum() < 3:
        raise InputError(f"{pair.folder}: no world points survive the filters; check the ground control points")
    return points


def grid_points(points: WorldPoints, matches: ViewMatches, orientation: Orientation, pair: Pair,
                config: Config, epsg: int | None = None, resolution_source: str | None = None) -> DemProduct:
    """The elevation grid of the kept points (the reliable ones first), at the
    config's resolution, else pair.yaml's, else the median ground sample
    distance of the first camera over (a sample of) the points.

    ``epsg``: the output CRS (``stereo run --crs``), when not the pair's:
    the points are reprojected to it (:func:`~stereo.io.crs.reproject_xy`)
    before they are gridded, so the cells are square in that CRS.
    ``resolution_source`` names where ``dem.resolution`` came from in the
    messages (``--resolution``), when not the config."""
    kept = points.keep
    xyz = points.xyz[kept]
    resolution, where, key, gsd = dem_resolution(points.xyz[kept & matches.measured], orientation, pair, config,
                                                 resolution_source)
    pair.check_dem_extent(xyz)
    if epsg is not None and epsg != pair.crs_epsg:
        xyz = reproject_xy(xyz, pair.crs_epsg, epsg)
        check_extent((*xyz[:, :2].min(axis=0), *xyz[:, :2].max(axis=0)), epsg, "--crs", "the DEM's points")
    else:
        epsg = pair.crs_epsg
    _check_grid_size(xyz, resolution, where, key, gsd)
    return make_dem(xyz, resolution, config.dem, sigma=points.sigma[kept],
                    orientation_sigma=orientation_height_m(orientation, points), reliable=matches.reliable[kept],
                    fill=~matches.measured[kept],
                    epsg=epsg, footprint=view_footprint(orientation, matches.views, pair, epsg))


def view_footprint(orientation: Orientation, views: tuple[str, ...], pair: Pair, epsg: int | None) -> ViewFootprint:
    """The run's absolute cameras and image sizes, for a DEM in EPSG ``epsg``
    (the fill's band along the images' edges, :mod:`stereo.dem.footprint`)."""
    images = dict(zip(pair.views, pair.images, strict=True))
    sizes = tuple((images[name].width, images[name].height) for name in views)
    return ViewFootprint(tuple(orientation.absolute_cameras), sizes, epsg, pair.crs_epsg)


def dem_resolution(xyz: np.ndarray, orientation: Orientation, pair: Pair, config: Config,
                   resolution_source: str | None = None) -> tuple[float, str, str | None, float]:
    """The DEM's cell size: the config's (``resolution_source`` names it when
    not ``dem.resolution``), else pair.yaml's, else the median ground sample
    distance of the first camera over (a sample of) the points ``xyz``.
    Returns it, where it came from (for messages), its key (None: the ground
    sample distance) and the ground sample distance."""
    gsd = float(np.median(ground_sample_distance(orientation.A1, xyz[:: max(1, len(xyz) // 5000)])))
    if config.dem.resolution is not None:
        key = resolution_source or "dem.resolution"
        return config.dem.resolution, key, key, gsd
    if pair.dem_resolution is not None:
        return pair.dem_resolution, f"{Path(pair.folder) / 'pair.yaml'}: dem_resolution", "dem_resolution", gsd
    return gsd, "the ground sample distance", None, gsd


def orientation_height_m(orientation: Orientation, points: WorldPoints) -> float:
    """The GCPs' RMS residual (px) in height: times the kept points' median
    height per pixel along the epipolar lines, the error layer's
    orientation term (:mod:`stereo.dem.uncertainty`). A GCP held to the
    match field counts only its residual off it
    (:attr:`~stereo.recon.orientation.Orientation.gcp_height_residual_px`)."""
    per_px = points.height_per_px[points.keep]
    per_px = per_px[np.isfinite(per_px)]
    if not len(per_px):
        return 0.0
    residual = orientation.gcp_height_residual_px
    residual = orientation.gcp_residual_px if residual is None else residual
    return float(np.sqrt(np.mean(residual**2)) * np.median(per_px))


def _check_grid_size(xyz: np.ndarray, resolution: float, where: str, key: str | None, gsd: float,
                     tiled: bool = False) -> None:
    """Refuse a DEM of fewer than :data:`MIN_DEM_CELLS` cells, or of more than
    the available memory holds (``tiled``: made tile by tile, only of more
    than :data:`~stereo.dem.grid.MAX_CELLS`), before it is made. ``where``
    says where the resolution came from, ``key`` its config key (None: it is
    the ground sample distance ``gsd``)."""
    height, width = grid_shape(xyz, resolution)
    cells = height * width
    need, free = cells * DEM_BYTES_PER_CELL, None if tiled else available_memory()
    if cells < MIN_DEM_CELLS:
        raise ConfigError(f"{where}: {resolution:g} m gives a DEM of {width} x {height} cells; expected a cell size "
                          f"near the ground sample distance ({gsd:.3g} m)")
    if cells > MAX_CELLS or (free is not None and need > free):
        fix = (f"choose a coarser {key} (the ground sample distance is {gsd:.3g} m)" if key
               else "the points spread far beyond the ground control: check the GCPs")
        room = f"{free / 1e9:.1f} GB are available" if free is not None else "the memory is unknown"
        raise ConfigError(f"{where}: {resolution:g} m gives a DEM of {width} x {height} cells, which needs about "
                          f"{need / 1e9:.1f} GB (at most {MAX_CELLS} cells are made), and {room}; {fix}")


def realisation(cameras: tuple[np.ndarray, ...]) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """``((P1, P2, ...), H)`` with ``P1 = (I | 0)`` and ``P_i H = A_i``: the
    refined absolute cameras written in the contract's form (002 section
    2.5). ``H`` is ``A1`` topped up with the first camera's centre, which
    makes it invertible."""
    A1 = cameras[0]
    centre = np.linalg.svd(A1)[2][-1]
    H = np.vstack([A1, centre / np.linalg.norm(centre) * np.linalg.norm(A1[2])])
    Hinv = np.linalg.inv(H)
    return tuple(A @ Hinv for A in cameras), H


def _gcp_table(gcps: GroundObservations, views: tuple[str, ...], o: Orientation, used_uv: np.ndarray) -> list[dict]:
    """report.json's GCP rows: where each observation was clicked (``u``,
    ``v``), its residual under the refined cameras (length, in px and m, and
    the vector ``du, dv`` from the observation used to the projection), the
    linear fit's residual, how far it moved onto the matches, and its flags."""
    shift = np.linalg.norm(used_uv - gcps.uv, axis=1)
    names = np.array(views)[gcps.view]
    projected = np.stack([project(A, gcps.xyz) for A in o.absolute_cameras])[gcps.view, np.arange(len(gcps.view))]
    vector = projected - used_uv
    flagged = {str(b) for b in (*o.blunder_ids, *o.dropped_ids)}
    dropped = {str(b) for b in o.dropped_ids}
    return [
        {
            "id": str(i), "image": str(n), "u": round(float(uv[0]), 2), "v": round(float(uv[1]), 2),
            "residual_px": round(float(p), 3), "du_px": round(float(d[0]), 3), "dv_px": round(float(d[1]), 3),
            "residual_m": round(float(m), 3), "linear_residual_px": round(float(lp), 3),
            "moved_to_matches_px": round(float(sh), 3), "blunder": str(i) in flagged, "dropped": str(i) in dropped,
        }
        for i, n, uv, p, d, m, lp, sh in zip(gcps.ids, names, gcps.uv, o.gcp_residual_px, vector, o.gcp_residual_m,
                                             o.gcp_residual_linear_px, shift)
    ]


def _counts(matches: ViewMatches, points: WorldPoints, dem: DemProduct) -> dict:
    """report.json's counts: the matching's, and those of the later stages."""
    kept = points.keep
    extra = {}
    if matches.triplet is not None:
        extra = {
            "points_per_view": {name: int(n) for name, n in zip(matches.views, matches.seen[:, kept].sum(axis=1))},
            "points_confirmed_triples": int(np.count_nonzero(matches.reliable[kept])),
        }
    return {
        **matches.counts, **extra,
        "triangulated": int(len(points.xyz)),
        "filtered": points.removed,
        "points_kept": int(kept.sum()),
        **dem_cells(dem.cells_valid, dem.cells_filled, dem.dem.size, dem.cells_fill_points),
    }


def dem_cells(valid: int, filled: int, cells: int, fill_points: int = 0) -> dict:
    """report.json's counts of the DEM's cells: with an elevation, measured (of them, by a pair's fill points
    alone), filled and empty."""
    return {"dem_cells_valid": int(valid), "dem_cells_measured": int(valid - filled),
            "dem_cells_fill_points": int(fill_points), "dem_cells_filled": int(filled),
            "dem_cells_empty": int(cells - valid)}


def run_report(pair: Pair, views: tuple[str, ...], config: Config, grid, options: OutputOptions, counts: dict,
               residuals: dict, error_layer: dict, gcp_table: list, quality: Quality, warnings: list,
               timings: dict) -> dict:
    """report.json of a run (whole or by tiles) on the DEM grid ``grid``: the
    version, the pair, the views, the config, the DEM's cell, CRS and nodata,
    then the figures given."""
    return {
        "stereo_version": __version__, "pair": str(pair.folder), "views": list(views),
        "config": asdict(config), "dem_resolution_m": grid.resolution, "crs_epsg": grid.epsg,
        "working_crs_epsg": pair.crs_epsg, "dem_nodata": options.nodata if math.isfinite(options.nodata) else None,
        "counts": counts, "residuals": residuals, "error_layer": error_layer, "gcps": gcp_table,
        "quality": quality.as_dict(), "warnings": list(warnings), "timings_s": timings,
    }


def error_summary(dem: DemProduct) -> dict:
    """report.json's ``error_layer``: the predicted 1-sigma height
    uncertainty of ``dem_error.tif`` (m), its median and 90th percentile over
    the DEM's cells, and its median over the measured and the filled cells
    (None where there are none)."""
    sigma = dem.error
    valid = np.isfinite(sigma)
    filled = dem.filled == INTERPOLATED  # a pair's fill points' cells are measured

    def median(cells: np.ndarray) -> float | None:
        return round(float(np.median(sigma[cells])), 4) if cells.any() else None

    p90 = round(float(np.percentile(sigma[valid], 90)), 4) if valid.any() else None
    return {"median_sigma_m": median(valid), "p90_sigma_m": p90, "measured_median_sigma_m": median(valid & ~filled),
            "filled_median_sigma_m": median(valid & filled)}


def _residuals(matches: ViewMatches, o: Orientation, points: WorldPoints) -> dict:
    """How well the cameras fit: GCP residuals (refined and linear), the
    bundle's RMS and the median ray-intersection distance (and with three
    views the triples' median transfer distance), over the grid's matches
    (not a pair's fill points); the GCPs flagged."""
    extra = {}
    if matches.triplet is not None:
        extra = {"transfer_median_px": matches.triplet.counts["triple_checks"]["transfer_median_px"]}
    return {
        "gcp_rms_px": float(np.sqrt(np.mean(o.gcp_residual_px**2))),
        "gcp_rms_m": float(np.sqrt(np.mean(o.gcp_residual_m**2))),
        "gcp_rms_linear_px": float(np.sqrt(np.mean(o.gcp_residual_linear_px**2))),
        "bundle_rms_px": o.bundle_cost_px,
        "ray_error_median_m": float(np.median(points.ray_error[points.keep & matches.measured])),
        **extra,
        "blunder_ids": [str(i) for i in o.blunder_ids],
        "dropped_ids": [str(i) for i in o.dropped_ids],
    }


# The names of the other pairs' matrices in geometry.json.
_PAIR_SUFFIX = {"left_third": "_third", "right_third": "_right_third"}


def _geometry(matches: ViewMatches, o: Orientation, gcp_table: list, residuals: dict) -> dict:
    """geometry.json: the contract's M_I, Q, P1, P2, H and residuals, the
    absolute and projective cameras, and with three views the third camera,
    the other pairs' M_I and Q and the trifocal tensor."""
    contract, H = realisation(o.absolute_cameras)
    first = matches.first
    geometry = {"M_I": first.M_I.tolist(), "Q": first.Q.tolist()}
    geometry.update({f"P{i}": P.tolist() for i, P in enumerate(contract, 1)})
    geometry["H"] = H.tolist()
    geometry["absolute_cameras"] = {name: A.tolist() for name, A in zip(matches.views, o.absolute_cameras)}
    for name, suffix in _PAIR_SUFFIX.items():
        if name in matches.pairs:
            geometry[f"M_I{suffix}"] = matches.pairs[name].M_I.tolist()
            geometry[f"Q{suffix}"] = matches.pairs[name].Q.tolist()
    if matches.triplet is not None:
        geometry["trifocal_tensor"] = matches.triplet.T.tolist()
    geometry.update({f"P{i}_projective": P.tolist() for i, P in enumerate(o.projective_cameras, 1)})
    geometry["H_linear"] = o.H.tolist()
    geometry["residuals"] = {"gcps": gcp_table, **residuals}
    conventions = "u_right^T Q u_left = 0; u ~ P_i H X for world X = (x, y, z, 1); u ~ M_I u_left"
    if matches.triplet is not None:
        conventions = ("u_right^T Q u_left = 0, u_third^T Q_third u_left = 0, u_third^T Q_right_third u_right = 0; "
                       "u ~ P_i H X for world X = (x, y, z, 1); u ~ M_I u_left; trifocal_tensor[i][j][k] = T_ijk "
                       "of the projective cameras (001)")
    geometry["conventions"] = conventions
    return geometry


# The matches files: name and header, by pair.
_MATCH_FILES = {
    "left_right": ("matches.csv", "u_left,v_left,u_right,v_right,score"),
    "left_third": ("matches_third.csv", "u_left,v_left,u_third,v_third,score"),
    "right_third": ("matches_right_third.csv", "u_right,v_right,u_third,v_third,score"),
}


def point_intensity(pair: Pair, matches: ViewMatches, kept: np.ndarray) -> np.ndarray:
    """``(K,)`` uint16 LAS intensities of the points ``kept`` selects: the
    grey value of the first view that sees each point (the left image's,
    unless a three-view point is not seen there) at its pixel."""
    seen = matches.seen[:, kept]
    first = np.argmax(seen, axis=0)  # (K,) index of the first view that sees the point
    out = np.zeros(len(first), dtype=np.uint16)
    for view, (image, uv) in enumerate(zip(pair.images, matches.uv)):
        here = first == view
        out[here] = intensity_from_grey(image.grey_at(uv[kept][here]), image.bits)
    return out


def write_output(folder: Path, pair: Pair, matches: ViewMatches, points: WorldPoints, dem: DemProduct,
                 geometry: dict, nodata: float = math.nan) -> None:
    """The contract's files but the reports into ``folder``: the DEM's layers
    (``nodata`` marking the DEM's empty cells), points.ply (grey as colour),
    points.laz (the same fields, grey as intensity, the CRS), the matches of
    every pair and geometry.json. The points are written in the DEM's CRS
    (reprojected from the pair's when ``stereo run --crs`` chose another)."""
    kept = points.keep
    xyz = points.xyz[kept]
    if dem.grid.epsg != pair.crs_epsg:
        xyz = reproject_xy(xyz, pair.crs_epsg, dem.grid.epsg)
    extra = {} if matches.triplet is None else {"views": matches.seen[:, kept].sum(axis=0).astype(np.float32)}
    fields = {"score": matches.score[kept].astype(np.float32), "sigma": points.sigma[kept].astype(np.float32),
              **extra}
    intensity = point_intensity(pair, matches, kept)
    write_layers(folder, dem, nodata=nodata)
    grey = (intensity >> 8).astype(np.uint8)  # 8 bits, replicated as red, green, blue
    write_ply(folder / "points.ply", xyz, rgb=np.column_stack([grey, grey, grey]), **fields)
    write_las(folder / "points.laz", xyz, intensity=intensity, extra=fields, crs_wkt=crs_wkt(dem.grid.epsg))
    for name, match in matches.pairs.items():
        write_matches(folder / _MATCH_FILES[name][0], _MATCH_FILES[name][1], match.uv1, match.uv2, match.score)
    write_text(folder / "geometry.json", json.dumps(geometry, indent=1))


def write_reports(folder: Path, pair: Pair, matches: ViewMatches, dem: DemProduct, report: dict,
                  write_report_html: bool, lap: Callable[[str], None]) -> None:
    """``report.html`` (optional; the left-right matches drawn) and
    ``report.json`` with the total time, the last files of an output."""
    timings = report["timings_s"]
    if write_report_html:
        from stereo.report import ReportContent, write_report

        title = f"stereo run: {pair.folder.name}"
        if matches.triplet is not None:
            title += " (three views; matches shown: left-right)"
        content = ReportContent.from_run(pair.left.data, pair.right.data, matches.first, dem, report, title)
        write_report(folder / "report.html", content)
        lap("report")
    timings["total"] = round(sum(stage_seconds(timings)), 4)
    write_text(folder / "report.json", json.dumps(report, indent=1))


def _say_quality(quality: Quality, pair: Pair, keep_failed: bool, say: Log) -> None:
    """A ``suspect`` verdict as one warning line; a ``failed`` one as a
    :class:`~stereo.errors.QualityError` naming its first reason, or with
    ``keep_failed`` as a warning: a DEM the run knows to be wrong is never
    written in silence."""
    if quality.verdict == FAILED and not keep_failed:
        raise QualityError(f"{pair.folder}: the run fails its self-check: {quality.reasons[0]}; nothing was "
                           "written (stereo run --keep-failed writes the output anyway)")
    if quality.verdict in (SUSPECT, FAILED):
        trust = "do not trust the DEM" if quality.verdict == FAILED else "check the DEM"
        say(f"warning: the run's self-check says {quality.verdict} ({trust}): {'; '.join(quality.reasons)}")


def run_pair(
    pair_folder: str | Path,
    out: str | Path,
    config_path: str | Path | None = None,
    *,
    views: tuple[str, ...] | None = None,
    force: bool = False,
    write_report_html: bool = True,
    log: Log | None = None,
    on_stage: Callable[[str, float], None] | None = None,
    keep_failed: bool = False,
    resolution: float | None = None,
    crs: str | None = None,
    nodata: float = math.nan,
    max_memory: str | float | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
) -> RunResult:
    """Run the whole pipeline on ``pair_folder`` and write ``out``.

    ``log`` receives warnings as text, ``on_stage`` the name and duration (s)
    of each stage as it ends (of :data:`STAGES`). ``views``:
    ``('left', 'right')`` runs a triplet folder as a pair,
    ``('left', 'right', 'third')`` requires the third image; by default the
    third image is used when the folder has one. ``force`` lets ``out`` be
    an earlier run output (:data:`RUN_OUTPUT`), which is replaced once the
    new one is complete. Raises a :class:`~stereo.errors.StereoError` for any
    bad input, before anything is written, and for an output location that
    is not writable or has too little free space, before the matching;
    ``out`` appears complete or not at all.

    The run assesses itself (:func:`~stereo.quality.assess_run`, report.json's
    ``quality``): a ``suspect`` verdict is a warning to ``log``; a ``failed``
    one raises :class:`~stereo.errors.QualityError` naming the figure that
    failed, before anything is written, unless ``keep_failed`` (then the
    output is written, with the warning).

    The command line's options of the outputs: ``resolution`` (metres) is
    the DEM's cell size over the config's and pair.yaml's (it becomes the
    run's ``dem.resolution``); ``crs`` (``"EPSG:<code>"``) the CRS of the
    DEM and the point clouds, the points reprojected to it before they are
    gridded, while the ground control, the orientation and geometry.json
    stay in the pair's CRS; ``nodata`` the value of the DEM's empty cells
    (NaN by default).

    Its resources: ``max_memory`` the ceiling (GB, or a size such as
    ``"2GB"``; None: the config's ``tiling.max_memory_gb``, else half the
    machine's memory) under which :func:`~stereo.budget.plan_tiling` chooses
    to match the whole image or tiles read by window
    (:mod:`stereo.run_tiled`), with up to ``workers`` processes matching
    tiles at once (None: one per core), or on the Dask ``scheduler`` (``"local"`` or an address,
    :mod:`stereo.batch.executor`).
    """
    clock = Clock(on_stage)
    options = OutputOptions.checked(resolution, crs, nodata)
    resources = Resources.checked(max_memory, workers, scheduler)
    try:
        return _run_pair(pair_folder, out, config_path, views, force, write_report_html, log, clock, keep_failed,
                         options, resources)
    except MemoryError:
        stage = next((name for name in STAGES if name not in clock.timings), STAGES[-1])
        raise OutOfMemoryError(f"{pair_folder}: out of memory in the {stage} stage; {_MEMORY_ADVICE[stage]}") from None


@dataclass(frozen=True)
class OutputOptions:
    """``stereo run``'s options of the outputs (see :func:`run_pair`):
    ``resolution`` (metres or None), ``epsg`` (the output CRS's code, None:
    the pair's) and ``nodata`` (the DEM's empty cells)."""

    resolution: float | None = None
    epsg: int | None = None
    nodata: float = math.nan

    @classmethod
    def checked(cls, resolution, crs, nodata) -> OutputOptions:
        """The options of the command line's values, each checked; a bad one
        is a :class:`~stereo.errors.ConfigError` naming its flag."""
        if resolution is not None and (isinstance(resolution, bool) or not isinstance(resolution, (int, float))
                                       or not (math.isfinite(resolution) and resolution > 0)):
            raise ConfigError(f"--resolution: expected a cell size in metres > 0, got {resolution!r}")
        if isinstance(nodata, bool) or not isinstance(nodata, (int, float)) or math.isinf(nodata) \
                or (math.isfinite(nodata) and float(np.float32(nodata)) != nodata):
            raise ConfigError(f"--nodata: expected NaN or a number a float32 holds exactly (e.g. -9999), "
                              f"got {nodata!r}")
        epsg = output_crs(crs, "--crs") if crs is not None else None
        return cls(None if resolution is None else float(resolution), epsg, float(nodata))


@dataclass(frozen=True)
class Resources:
    """``stereo run``'s resources (see :func:`run_pair`): the memory
    ``ceiling`` (bytes, None: the config's or the default), tile ``workers``
    and the Dask ``scheduler`` (None: local processes)."""

    ceiling: float | None = None
    workers: int = 1
    scheduler: str | None = None

    @classmethod
    def checked(cls, max_memory, workers, scheduler) -> Resources:
        """The resources of the command line's values, each checked; a bad
        one is a :class:`~stereo.errors.ConfigError` or
        :class:`~stereo.errors.InputError` naming its flag."""
        from stereo.batch.executor import check_workers  # stereo.batch imports this module

        ceiling = None
        if max_memory is not None:
            ceiling = (parse_memory(max_memory) if isinstance(max_memory, str)
                       else parse_memory(f"{max_memory}GB") if isinstance(max_memory, (int, float))
                       and not isinstance(max_memory, bool) else parse_memory(repr(max_memory))) * 1e9
        return cls(ceiling, check_workers(workers), scheduler)


@contextlib.contextmanager
def tile_executor(plan: TilingPlan, scheduler: str | None):
    """Where a tiled run's tiles are matched: the Dask ``scheduler``, else
    ``plan.workers`` local processes, else (one worker) this process (None)."""
    from stereo.batch.executor import open_executor

    if scheduler is None and plan.workers == 1:
        yield None
        return
    with open_executor(plan.workers, scheduler) as executor:
        yield executor


def _run_pair(pair_folder: str | Path, out: str | Path, config_path: str | Path | None, views: tuple[str, ...] | None,
              force: bool, write_report_html: bool, log: Log | None, clock: Clock,
              keep_failed: bool = False, options: OutputOptions = OutputOptions(),
              tiles: Resources = Resources()) -> RunResult:
    """:func:`run_pair`'s stages, timed by ``clock``."""
    say = log or (lambda _msg: None)
    lap, timings = clock.lap, clock.timings
    protect = (pair_folder, *([config_path] if config_path is not None else []))
    out = check_output_dir(out, force, kind=RUN_OUTPUT, protect=protect)
    check_output_writable(out)  # before the images are read; the space they need once they are
    base = load_config(config_path)
    pair = read_pair(pair_folder, views=views, max_pixels=base.io.max_pixels, lazy=True)
    config = with_pair_overrides(base, pair)
    if options.resolution is not None:
        config = config.replace({"dem.resolution": options.resolution}, source="--resolution")
    if options.epsg is not None and pair.crs_epsg is None:
        raise InputError(f"--crs EPSG:{options.epsg}: {Path(pair.folder) / 'pair.yaml'} sets no crs, so the pair "
                         "is in a local frame, which cannot be reprojected; expected a pair with crs: EPSG:<code>")
    plan = plan_tiling(pair.left.shape, config.tiling, tiles.workers, tiles.ceiling, can_tile=pair.third is None)
    pairs_of_views = 1 if pair.third is None else 3
    pixels = pair.left.height * pair.left.width
    need = _OUTPUT_BYTES_FIXED + _OUTPUT_BYTES_PER_PIXEL * pairs_of_views * pixels
    if plan.tiled:
        check_free_space(out, need + _CACHE_BYTES_PER_PIXEL * pixels, "the output and the tiled run's cache beside it")
    else:
        check_free_space(out, need)
    if pair.truth_problem is not None:
        say(f"warning: {pair.truth_problem}; the run does not use it (stereo eval does)")
    if plan.tiled:
        from stereo.run_tiled import run_tiled  # which imports this module

        lap("read")
        with tile_executor(plan, tiles.scheduler) as executor:
            return run_tiled(pair, config, out, force=force, protect=protect, options=options, plan=plan,
                             executor=executor, write_report_html=write_report_html, keep_failed=keep_failed,
                             say=say, clock=clock)
    pixels = {view: read_image(image.path, base.io.max_pixels) for view, image in zip(pair.views, pair.images)}
    pair = replace(pair, **pixels)  # the folder's tables were read and checked with the headers
    lap("read")

    matches = match_views(pair, config)
    for note in matches.warnings:
        say(f"warning: {note}")
    timings.update({f"match.{k}": v for k, v in matches.timings.items()})
    lap("match")

    gcps = ground_observations(pair, matches.views)
    orientation, used_uv = orient_views(matches, gcps, config)
    if orientation.blunder_ids:
        say(f"warning: ground control points {', '.join(map(str, orientation.blunder_ids))} look like blunders"
            + (" and were dropped" if orientation.dropped_ids else " (gcp.reject_blunders: true drops them)"))
    lap("orientation")

    points = triangulate_views(orientation, matches, gcps, pair)
    lap("triangulation")

    dem = grid_points(points, matches, orientation, pair, config, options.epsg,
                      "--resolution" if options.resolution is not None else None)
    lap("dem")
    if math.isfinite(options.nodata) and np.any(dem.dem == options.nodata):
        say(f"warning: {int(np.count_nonzero(dem.dem == options.nodata))} DEM cells equal the nodata value "
            f"{options.nodata:g} and will read as no data; choose another --nodata")

    quality = assess_run(matches.pairs, matches.views, gcps, orientation, points, measured=matches.measured,
                         seed=config.geometry.seed)
    _say_quality(quality, pair, keep_failed, say)

    gcp_table = _gcp_table(gcps, matches.views, orientation, used_uv)
    residuals = _residuals(matches, orientation, points)
    report = run_report(pair, matches.views, config, dem.grid, options, _counts(matches, points, dem), residuals,
                        error_summary(dem), gcp_table, quality, matches.warnings, timings)
    with atomic_output_dir(out, force, kind=RUN_OUTPUT, protect=protect) as tmp:
        write_output(tmp, pair, matches, points, dem, _geometry(matches, orientation, gcp_table, residuals),
                     options.nodata)
        lap("write")
        write_reports(tmp, pair, matches, dem, report, write_report_html, lap)
    return RunResult(pair, config, matches.first, orientation, points, dem, report, matches.triplet)
