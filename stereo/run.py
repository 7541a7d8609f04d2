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

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo import __version__
from stereo.config import Config, asdict, load_config
from stereo.dem import make_dem, write_layers
from stereo.dem.layers import LAYER_FILES
from stereo.errors import InputError
from stereo.io.atomic import OutputKind, atomic_output_dir, check_output_dir, check_output_space, write_text
from stereo.io.pairfolder import VIEWS, Pair, read_pair
from stereo.io.ply import write_ply
from stereo.match.pipeline import MatchResult, match_pair
from stereo.match.threeway import TripletMatch, match_triplet
from stereo.recon.gcp_refine import refine_observations
from stereo.recon.multiview import dem_two_tiers, refine_gcp_observations
from stereo.recon.orientation import Orientation, ground_sample_distance, orient, orient_cameras
from stereo.timing import Clock
from stereo.recon.points import WorldPoints, world_points, world_points_many

Log = Callable[[str], None]

STAGES = ("read", "match", "orientation", "triangulation", "dem", "write", "report")

# What a run writes: ``--force`` replaces only a folder of exactly these files
# (``eval.json`` is where the README's ``stereo eval --json`` puts its figures).
RUN_OUTPUT = OutputKind(
    what="a `stereo run` output", maker="`stereo run`", marker="report.json",
    marker_keys=("stereo_version", "config"),
    names=(*LAYER_FILES.values(), "points.ply", "matches.csv", "matches_third.csv", "matches_right_third.csv",
           "geometry.json", "report.json", "report.html", "eval.json"),
)
# Output bytes per pixel of the first image and view pair, and a fixed part
# (report.html), for the free-space check; a run writes less than this.
_OUTPUT_BYTES_PER_PIXEL = 32
_OUTPUT_BYTES_FIXED = 8_000_000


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
    dem: object
    report: dict
    triplet: TripletMatch | None = None


def effective_config(pair: Pair, config_path: str | Path | None) -> Config:
    """The config file (or the defaults) with the pair's ``pair.yaml`` overrides on top."""
    config = load_config(config_path)
    if pair.config_overrides:
        config = config.replace(pair.config_overrides, source=str(Path(pair.folder) / "pair.yaml"))
    return config


def _gcp_arrays(pair: Pair) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    g = pair.gcps
    two = np.isin(g.image, ("left", "right"))
    view = np.where(g.image[two] == "left", 0, 1)
    return g.ids[two], g.world_xyz[two], view, g.uv[two]


def realisation(A1: np.ndarray, A2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(P1, P2, H)`` with ``P1 = (I | 0)`` and ``P_i H = A_i``: the refined
    absolute cameras written in the contract's form (002 section 2.5). ``H``
    is ``A1`` topped up with the first camera's centre, which makes it
    invertible."""
    centre = np.linalg.svd(A1)[2][-1]
    H = np.vstack([A1, centre / np.linalg.norm(centre) * np.linalg.norm(A1[2])])
    Hinv = np.linalg.inv(H)
    return A1 @ Hinv, A2 @ Hinv, H


def _gcp_arrays_all(pair: Pair) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The GCP observations of every view, ``view`` indexing :data:`VIEWS`."""
    g = pair.gcps
    view = np.array([VIEWS.index(name) for name in g.image], dtype=int)
    return g.ids, g.world_xyz, view, g.uv


def _point_counts(pts, kept: np.ndarray, dem) -> dict:
    """Counts of the reconstruction and grid stages for report.json."""
    return {
        "triangulated": int(len(pts.xyz)),
        "filtered": pts.removed,
        "points_kept": int(kept.sum()),
        "dem_cells_valid": int(dem.cells_valid),
        "dem_cells_filled": int(dem.cells_filled),
    }


def _fit_residuals(o: Orientation, pts, kept: np.ndarray) -> dict:
    """How well the cameras fit: GCP residuals (refined and linear), the
    bundle's RMS and the median ray-intersection distance."""
    return {
        "gcp_rms_px": float(np.sqrt(np.mean(o.gcp_residual_px**2))),
        "gcp_rms_m": float(np.sqrt(np.mean(o.gcp_residual_m**2))),
        "gcp_rms_linear_px": float(np.sqrt(np.mean(o.gcp_residual_linear_px**2))),
        "bundle_rms_px": o.bundle_cost_px,
        "ray_error_median_m": float(np.median(pts.ray_error[kept])),
    }


def _gcp_table(pair: Pair, o: Orientation, used_uv: np.ndarray) -> list[dict]:
    ids, _, view, clicks = _gcp_arrays(pair) if pair.third is None else _gcp_arrays_all(pair)
    shift = np.linalg.norm(used_uv - clicks, axis=1)
    names = np.array(VIEWS)[view]
    flagged = set(o.blunder_ids) | set(o.dropped_ids)
    return [
        {
            "id": str(i), "image": str(n), "residual_px": round(float(p), 3), "residual_m": round(float(m), 3),
            "linear_residual_px": round(float(lp), 3), "moved_to_matches_px": round(float(sh), 3),
            "blunder": str(i) in {str(b) for b in flagged}, "dropped": str(i) in {str(b) for b in o.dropped_ids},
        }
        for i, n, p, m, lp, sh in zip(ids, names, o.gcp_residual_px, o.gcp_residual_m, o.gcp_residual_linear_px,
                                      shift)
    ]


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
    """
    say = log or (lambda _msg: None)
    stage_done = on_stage or (lambda _name, _seconds: None)
    clock = Clock(stage_done)
    lap, timings = clock.lap, clock.timings
    protect = (pair_folder, *([config_path] if config_path is not None else []))
    out = check_output_dir(out, force, kind=RUN_OUTPUT, protect=protect)
    pair = read_pair(pair_folder, views=views)
    config = effective_config(pair, config_path)
    pairs_of_views = 1 if pair.third is None else 3
    check_output_space(out, _OUTPUT_BYTES_FIXED + _OUTPUT_BYTES_PER_PIXEL * pairs_of_views * pair.left.data.size)
    lap("read")
    if pair.third is not None:
        return _run_triplet(pair, config, out, force, protect, write_report_html, say, lap, timings)

    match = match_pair(pair.left.data, pair.right.data, *pair.tiepoints, config)
    for note in match.warnings:
        say(f"warning: {note}")
    timings.update({f"match.{k}": v for k, v in match.timings.items()})
    lap("match")

    ids, xyz, view, clicks = _gcp_arrays(pair)
    uv = clicks
    if config.gcp.refine_with_matches:
        uv, _ = refine_observations(ids, view, clicks, match.uv1, match.uv2, match.Q)
    o = orient(match.Q, match.uv1, match.uv2, ids, xyz, view, uv, config.gcp.blunder_factor,
               config.gcp.reject_blunders, seed=config.geometry.seed)
    if o.blunder_ids:
        say(f"warning: ground control points {', '.join(map(str, o.blunder_ids))} look like blunders"
            + (" and were dropped" if o.dropped_ids else " (gcp.reject_blunders: true drops them)"))
    lap("orientation")

    pts = world_points(o.A1, o.A2, match.uv1, match.uv2, xyz)
    kept = _kept_points(pts, pair)
    lap("triangulation")

    resolution = _dem_resolution(config, pair, o.A1, pts.xyz[kept])
    dem = make_dem(pts.xyz[kept], resolution, error=pts.ray_error[kept], fill_max_px=config.dem.fill_max_px,
                   median_px=config.dem.median_px, smooth_sigma=config.dem.smooth_sigma, epsg=pair.crs_epsg)
    lap("dem")

    P1, P2, H = realisation(o.A1, o.A2)
    counts = {
        **match.counts,
        **_point_counts(pts, kept, dem),
    }
    gcp_table = _gcp_table(pair, o, uv)
    residuals = {
        **_fit_residuals(o, pts, kept),
        "blunder_ids": [str(i) for i in o.blunder_ids],
        "dropped_ids": [str(i) for i in o.dropped_ids],
    }
    geometry = {
        "M_I": match.M_I.tolist(), "Q": match.Q.tolist(), "P1": P1.tolist(), "P2": P2.tolist(), "H": H.tolist(),
        "absolute_cameras": {"left": o.A1.tolist(), "right": o.A2.tolist()},
        "P1_projective": o.P1.tolist(), "P2_projective": o.P2.tolist(), "H_linear": o.H.tolist(),
        "residuals": {"gcps": gcp_table, **residuals},
        "conventions": "u_right^T Q u_left = 0; u ~ P_i H X for world X = (x, y, z, 1); u ~ M_I u_left",
    }
    report = {
        "stereo_version": __version__, "pair": str(pair.folder), "config": asdict(config),
        "dem_resolution_m": resolution, "crs_epsg": pair.crs_epsg, "counts": counts, "residuals": residuals,
        "gcps": gcp_table, "warnings": list(match.warnings), "timings_s": timings,
    }
    with atomic_output_dir(out, force, kind=RUN_OUTPUT, protect=protect) as tmp:
        write_layers(tmp, dem)
        write_ply(tmp / "points.ply", pts.xyz[kept], score=match.score[kept].astype(np.float32),
                  ray_error=pts.ray_error[kept].astype(np.float32))
        _write_matches(tmp / "matches.csv", match)
        write_text(tmp / "geometry.json", json.dumps(geometry, indent=1))
        lap("write")
        _write_reports(tmp, pair, match, dem, gcp_table, counts, timings, report, write_report_html, lap,
                       f"stereo run: {pair.folder.name}")
    return RunResult(pair, config, match, o, pts, dem, report)


def _write_reports(tmp: Path, pair: Pair, match: MatchResult, dem, gcp_table: list, counts: dict, timings: dict,
                   report: dict, write_report_html: bool, lap: Callable[[str], None], title: str) -> None:
    """``report.html`` (optional; the matches drawn are ``match``'s) and
    ``report.json`` with the total time, the last files of an output."""
    if write_report_html:
        from stereo.report import write_report

        write_report(
            tmp / "report.html", image1=pair.left.data, image2=pair.right.data,
            accepted_uv1=match.uv1, accepted_uv2=match.uv2, rejected_uv1=match.rejected_uv1,
            rejected_reason=match.rejected_reason, M_I=match.M_I, Q=match.Q, dem=dem.dem, grid=dem.grid,
            gcp_table=gcp_table, counts=counts, timings=timings, title=title,
        )
        lap("report")
    timings["total"] = round(sum(v for k, v in timings.items() if "." not in k), 4)
    report["timings_s"] = timings
    write_text(tmp / "report.json", json.dumps(report, indent=1))


def _kept_points(pts: WorldPoints, pair: Pair) -> np.ndarray:
    """The points that survived the filters; too few of them is an input error."""
    if pts.keep.sum() < 3:
        raise InputError(f"{pair.folder}: no world points survive the filters; check the ground control points")
    return pts.keep


def _dem_resolution(config: Config, pair: Pair, A1: np.ndarray, xyz: np.ndarray) -> float:
    """The DEM's cell size: the config's, else pair.yaml's, else the median
    ground sample distance of the first camera over (a sample of) the points."""
    resolution = config.dem.resolution or pair.dem_resolution
    if resolution is None:
        resolution = float(np.median(ground_sample_distance(A1, xyz[:: max(1, len(xyz) // 5000)])))
    return resolution


def _write_matches(path: Path, match: MatchResult, header: str = "u_left,v_left,u_right,v_right,score") -> None:
    table = np.column_stack([match.uv1, match.uv2, match.score])
    # One format over the whole table: what np.savetxt writes, in half the time.
    rows = "%.3f,%.3f,%.3f,%.3f,%.4f\n" * len(table) % tuple(table.ravel())
    write_text(path, header + "\n" + rows)


def _run_triplet(pair: Pair, config: Config, out: Path, force: bool, protect: tuple, write_report_html: bool,
                 say: Log, lap: Callable[[str], None], timings: dict) -> RunResult:
    """The stages of :func:`run_pair` for three views (002 section 4)."""
    tm = match_triplet(pair.left.data, pair.right.data, pair.third.data, pair.tiepoints, pair.tiepoints_third,
                       config)
    for note in tm.warnings:
        say(f"warning: {note}")
    m12 = tm.pairs["left_right"]
    timings.update({f"match.{k}": v for k, v in tm.timings.items()})
    lap("match")

    ids, xyz, view, clicks = _gcp_arrays_all(pair)
    uv = clicks
    if config.gcp.refine_with_matches:
        views_of = {"left_right": (0, 1), "left_third": (0, 2), "right_third": (1, 2)}
        fields = [(views_of[name], m.uv1, m.uv2, m.Q) for name, m in tm.pairs.items()]
        uv = refine_gcp_observations(ids, view, clicks, fields, config.matching.grid_step)
    o = orient_cameras(list(tm.cameras), list(tm.uv), ids, xyz, view, uv, config.gcp.blunder_factor,
                       config.gcp.reject_blunders, seed=config.geometry.seed)
    if o.blunder_ids:
        say(f"warning: ground control points {', '.join(map(str, o.blunder_ids))} look like blunders"
            + (" and were dropped" if o.dropped_ids else " (gcp.reject_blunders: true drops them)"))
    lap("orientation")

    pts = world_points_many(o.absolute_cameras, tm.uv, xyz)
    kept = _kept_points(pts, pair)
    lap("triangulation")

    resolution = _dem_resolution(config, pair, o.A1, pts.xyz[kept])
    dem = dem_two_tiers(pts.xyz[kept], tm.confirmed[kept], resolution, pts.ray_error[kept],
                        fill_max_px=config.dem.fill_max_px, median_px=config.dem.median_px,
                        smooth_sigma=config.dem.smooth_sigma, epsg=pair.crs_epsg)
    lap("dem")

    A1, A2, A3 = o.absolute_cameras
    P1, P2, H = realisation(A1, A2)
    P3 = A3 @ np.linalg.inv(H)
    seen = tm.seen
    seen_kept = seen[:, kept]
    counts = {
        **m12.counts,
        **tm.counts,
        "points_per_view": {name: int(n) for name, n in zip(VIEWS, seen_kept.sum(axis=1))},
        "points_confirmed_triples": int(np.count_nonzero(tm.confirmed[kept])),
        **_point_counts(pts, kept, dem),
    }
    gcp_table = _gcp_table(pair, o, uv)
    residuals = {
        **_fit_residuals(o, pts, kept),
        "transfer_median_px": tm.counts["triple_checks"]["transfer_median_px"],
        "blunder_ids": [str(i) for i in o.blunder_ids],
        "dropped_ids": [str(i) for i in o.dropped_ids],
    }
    m13, m23 = tm.pairs["left_third"], tm.pairs["right_third"]
    geometry = {
        "M_I": m12.M_I.tolist(), "Q": m12.Q.tolist(), "P1": P1.tolist(), "P2": P2.tolist(), "P3": P3.tolist(),
        "H": H.tolist(),
        "absolute_cameras": {name: A.tolist() for name, A in zip(VIEWS, o.absolute_cameras)},
        "M_I_third": m13.M_I.tolist(), "Q_third": m13.Q.tolist(),
        "M_I_right_third": m23.M_I.tolist(), "Q_right_third": m23.Q.tolist(),
        "trifocal_tensor": tm.T.tolist(),
        "P1_projective": o.P1.tolist(), "P2_projective": o.P2.tolist(),
        "P3_projective": o.projective_cameras[2].tolist(), "H_linear": o.H.tolist(),
        "residuals": {"gcps": gcp_table, **residuals},
        "conventions": ("u_right^T Q u_left = 0, u_third^T Q_third u_left = 0, u_third^T Q_right_third u_right = 0; "
                        "u ~ P_i H X for world X = (x, y, z, 1); u ~ M_I u_left; trifocal_tensor[i][j][k] = T_ijk "
                        "of the projective cameras (001)"),
    }
    report = {
        "stereo_version": __version__, "pair": str(pair.folder), "views": list(VIEWS), "config": asdict(config),
        "dem_resolution_m": resolution, "crs_epsg": pair.crs_epsg, "counts": counts, "residuals": residuals,
        "gcps": gcp_table, "warnings": list(tm.warnings), "timings_s": timings,
    }
    with atomic_output_dir(out, force, kind=RUN_OUTPUT, protect=protect) as tmp:
        write_layers(tmp, dem)
        write_ply(tmp / "points.ply", pts.xyz[kept], score=tm.score[kept].astype(np.float32),
                  ray_error=pts.ray_error[kept].astype(np.float32), views=seen_kept.sum(axis=0).astype(np.float32))
        _write_matches(tmp / "matches.csv", m12)
        _write_matches(tmp / "matches_third.csv", m13, "u_left,v_left,u_third,v_third,score")
        _write_matches(tmp / "matches_right_third.csv", m23, "u_right,v_right,u_third,v_third,score")
        write_text(tmp / "geometry.json", json.dumps(geometry, indent=1))
        lap("write")
        _write_reports(tmp, pair, m12, dem, gcp_table, counts, timings, report, write_report_html, lap,
                       f"stereo run: {pair.folder.name} (three views; matches shown: left-right)")
    return RunResult(pair, config, m12, o, pts, dem, report, tm)

