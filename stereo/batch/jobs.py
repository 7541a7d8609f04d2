"""One job of a batch or a tuning run: one pair into one output folder.

Owns :class:`Job`, :func:`run_job` (what a worker process does: run the
pair, or only collect the record of an output already complete, then score
it), the fingerprint that tells a complete output from one made with
another config or other output options (``stereo run --resolution``,
``--crs``, ``--nodata``; :func:`config_hash`, :func:`output_fingerprint`,
:func:`expected_hash`, :func:`output_state`) and the self-consistency figures that need no truth
(:func:`self_check`). A job never raises: any failure becomes the record's
``status: failed`` with a one-line ``reason``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import socket
import sys
import time
import traceback
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from stereo.config import asdict
from stereo.errors import InputFileError, QualityError, StereoError, first_line
from stereo.eval import RESULT_KEYS, score_dem
from stereo.geometry.residuals import epipolar_distance
from stereo.io.pairfolder import read_pair
from stereo.io.ply import read_ply
from stereo.quality import FAILED
from stereo.robust import nmad
from stereo.run import OutputOptions, effective_config, run_pair

RUN, COLLECT = "run", "collect"
# Output states of :func:`output_state`.
ABSENT, COMPLETE, OTHER_CONFIG, FOREIGN = "absent", "complete", "other config", "foreign"
_EVAL_KEYS = tuple(k for k in RESULT_KEYS if k != "reference")
# The roughness figure: neighbours of a point, and how many points are scored at most.
ROUGHNESS_NEIGHBOURS = 8
ROUGHNESS_MAX_POINTS = 50_000
# Linux reports ru_maxrss in KiB, macOS in bytes.
_RSS_UNIT = 1 if sys.platform == "darwin" else 1024


@dataclass(frozen=True)
class Job:
    """What a worker is asked to do.

    ``kind`` is :data:`RUN` (run the pipeline; ``force`` replaces an output
    made with another config) or :data:`COLLECT` (the output is complete:
    only read its record and score it).
    """

    name: str
    pair: str
    out: str
    config: str | None
    kind: str = RUN
    force: bool = False
    report_html: bool = True
    outputs: OutputOptions = OutputOptions()


def config_hash(config: dict) -> str:
    """A short fingerprint of a config (as the nested dict of ``asdict``)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def output_fingerprint(config: dict, crs_epsg: int | None = None, nodata: float | None = None) -> str:
    """:func:`config_hash` of a run's config (``--resolution`` is its
    ``dem.resolution``), with the output CRS when it is not the pair's and a
    numeric nodata (``--crs``, ``--nodata``) when set; without them, the
    config's own hash, as for outputs made before these options."""
    extra = {key: value for key, value in (("crs_epsg", crs_epsg), ("dem_nodata", nodata)) if value is not None}
    return config_hash({**config, "outputs": extra} if extra else config)


def report_fingerprint(report: dict) -> str:
    """:func:`output_fingerprint` of the run that wrote ``report`` (report.json)."""
    crs = report.get("crs_epsg")
    moved = crs if "working_crs_epsg" in report and crs != report["working_crs_epsg"] else None
    return output_fingerprint(report["config"], moved, report.get("dem_nodata"))


def expected_hash(pair_folder, config_path, outputs: OutputOptions = OutputOptions()) -> str | None:
    """The fingerprint of the run of ``pair_folder`` with ``outputs`` (the
    config file, then the pair's ``pair.yaml``, then ``--resolution``), or
    None when the pair cannot be read (its run will then fail and say why)."""
    try:
        pair = read_pair(pair_folder, views=("left", "right"))
        config = effective_config(pair, config_path)
        if outputs.resolution is not None:
            config = config.replace({"dem.resolution": outputs.resolution}, source="--resolution")
    except StereoError:
        return None
    moved = outputs.epsg if outputs.epsg != pair.crs_epsg else None
    return output_fingerprint(asdict(config), moved, outputs.nodata if math.isfinite(outputs.nodata) else None)


def read_report(out) -> dict | None:
    """``<out>/report.json`` as a dict, or None when absent or unreadable."""
    try:
        report = json.loads((Path(out) / "report.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return report if isinstance(report, dict) and isinstance(report.get("config"), dict) else None


def output_state(out, expected: str | None) -> str:
    """:data:`ABSENT`, :data:`COMPLETE` (``report.json`` made with the
    ``expected`` config), :data:`OTHER_CONFIG` (a run output with another
    config, or an unknown expected config) or :data:`FOREIGN` (a folder
    that is not a run output, which is never replaced)."""
    out = Path(out)
    if not out.exists():
        return ABSENT
    report = read_report(out) if out.is_dir() else None
    if report is None:
        return FOREIGN
    return COMPLETE if expected is not None and report_fingerprint(report) == expected else OTHER_CONFIG


def utc_now() -> str:
    """The time now, UTC, to the second, as ISO 8601 (the records' ``started``, ``finished``)."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def _finite(value):
    return None if isinstance(value, float) and not math.isfinite(value) else value


def point_roughness(xyz: np.ndarray) -> float | None:
    """NMAD (m) of each point's height minus the mean height of its
    :data:`ROUGHNESS_NEIGHBOURS` nearest neighbours in (x, y): the
    point-to-point noise of a reconstruction, high for a noisy matcher, and
    independent of the DEM's cell size and hole filling. At most
    :data:`ROUGHNESS_MAX_POINTS` points (evenly strided) are scored, each
    against all the others. None for too few points.

    Parameters
    ----------
    xyz : (N, 3) array
    """
    xyz = np.asarray(xyz, dtype=float)
    if len(xyz) <= ROUGHNESS_NEIGHBOURS:
        return None
    tree = cKDTree(xyz[:, :2])
    probe = xyz[:: max(1, len(xyz) // ROUGHNESS_MAX_POINTS)]
    _, idx = tree.query(probe[:, :2], k=ROUGHNESS_NEIGHBOURS + 1)  # the nearest is the point itself
    return nmad(probe[:, 2] - xyz[idx[:, 1:], 2].mean(axis=1))


def self_check(out, report: dict) -> dict:
    """Figures of an output that need no truth (self-consistency, not accuracy).

    * ``gcp_rms_m``: RMS residual of the ground control points (m);
    * ``epipolar_rms_px``: RMS symmetric epipolar distance of the accepted
      matches of ``matches.csv`` to ``geometry.json``'s ``Q`` (px);
    * ``lr_agreement_pct``: of the grid points that found a match above the
      least score, the percentage that passed the left-right check;
    * ``roughness_m``: :func:`point_roughness` of ``points.ply``.

    The dense matches are placed on ``Q``'s epipolar lines, so
    ``epipolar_rms_px`` is near zero by construction (the rounding of
    ``matches.csv``): a check of the files, not a figure to rank configs by.
    """
    out = Path(out)
    counts = report.get("counts", {})
    lr_fail = counts.get("rejected", {}).get("left_right_failure", 0)
    accepted = counts.get("accepted", 0)
    figures = {
        "gcp_rms_m": report.get("residuals", {}).get("gcp_rms_m"),
        "epipolar_rms_px": None,
        "lr_agreement_pct": 100.0 * accepted / (accepted + lr_fail) if accepted + lr_fail else None,
        "roughness_m": None,
    }
    Q = np.array(json.loads((out / "geometry.json").read_text(encoding="utf-8"))["Q"], dtype=float)
    matches = np.loadtxt(out / "matches.csv", delimiter=",", skiprows=1, ndmin=2)
    if len(matches):
        d = epipolar_distance(Q, matches[:, 0:2], matches[:, 2:4])
        figures["epipolar_rms_px"] = float(np.sqrt(np.mean(d * d)))
    points = read_ply(out / "points.ply")
    figures["roughness_m"] = point_roughness(np.column_stack([points["x"], points["y"], points["z"]]))
    return {k: _finite(v) for k, v in figures.items()}


def has_truth(pair_folder) -> bool:
    """Whether ``stereo eval`` can score the pair (``truth/dem.tif`` or ``truth/ref_dsm.tif``)."""
    truth = Path(pair_folder) / "truth"
    return (truth / "dem.tif").is_file() or (truth / "ref_dsm.tif").is_file()


def peak_rss_mb() -> float | None:
    """This process's peak resident memory so far (MiB); None where the
    platform does not say (no ``resource`` module)."""
    try:
        import resource
    except ImportError:
        return None
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * _RSS_UNIT / 2**20, 1)


def blank_record(job: Job, status: str = "failed", reason: str | None = None, **fields) -> dict:
    """A record of ``job`` with every key of :func:`run_job` (None where
    unknown), ``status`` and ``reason``, updated with ``fields``."""
    record = {
        "name": job.name, "pair": job.pair, "out": job.out, "status": status, "reason": reason, "traceback": None,
        "kind": job.kind, "started": None, "finished": None, "wall_s": None, "host": None, "pid": None,
        "peak_rss_mb": None, "config_hash": None, "verdict": None, "quality_reasons": None, "timings_s": None,
        "counts": None, "residuals": None, "self_check": None, "eval": None, "eval_note": None,
    }
    record.update(fields)
    return record


def run_job(job: Job) -> dict:
    """Do ``job`` and return its record (JSON-ready).

    Keys: ``name``, ``pair``, ``out``, ``status`` (``"ok"`` or
    ``"failed"``), ``reason`` (one line, or None), ``traceback`` (for a
    failure that is not a :class:`~stereo.errors.StereoError`, i.e. a bug),
    ``kind``, ``started``, ``finished``, ``wall_s``, ``host``, ``pid``,
    ``peak_rss_mb`` (the worker process's peak resident memory so far: an
    upper bound for this job), ``config_hash``, ``verdict`` and
    ``quality_reasons`` (report.json's ``quality``: ``good``, ``suspect``,
    ``failed`` for a run its self-check failed, None for an output made
    before the self-check or a run that stopped earlier), ``timings_s``, ``counts``,
    ``residuals`` (of ``report.json``), ``self_check``
    (:func:`self_check`), ``eval`` (the figures of ``stereo eval`` when the
    pair has truth, else None) and ``eval_note`` (why ``eval`` is None).
    """
    record = blank_record(job, started=utc_now(), host=socket.gethostname(), pid=os.getpid())
    clock = time.perf_counter()
    try:
        if job.kind == RUN:
            o = job.outputs
            # One process a pair: the batch's workers are its parallelism, and a large pair's tiles run in it.
            report = run_pair(job.pair, job.out, job.config, force=job.force, write_report_html=job.report_html,
                              resolution=o.resolution, crs=None if o.epsg is None else f"EPSG:{o.epsg}",
                              nodata=o.nodata, workers=1).report
        else:
            report = read_report(job.out)
            if report is None:
                raise InputFileError(f"{job.out}/report.json: missing or unreadable; run the pair again")
        quality = report.get("quality") or {}
        record.update(status="ok", config_hash=report_fingerprint(report), timings_s=report.get("timings_s"),
                      counts=report.get("counts"), residuals=report.get("residuals"),
                      verdict=quality.get("verdict"), quality_reasons=quality.get("reasons"))
    except QualityError as exc:
        record.update(reason=first_line(exc), verdict=FAILED)
    except StereoError as exc:
        record["reason"] = first_line(exc)
    except Exception as exc:  # noqa: BLE001 -- a bug, not the user's input: keep its traceback in the record
        record.update(reason=f"internal error: {type(exc).__name__}: {first_line(exc)}",
                      traceback=traceback.format_exc())
    if record["status"] == "ok":
        # The output is complete and stays so; a failure to score it is only a note.
        try:
            record["self_check"] = self_check(job.out, report)
            if has_truth(job.pair):
                scores = score_dem(job.pair, job.out)
                record["eval"] = {k: _finite(scores[k]) for k in _EVAL_KEYS}
            else:
                record["eval_note"] = f"{job.pair}: no truth/dem.tif or truth/ref_dsm.tif to score against"
        except Exception as exc:  # noqa: BLE001 -- the record must come back whatever the scoring does
            record["eval_note"] = f"cannot score the output: {type(exc).__name__}: {first_line(exc)}"
    record.update(finished=utc_now(), wall_s=round(time.perf_counter() - clock, 3), peak_rss_mb=peak_rss_mb())
    return record
