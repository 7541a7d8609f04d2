"""The self-contained HTML report of a run.

Owns :func:`write_report`: one ``report.html`` of a :class:`ReportContent`,
with the figures of :mod:`stereo.report.figures` inline as SVG (their
photographs and maps JPEG or PNG data URIs: no other file), the ground
control residuals, the counts and the timings.
"""

from __future__ import annotations

import html
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from os import PathLike
from typing import TYPE_CHECKING, Any

import numpy as np

from stereo import __version__
from stereo.errors import InputError
from stereo.geometry.checks import as_matrix, as_points
from stereo.io.atomic import atomic_write_text
from stereo.io.geotiff import GeoGrid
from stereo.report import figures
from stereo.timing import stage_seconds

if TYPE_CHECKING:
    from stereo.dem import DemProduct
    from stereo.match.pipeline import MatchResult

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1250px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.15em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 2px 8px; text-align: right; }
th { background: #f0f0f0; } td.key { text-align: left; }
tr.blunder td { color: #b00000; background: #fde8e8; font-weight: bold; }
svg.figure { display: block; max-width: 100%; height: auto; margin: 0.5em 0; }
p.note { color: #555; font-size: 0.9em; } ul.warnings { color: #b05000; }
div.verdict { padding: 0.6em 1em; border-radius: 4px; margin: 0.8em 0; }
div.suspect { background: #fff1d6; border: 2px solid #d08000; }
div.failed { background: #fde8e8; border: 2px solid #b00000; }
"""


def _format(value: Any, grouping: bool = True) -> str:
    """A table cell: integers with thousands separators when ``grouping``
    (counts, not identifiers), floats to three decimals (coordinates of
    10 km and more to the centimetre), booleans as yes/no."""
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, numbers.Integral):
        return f"{int(value):,}" if grouping else str(int(value))
    if isinstance(value, numbers.Real):
        v = float(value)
        if not math.isfinite(v):
            return "" if math.isnan(v) else str(v)
        if abs(v) >= 1e4:
            return f"{v:.2f}"  # world coordinates to the centimetre
        return f"{v:.3f}" if v == 0 or abs(v) >= 1e-3 else f"{v:.3g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(_format(v, grouping) for v in value)
    return str(value)


def _flatten(mapping: Mapping[str, Any], prefix: str = "") -> list[tuple[str, object]]:
    """``(dotted key, value)`` rows of a nested mapping."""
    rows = []
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            rows += _flatten(value, name + ".")
        else:
            rows.append((name, value))
    return rows


def _key_value_table(rows: Sequence[tuple[str, object]], header: tuple[str, str]) -> str:
    body = "".join(f'<tr><td class="key">{html.escape(k)}</td><td>{html.escape(_format(v))}</td></tr>' for k, v in rows)
    return f"<table><tr><th>{html.escape(header[0])}</th><th>{html.escape(header[1])}</th></tr>{body}</table>"


def gcp_table_html(gcp_table: Sequence[Mapping[str, Any]]) -> str:
    """The ground control residuals as a table: one column per key (in
    order of first appearance), rows whose ``blunder`` is true in red."""
    rows = list(gcp_table)
    if not rows:
        return '<p class="note">No ground control points.</p>'
    keys = list(dict.fromkeys(k for row in rows for k in row))
    head = "".join(f"<th>{html.escape(str(k))}</th>" for k in keys)
    body = []
    for row in rows:
        cls = ' class="blunder"' if row.get("blunder") else ""
        cells = "".join(
            ('<td class="key">' if i == 0 else "<td>") + (html.escape(_format(row[k], False)) if k in row else "")
            + "</td>"
            for i, k in enumerate(keys)
        )
        body.append(f"<tr{cls}>{cells}</tr>")
    flagged = sum(bool(row.get("blunder")) for row in rows)
    note = f'<p class="note">{flagged} of {len(rows)} observations flagged as blunders (red).</p>' if flagged else ""
    return f"<table><tr>{head}</tr>{''.join(body)}</table>{note}"


def _warnings_html(warnings: Sequence[str]) -> str:
    items = "".join(f"<li>{html.escape(str(w))}</li>" for w in warnings)
    return f'<h2>Warnings</h2><ul class="warnings">{items}</ul>' if items else ""


def verdict_banner_html(quality: Mapping[str, Any] | None) -> str:
    """A coloured banner with report.json's ``quality`` verdict and its
    reasons, for a ``suspect`` or ``failed`` run; empty for a good one."""
    if not quality or quality.get("verdict") not in ("suspect", "failed"):
        return ""
    verdict = str(quality["verdict"])
    trust = "do not trust the elevation model" if verdict == "failed" else "check the elevation model"
    items = "".join(f"<li>{html.escape(str(r))}</li>" for r in quality.get("reasons", ()))
    return (f'<div class="verdict {verdict}"><strong>Quality: {verdict}</strong> ({trust}; the figures are '
            f"report.json's quality block)<ul>{items}</ul></div>")


def _image(image: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim not in (2, 3) or min(arr.shape[:2]) < 1:
        raise InputError(f"write_report: {name}: expected a 2-D image (or H x W x C), got shape {arr.shape}")
    return arr


def _timing_rows(timings: Mapping[str, Any]) -> list[tuple[str, object]]:
    rows = _flatten(timings)
    if "total" not in timings:
        rows.append(("total (sum of stages)", sum(stage_seconds(timings))))
    return rows


def _dem_section(dem: np.ndarray, grid: GeoGrid, layers: tuple | None = None) -> str:
    valid = np.isfinite(dem)
    info = [
        ("size (cells)", f"{grid.width} x {grid.height}"),
        ("resolution (m)", grid.resolution),
        ("CRS", f"EPSG:{grid.epsg}" if grid.epsg is not None else "local metric frame"),
        ("extent x (m)", f"{grid.x_min:.2f} .. {grid.x_max:.2f}"),
        ("extent y (m)", f"{grid.y_min:.2f} .. {grid.y_max:.2f}"),
        ("cells with elevation", f"{int(valid.sum()):,} ({100.0 * valid.mean():.1f} %)"),
    ]
    if not valid.any():
        return (_key_value_table(info, ("grid", "")) +
                '<p class="note"><strong>no elevation</strong>: the DEM has no valid cell.</p>')
    z = dem[valid]
    info.append(("elevation (m)", f"min {z.min():.2f}, median {np.median(z):.2f}, max {z.max():.2f}"))
    maps = ""
    if layers is not None:
        maps = ("<h3>Quality layers</h3>"
                '<p class="note">dem_error.tif (the predicted 1-sigma height uncertainty of each cell), '
                "dem_count.tif and dem_filled.tif.</p>"
                + figures.layers_figure(dem, *layers, grid))
    return (_key_value_table(info, ("grid", "")) + figures.relief_figure(dem, grid) + maps +
            "<h3>Height histogram</h3>" + figures.histogram_figure(dem))


def _layers(layers: tuple | None, grid: GeoGrid) -> tuple | None:
    """The count, error and filled layers as arrays on ``grid``, checked."""
    if layers is None:
        return None
    arrays = tuple(np.asarray(a) for a in layers)
    if len(arrays) != 3 or any(a.shape != grid.shape for a in arrays):
        raise InputError(f"write_report: layers: expected three arrays of the grid's shape {grid.shape}, got "
                         f"{[a.shape for a in arrays]}")
    return arrays


def _gcp_map(photos: tuple[figures.Photo, figures.Photo], gcp_table: Sequence[Mapping[str, Any]]) -> str:
    """The GCPs on both images with their residual vectors, when the table has their positions."""
    if not any("du_px" in row for row in gcp_table):
        return ""
    return figures.gcp_figure(*photos, gcp_table)


def summary_html(c: ReportContent, dem: np.ndarray) -> str:
    """The figures a reader wants first: the verdict, how much of the DEM is
    measured, filled or empty, the GCP residuals, the share of the overlap
    matched, Q's figures (the tie points' distances to its lines, its
    stability on halves of the matches) and the run's time."""
    rows: list[tuple[str, object]] = []
    if c.quality:
        rows.append(("self-check verdict", c.quality.get("verdict", "")))
    cells = dem.size
    counts = c.counts if isinstance(c.counts, Mapping) else {}
    filled, by_fill_points = int(counts.get("dem_cells_filled", 0)), int(counts.get("dem_cells_fill_points", 0))
    valid = int(np.count_nonzero(np.isfinite(dem)))
    if cells:
        rows += [("DEM cells measured", f"{100 * (valid - filled) / cells:.1f} %"),
                 *([("of them by fill points alone", f"{100 * by_fill_points / cells:.1f} %")]
                   if by_fill_points else []),
                 ("DEM cells filled", f"{100 * filled / cells:.1f} %"),
                 ("DEM cells empty", f"{100 * (cells - valid) / cells:.1f} %")]
    for key, unit in (("residual_px", "px"), ("residual_m", "m")):
        values = [float(row[key]) for row in c.gcp_table if key in row]
        if values:
            rows.append((f"GCP RMS residual ({unit})", f"{math.sqrt(sum(v * v for v in values) / len(values)):.3f}"))
    rows.append(("accepted matches", f"{len(np.asarray(c.accepted_uv1)):,}"))
    figures_ = c.quality.get("figures", {}) if c.quality else {}
    for key, label, fmt in (("matched_share", "overlap matched", "{:.1%}"),
                            ("tiepoint_median_px", "tie points from their epipolar lines, median (px)", "{:.2f}"),
                            ("q_halves_rms_px", "Q refitted on halves, RMS change (px)", "{:.3f}")):
        if isinstance(figures_.get(key), (int, float)):
            rows.append((label, fmt.format(float(figures_[key]))))
    if isinstance(c.timings, Mapping):
        stages = stage_seconds(c.timings)
        if "total" in c.timings:
            rows.append(("total time (s)", f"{float(c.timings['total']):.1f}"))
        elif stages:
            rows.append(("time before this report (s)", f"{sum(stages):.1f}"))
    return "<h2>Summary</h2>" + _key_value_table(rows, ("figure", "value"))


@dataclass(frozen=True)
class ReportContent:
    """What a run's ``report.html`` shows (:func:`write_report`).

    Attributes
    ----------
    image1, image2 : (H, W) arrays
        The two images, any range (shown between their 1st and 99th
        percentiles, shrunk to at most
        :data:`~stereo.report.raster.MAX_DISPLAY_PX` a side).
    accepted_uv1, accepted_uv2 : (N, 2) arrays
        The accepted matches.
    rejected_uv1 : (K, 2) array
        Rejected grid points of the first image, with ``rejected_reason``
        (K,) their reasons (strings).
    M_I, Q : (3, 3) arrays
        ``u' ~ M_I u`` and ``u'^T Q u = 0``.
    dem : (height, width) array
        Elevations on ``grid`` (NaN no data; all NaN is reported as "no
        elevation").
    grid : GeoGrid
    gcp_table : list of dict
        One row per ground control observation (``id``, ``image``,
        ``residual_px``, ``residual_m``, ``blunder`` or whatever keys are
        present); ``blunder`` rows are flagged in red.
    counts, timings : dict
        Nested mappings shown as tables (timings in seconds).
    title : str
    warnings : sequence of str
        Notes of the run (e.g. ``MatchResult.warnings``), listed at the top.
    quality : mapping, optional
        report.json's ``quality`` block (``verdict``, ``reasons``); a
        ``suspect`` or ``failed`` verdict is a banner above everything.
    layers : tuple of three (height, width) arrays, optional
        The DEM's ``count``, ``error`` and ``filled`` layers, drawn as maps
        below the shaded relief.
    """

    image1: np.ndarray
    image2: np.ndarray
    accepted_uv1: np.ndarray
    accepted_uv2: np.ndarray
    rejected_uv1: np.ndarray
    rejected_reason: np.ndarray
    M_I: np.ndarray
    Q: np.ndarray
    dem: np.ndarray
    grid: GeoGrid
    gcp_table: Sequence[Mapping[str, Any]]
    counts: Mapping[str, Any]
    timings: Mapping[str, Any]
    title: str = "stereo run"
    warnings: Sequence[str] = ()
    quality: Mapping[str, Any] | None = None
    layers: tuple | None = None

    @classmethod
    def from_run(cls, image1: np.ndarray, image2: np.ndarray, match: MatchResult, dem: DemProduct,
                 report: Mapping[str, Any], title: str = "stereo run") -> ReportContent:
        """The content of a run's report: its two images, their matching
        ``match``, the elevation model ``dem`` and the GCP table, counts and
        timings of report.json's dict ``report`` (``gcps``, ``counts``,
        ``timings_s``, and ``quality`` when present)."""
        return cls(image1, image2, match.uv1, match.uv2, match.rejected_uv1, match.rejected_reason, match.M_I, match.Q,
                   dem.dem, dem.grid, report["gcps"], report["counts"], report["timings_s"], title,
                   quality=report.get("quality"), layers=(dem.count, dem.error, dem.filled))


def write_report(path: str | PathLike[str], content: ReportContent) -> None:
    """Write a self-contained HTML report of ``content`` to ``path``, the
    ``report.html`` to write (its folder must exist).

    Raises :class:`~stereo.errors.InputError` where the content does not
    fit together (matches of two lengths, a DEM of another shape than its
    grid, an image that is not 2-D).
    """
    c = content
    image1 = _image(c.image1, "image1")
    image2 = _image(c.image2, "image2")
    uv1 = as_points(c.accepted_uv1, "accepted_uv1")
    uv2 = as_points(c.accepted_uv2, "accepted_uv2")
    if len(uv1) != len(uv2):
        raise InputError(f"write_report: accepted_uv1 and accepted_uv2 differ in length: {len(uv1)} and {len(uv2)}")
    rejected = as_points(np.asarray(c.rejected_uv1, dtype=float).reshape(-1, 2), "rejected_uv1")
    reasons = np.asarray(c.rejected_reason, dtype=object).reshape(-1)
    if len(reasons) != len(rejected):
        raise InputError(f"write_report: {len(rejected)} rejected points but {len(reasons)} rejected_reason values")
    M_I = as_matrix(c.M_I, (3, 3), "M_I")
    Q = as_matrix(c.Q, (3, 3), "Q")
    grid = c.grid
    dem = np.asarray(c.dem, dtype=np.float64)
    if dem.shape != grid.shape:
        raise InputError(f"write_report: dem shape {dem.shape} does not match the grid (height, width) {grid.shape}")

    photos = figures.photos(image1, image2)
    title = c.title
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head><body>", figures.photo_defs(photos),
        f"<h1>{html.escape(title)}</h1>", verdict_banner_html(c.quality), summary_html(c, dem),
        (f'<p class="note">stereo {html.escape(__version__)}: {len(uv1):,} accepted matches, '
         f"{len(rejected):,} rejected grid points.</p>"),
        _warnings_html(c.warnings),
        "<h2>Matches</h2>",
        ('<p class="note">Accepted matches in green on both images; grid points of the first image that '
         "found no match, coloured by the reason (as figure 1 of Hartley, Gupta and Chang).</p>"),
        figures.matches_figure(*photos, uv1, uv2, rejected, reasons),
        "<h2>Epipolar geometry</h2>",
        ('<p class="note">Points u of the first image (+) and u\' = M_I u in the second; the epipolar line '
         "Q u in the second image and Q<sup>T</sup> u' in the first, one colour per pair.</p>"),
        figures.epipolar_figure(*photos, Q, M_I, uv1),
        "<h2>Elevation model</h2>", _dem_section(dem, grid, _layers(c.layers, grid)),
        "<h2>Ground control residuals</h2>", _gcp_map(photos, c.gcp_table), gcp_table_html(c.gcp_table),
        "<h2>Counts</h2>", _key_value_table(_flatten(c.counts), ("count", "value")),
        "<h2>Timings</h2>", _key_value_table(_timing_rows(c.timings), ("stage", "seconds")),
        "</body></html>",
    ]
    atomic_write_text(path, "\n".join(parts))
