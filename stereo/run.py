"""The main job: a pair folder in, an absolute elevation model out (002 sections 2 to 3).

Owns the order of the stages (read, match, orient, triangulate and filter,
grid, write) and the output folder of ``../shared/CONTRACT.md``, written
atomically: it appears complete or not at all. Every stage is a library
function of its own package; this module only threads the typed config
through them and records timings and counts.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo import __version__
from stereo.config import Config, asdict, load_config
from stereo.dem import make_dem, write_layers
from stereo.errors import InputError
from stereo.io.atomic import atomic_output_dir, check_output_dir
from stereo.io.pairfolder import Pair, read_pair
from stereo.io.ply import write_ply
from stereo.match.pipeline import MatchResult, match_pair
from stereo.recon.gcp_refine import refine_observations
from stereo.recon.orientation import Orientation, ground_sample_distance, orient
from stereo.recon.points import WorldPoints, world_points

Log = Callable[[str], None]

STAGES = ("read", "match", "orientation", "triangulation", "dem", "write", "report")


@dataclass(frozen=True)
class RunResult:
    """What a run produced, in memory (the files say the same)."""

    pair: Pair
    config: Config
    match: MatchResult
    orientation: Orientation
    points: WorldPoints
    dem: object
    report: dict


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


def _gcp_table(pair: Pair, o: Orientation, used_uv: np.ndarray) -> list[dict]:
    ids, _, view, clicks = _gcp_arrays(pair)
    shift = np.linalg.norm(used_uv - clicks, axis=1)
    names = np.array(["left", "right"])[view]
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
    force: bool = False,
    write_report_html: bool = True,
    log: Log | None = None,
    on_stage: Callable[[str, float], None] | None = None,
) -> RunResult:
    """Run the whole pipeline on ``pair_folder`` and write ``out``.

    ``log`` receives warnings as text, ``on_stage`` the name and duration (s)
    of each stage as it ends (of :data:`STAGES`). Raises a
    :class:`~stereo.errors.StereoError` for any bad input, before anything is
    written; ``out`` appears complete or not at all.
    """
    say = log or (lambda _msg: None)
    stage_done = on_stage or (lambda _name, _seconds: None)
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = round(now - clock, 4)
        stage_done(name, timings[name])
        clock = now

    check_output_dir(out, force)
    pair = read_pair(pair_folder, views=("left", "right"))
    config = effective_config(pair, config_path)
    lap("read")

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
    kept = pts.keep
    if kept.sum() < 3:
        raise InputError(f"{pair.folder}: no world points survive the filters; check the ground control points")
    lap("triangulation")

    resolution = config.dem.resolution or pair.dem_resolution
    if resolution is None:
        resolution = float(np.median(ground_sample_distance(o.A1, pts.xyz[kept][:: max(1, kept.sum() // 5000)])))
    dem = make_dem(pts.xyz[kept], resolution, error=pts.ray_error[kept], fill_max_px=config.dem.fill_max_px,
                   smooth_sigma=config.dem.smooth_sigma, epsg=pair.crs_epsg)
    lap("dem")

    P1, P2, H = realisation(o.A1, o.A2)
    counts = {
        **match.counts,
        "triangulated": int(len(pts.xyz)),
        "filtered": pts.removed,
        "points_kept": int(kept.sum()),
        "dem_cells_valid": int(dem.cells_valid),
        "dem_cells_filled": int(dem.cells_filled),
    }
    gcp_table = _gcp_table(pair, o, uv)
    residuals = {
        "gcp_rms_px": float(np.sqrt(np.mean(o.gcp_residual_px**2))),
        "gcp_rms_m": float(np.sqrt(np.mean(o.gcp_residual_m**2))),
        "gcp_rms_linear_px": float(np.sqrt(np.mean(o.gcp_residual_linear_px**2))),
        "bundle_rms_px": o.bundle_cost_px,
        "ray_error_median_m": float(np.median(pts.ray_error[kept])),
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
    with atomic_output_dir(out, force) as tmp:
        write_layers(tmp, dem)
        write_ply(tmp / "points.ply", pts.xyz[kept], score=match.score[kept].astype(np.float32),
                  ray_error=pts.ray_error[kept].astype(np.float32))
        _write_matches(tmp / "matches.csv", match)
        (tmp / "geometry.json").write_text(json.dumps(geometry, indent=1))
        lap("write")
        if write_report_html:
            from stereo.report import write_report

            write_report(
                tmp / "report.html", image1=pair.left.data, image2=pair.right.data,
                accepted_uv1=match.uv1, accepted_uv2=match.uv2, rejected_uv1=match.rejected_uv1,
                rejected_reason=match.rejected_reason, M_I=match.M_I, Q=match.Q, dem=dem.dem, grid=dem.grid,
                gcp_table=gcp_table, counts=counts, timings=timings, title=f"stereo run: {pair.folder.name}",
            )
            lap("report")
        timings["total"] = round(sum(v for k, v in timings.items() if "." not in k), 4)
        report["timings_s"] = timings
        (tmp / "report.json").write_text(json.dumps(report, indent=1))
    return RunResult(pair, config, match, o, pts, dem, report)


def _write_matches(path: Path, match: MatchResult) -> None:
    table = np.column_stack([match.uv1, match.uv2, match.score])
    np.savetxt(path, table, fmt=["%.3f", "%.3f", "%.3f", "%.3f", "%.4f"], delimiter=",",
               header="u_left,v_left,u_right,v_right,score", comments="")
