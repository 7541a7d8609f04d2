"""The report's figures, each an inline SVG (:mod:`stereo.report.svg`).

Owns :class:`Photo` (one of the pair's images as every figure over it draws
it; :func:`photos`, :func:`photo_defs`), :func:`matches_figure` (accepted
and rejected matches over both images, as figure 1 of 002),
:func:`epipolar_figure` (corresponding epipolar lines in both images),
:func:`gcp_figure` (the GCPs and their residual vectors),
:func:`relief_figure` (the DEM as shaded relief), :func:`layers_figure`
(maps of the error, count and filled layers), :func:`histogram_figure`
(the elevations) and the geometry they share (:func:`clip_line`,
:func:`epipolar_samples`).

Each photograph is shrunk, stretched and encoded once, as a grey JPEG, and
every figure over it draws it by reference (``<use>``): the three figures
over the pair cost one background each, in build time and in the page's
size. The points, lines and vectors drawn over it are vector.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from stereo.dem.layers import FILL_POINTS_ONLY, INTERPOLATED
from stereo.io.geotiff import GeoGrid
from stereo.report import svg
from stereo.report.raster import (
    apply_lut,
    colour_lut,
    decimate,
    display_image,
    encode,
    hillshade,
    nearest_filled,
    soft_light,
)

__all__ = ["Photo", "clip_line", "epipolar_figure", "epipolar_samples", "gcp_figure", "histogram_figure",
           "layers_figure", "matches_figure", "photo_defs", "photos", "relief_figure"]

# Panel sizes (longest side, pixels): two photographs or the relief fill the page's 1250 px with
# their axes; three layer maps share it.
PHOTO_PANEL_PX = 560
RELIEF_PANEL_PX = 560
LAYER_PANEL_PX = 330
HISTOGRAM_PANEL = (620.0, 200.0)

MAX_DRAWN_POINTS = 3000  # per point set; a random subsample beyond
ACCEPTED_COLOUR = "#2ca02c"
# Rejection reasons in shades of red and orange, in order of first use.
REJECTED_COLOURS = ("#d62728", "#ff7f0e", "#e377c2", "#8c1c13", "#bcbd22", "#ff9896")
GCP_COLOUR = "#00d5ff"  # bright on grey images, apart from the blunders' red
LINE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")
MEASURED_COLOUR, FILLED_COLOUR, FILL_POINTS_COLOUR = (140, 140, 140), (255, 159, 28), (77, 175, 255)
HISTOGRAM_COLOUR = "#6b8e23"

# Cells without an elevation on the maps: a colour that no terrain colour is near.
NO_DATA_RGB = (214, 45, 200)
NO_DATA_COLOUR = svg.hex_colour(NO_DATA_RGB)


@dataclass(frozen=True)
class Photo:
    """One of the pair's images as the figures draw it.

    ``jpeg`` is :func:`~stereo.report.raster.display_image` of it, encoded
    once; :meth:`symbol` defines it on the page (:func:`photo_defs`) and
    :meth:`draw` draws it by reference in a frame of :meth:`frame`, in
    the image's own pixel coordinates ``shape`` ``(H, W)``.
    """

    ident: str
    shape: tuple[int, int]
    raster_shape: tuple[int, int]
    jpeg: bytes

    def frame(self) -> svg.Frame:
        return svg.Frame.of_image(self.shape, PHOTO_PANEL_PX)

    def symbol(self) -> str:
        h, w = self.raster_shape
        return (f'<symbol id="{self.ident}" viewBox="0 0 {w} {h}" preserveAspectRatio="none">'
                f"{svg.raster(self.jpeg, w, h)}</symbol>")

    def draw(self, frame: svg.Frame) -> str:
        return f'<use href="#{self.ident}" width="{frame.width:.1f}" height="{frame.height:.1f}"/>'


def photos(image1, image2) -> tuple[Photo, Photo]:
    """The pair's two images as :class:`Photo` ``photo-first`` and
    ``photo-second``."""
    out = []
    for ident, image in (("photo-first", image1), ("photo-second", image2)):
        shown = display_image(image)
        grey = np.round(255 * shown).astype(np.uint8)
        out.append(Photo(ident, tuple(np.shape(image)[:2]), grey.shape, encode(grey)))
    return out[0], out[1]


def photo_defs(shown: Sequence[Photo]) -> str:
    """A hidden ``<svg>`` defining ``shown`` for the figures that draw them;
    the page holds it once, before them."""
    symbols = "".join(p.symbol() for p in shown)
    return f'<svg width="0" height="0" style="position:absolute" aria-hidden="true"><defs>{symbols}</defs></svg>'


def _photo_panel(photo: Photo, title: str, content: str = "", legend=()) -> svg.Panel:
    return svg.Panel(photo.frame(), photo.draw(photo.frame()) + content, title, "u (px)", "v (px)", tuple(legend))


def _subsample(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, k, replace=False)) if n > k else np.arange(n)


def matches_figure(photo1: Photo, photo2: Photo, accepted_uv1, accepted_uv2, rejected_uv1, rejected_reason,
                   max_points: int = MAX_DRAWN_POINTS, seed: int = 0) -> str:
    """Both images with the accepted matches in green (``uv1`` on the first,
    ``uv2`` on the second) and the rejected grid points of the first image
    coloured by reason, as figure 1 of 002; the legends give each set's
    size. At most ``max_points`` of each set are drawn (a seeded random
    subsample)."""
    rng = np.random.default_rng(seed)
    f1, f2 = photo1.frame(), photo2.frame()
    uv1, uv2 = np.asarray(accepted_uv1, float).reshape(-1, 2), np.asarray(accepted_uv2, float).reshape(-1, 2)
    keep = _subsample(len(uv1), max_points, rng)
    accepted = ("dot", ACCEPTED_COLOUR, f"accepted ({len(uv1):,})")
    first, legend = [svg.dots(f1.px(uv1[keep]), ACCEPTED_COLOUR)], [accepted]
    rejected = np.asarray(rejected_uv1, float).reshape(-1, 2)
    reasons = np.asarray(rejected_reason, dtype=str)
    names, first_use = np.unique(reasons, return_index=True)
    for i, name in enumerate(names[np.argsort(first_use)]):
        which = np.flatnonzero(reasons == name)
        colour = REJECTED_COLOURS[i % len(REJECTED_COLOURS)]
        first.append(svg.dots(f1.px(rejected[which[_subsample(len(which), max_points, rng)]]), colour))
        legend.append(("dot", colour, f"{name.replace('_', ' ')} ({len(which):,})"))
    panels = (_photo_panel(photo1, "first image", "".join(first), legend),
              _photo_panel(photo2, "second image", svg.dots(f2.px(uv2[keep]), ACCEPTED_COLOUR), [accepted]))
    return svg.figure(panels, "accepted and rejected matches", "matches")


def clip_line(line, width: int, height: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The two ends of the line ``(a, b, c)`` (``a u + b v + c = 0``) inside
    an image of ``width`` x ``height`` pixels (edges at ``-0.5`` and
    ``size - 0.5``), or ``None`` if the line misses the image."""
    a, b, c = (float(x) for x in line)
    u0, u1, v0, v1 = -0.5, width - 0.5, -0.5, height - 0.5
    ends = []
    if b != 0:
        ends += [(u, -(a * u + c) / b) for u in (u0, u1)]
    if a != 0:
        ends += [(-(b * v + c) / a, v) for v in (v0, v1)]
    tol = 1e-9 * max(width, height)
    inside = [np.array(p) for p in ends if u0 - tol <= p[0] <= u1 + tol and v0 - tol <= p[1] <= v1 + tol]
    if len(inside) < 2:
        return None
    pairs = [(p, q) for i, p in enumerate(inside) for q in inside[i + 1:]]
    p, q = max(pairs, key=lambda pq: float(np.sum((pq[0] - pq[1]) ** 2)))
    return (p, q) if np.any(p != q) else None


def epipolar_samples(uv1, shape: tuple[int, int], n: int = 8) -> np.ndarray:
    """Up to ``n`` points of ``uv1`` spread over the image: the ones nearest
    a 4 x (n / 4) lattice over their bounding box. With no points, the
    lattice over the image itself (inset by a tenth)."""
    cols = 4
    rows = max(1, math.ceil(n / cols))
    h, w = shape
    pts = np.asarray(uv1, dtype=float).reshape(-1, 2)
    if len(pts):
        lo, hi = pts.min(axis=0), pts.max(axis=0)
    else:
        lo, hi = np.array([0.1 * w, 0.1 * h]), np.array([0.9 * w, 0.9 * h])
    fu = (np.arange(cols) + 0.5) / cols
    fv = (np.arange(rows) + 0.5) / rows
    targets = lo + (hi - lo) * np.column_stack([np.tile(fu, rows), np.repeat(fv, cols)])[:n]
    if not len(pts):
        return targets
    nearest = np.argmin((pts[:, 0] - targets[:, :1]) ** 2 + (pts[:, 1] - targets[:, 1:]) ** 2, axis=1)
    return pts[np.unique(nearest)]


def _crosses(xy: np.ndarray, colour: str, half: float = 6.0) -> str:
    """``+`` marks at the ``(N, 2)`` pixel positions ``xy``."""
    dx, dy = np.array([half, 0.0]), np.array([0.0, half])
    return svg.segments(np.concatenate([xy - dx, xy - dy]), np.concatenate([xy + dx, xy + dy]), colour, 2.0)


def epipolar_figure(photo1: Photo, photo2: Photo, Q, M_I, uv1=None, n: int = 8) -> str:
    """Corresponding epipolar lines drawn in both images.

    For points ``u`` spread over the first image (:func:`epipolar_samples` of
    ``uv1``): in the second image the epipolar line ``Q u`` (002 section 1:
    ``u'^T Q u = 0``) and the point ``u' = M_I u`` (002 eq. (1)), in the
    first image the line ``Q^T u'``. The lines pass through ``u'`` and ``u``
    when ``M_I`` is compatible with ``Q`` (``M_I^T Q`` skew-symmetric, 002
    eqs. (10)-(11)), so the figure shows that too. Each pair in its own
    colour.
    """
    samples = epipolar_samples(np.empty((0, 2)) if uv1 is None else uv1, photo1.shape, n)
    u = np.column_stack([samples, np.ones(len(samples))])
    u2 = u @ M_I.T
    lines2 = u @ Q.T
    lines1 = u2 @ Q
    drawn: list[list[str]] = [[], []]
    for i in range(len(u)):
        colour = LINE_COLOURS[i % len(LINE_COLOURS)]
        for k, (photo, line, point) in enumerate(((photo1, lines1[i], u[i]), (photo2, lines2[i], u2[i]))):
            frame = photo.frame()
            seg = clip_line(line, photo.shape[1], photo.shape[0])
            if seg is not None:
                drawn[k].append(svg.segments(frame.px(seg[0]), frame.px(seg[1]), colour, 1.5))
            if abs(point[2]) > 1e-12:
                drawn[k].append(_crosses(frame.px(point[:2] / point[2]), colour))
    panels = (_photo_panel(photo1, "first image: lines Q^T u' through u", "".join(drawn[0])),
              _photo_panel(photo2, "second image: lines Q u through u' = M_I u", "".join(drawn[1])))
    return svg.figure(panels, "epipolar lines in both images", "epipolar")


def _arrow_marker(ident: str, colour: str) -> str:
    return (f'<marker id="{ident}" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="6" markerHeight="6" '
            f'orient="auto"><path d="M0 0L10 5L0 10z" fill="{colour}"/></marker>')


def gcp_figure(photo1: Photo, photo2: Photo, gcp_table: Sequence[Mapping[str, Any]],
               names=("left", "right")) -> str:
    """Where the GCPs were clicked in both images, with their residual vectors
    (from the observation to its projection by the refined cameras) drawn
    enlarged by one factor, stated in the titles and legends, so that the
    longest spans about a tenth of the image; blunders in red. Rows of a
    third image are not drawn."""
    rows = [r for r in gcp_table if all(k in r for k in ("image", "u", "v", "du_px", "dv_px"))]
    longest = max((math.hypot(r["du_px"], r["dv_px"]) for r in rows), default=0.0)
    width = max(photo1.shape[1], photo2.shape[1])
    factor = max(1.0, 0.1 * width / longest) if longest > 0 else 1.0
    colours = (GCP_COLOUR, REJECTED_COLOURS[0])
    markers = "".join(_arrow_marker(f"gcp-arrow-{k}", c) for k, c in enumerate(colours))
    panels = []
    for photo, name in zip((photo1, photo2), names):
        frame = photo.frame()
        mine = [r for r in rows if r["image"] == name]
        uv = frame.px([(r["u"], r["v"]) for r in mine])
        tip = frame.px([(r["u"] + factor * r["du_px"], r["v"] + factor * r["dv_px"]) for r in mine])
        blunder = np.array([bool(r.get("blunder")) for r in mine], dtype=bool)
        content = []
        for k, colour in enumerate(colours):
            which = blunder if k else ~blunder
            content.append(svg.dots(uv[which], colour, 7.0))
            content += [f'<line x1="{a[0]:.1f}" y1="{a[1]:.1f}" x2="{b[0]:.1f}" y2="{b[1]:.1f}" stroke="{colour}" '
                        f'stroke-width="1.8" marker-end="url(#gcp-arrow-{k})"/>' for a, b in zip(uv[which], tip[which])]
        content += [svg.text(p[0] + 5, p[1] - 5, str(r["id"]), 13, "start", colour=colours[bool(r.get("blunder"))],
                             extra=' stroke="black" stroke-width="2.5" paint-order="stroke"')
                    for p, r in zip(uv, mine)]
        legend = [("line", GCP_COLOUR, f"GCP, residual x {factor:.3g}")]
        if blunder.any():
            legend.append(("line", REJECTED_COLOURS[0], "blunder"))
        panels.append(_photo_panel(photo, f"{name} image: GCP residuals x {factor:.3g}", "".join(content), legend))
    return svg.figure(panels, "GCP positions and residual vectors", "gcp", markers)


def _map_frame(grid: GeoGrid, longest: float) -> svg.Frame:
    """A frame of ``grid`` in easting and northing."""
    return svg.Frame(*svg.fit(grid.shape, longest), (grid.x_min, grid.x_max), (grid.y_max, grid.y_min))


def _map_panel(grid: GeoGrid, longest: float, image: np.ndarray, kind: str, title: str = "", legend=(),
               colourbar: svg.ColourBar | None = None) -> svg.Panel:
    """A panel of the ``(H, W, 3)`` uint8 map ``image`` over ``grid``, axes in easting and northing."""
    frame = _map_frame(grid, longest)
    content = svg.raster(encode(image, kind), frame.width, frame.height, pixelated=True)
    return svg.Panel(frame, content, title, "easting (m)", "northing (m)", tuple(legend), colourbar)


def relief_figure(dem, grid: GeoGrid) -> str:
    """The DEM as shaded relief (hillshade, sun from the north-west at 45
    degrees, soft-light blended with the terrain colour map over the 2nd-98th
    elevation percentiles), axes in easting and northing, a colour bar in
    metres. NaN cells show :data:`NO_DATA_COLOUR`. Large grids are decimated to
    at most :data:`~stereo.report.raster.MAX_DISPLAY_PX` cells a side."""
    d, step = decimate(dem)
    valid = np.isfinite(d)
    lo, hi = np.percentile(d[valid], [2.0, 98.0])
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    lut = colour_lut("terrain")
    cell = grid.resolution * step
    filled = nearest_filled(d)
    rgb = apply_lut(filled, lo, hi, lut) / 255.0
    if min(filled.shape) >= 2:  # else no slope to shade
        # Gentle terrain shades flat at true scale: exaggerate (at most 10
        # times) until the steeper slopes (90th percentile) reach 45 degrees.
        steep = float(np.percentile(np.hypot(*np.gradient(filled, cell))[valid], 90.0))
        exaggeration = float(np.clip(1.0 / steep, 1.0, 10.0)) if steep > 0 else 1.0
        rgb = soft_light(rgb, hillshade(filled, cell, exaggeration))
    image = np.round(255 * np.clip(rgb, 0.0, 1.0)).astype(np.uint8)
    image[~valid] = NO_DATA_RGB
    legend = [("box", NO_DATA_COLOUR, "no elevation")] if not valid.all() else []
    panel = _map_panel(grid, RELIEF_PANEL_PX, image, "jpeg", legend=legend,
                       colourbar=svg.ColourBar(lut, float(lo), float(hi), "elevation (m)"))
    return svg.figure([panel], "shaded relief of the DEM", "relief")


def layers_figure(dem, count, error, filled, grid: GeoGrid) -> str:
    """The DEM's quality layers as three maps on its grid, axes in easting
    and northing: the predicted height uncertainty (``dem_error.tif``, 1
    sigma, colour bar in metres up to its 98th percentile), the points per
    cell and the filled cells (and those of a pair's fill points alone,
    :data:`~stereo.dem.layers.FILL_POINTS_ONLY`); cells without an elevation show
    :data:`NO_DATA_COLOUR`. Large grids are decimated as in
    :func:`relief_figure`, to the maps' smaller panels."""
    d, step = decimate(dem, LAYER_PANEL_PX)
    valid = np.isfinite(d)
    sigma = np.asarray(error, dtype=np.float64)[::step, ::step]
    points = np.asarray(count, dtype=np.float64)[::step, ::step]
    kind = np.asarray(filled)[::step, ::step]
    finite = sigma[valid & np.isfinite(sigma)]
    top = max(float(np.percentile(finite, 98.0)) if finite.size else 1.0, 1e-6)
    most = max(int(np.max(points[valid])) if valid.any() else 0, 1)
    hole = ("box", NO_DATA_COLOUR, "no elevation")
    holes = [hole] if not valid.all() else []
    magma, viridis = colour_lut("magma"), colour_lut("viridis")
    categories = np.select([kind[..., None] == INTERPOLATED, kind[..., None] == FILL_POINTS_ONLY],
                           [np.uint8(FILLED_COLOUR), np.uint8(FILL_POINTS_COLOUR)], np.uint8(MEASURED_COLOUR))
    maps = [(apply_lut(sigma, 0.0, top, magma), "jpeg", "predicted height uncertainty (1 sigma)", holes,
             svg.ColourBar(magma, 0.0, top, "sigma (m)")),
            (apply_lut(points, 0.0, most, viridis), "jpeg", "points per cell", holes,
             svg.ColourBar(viridis, 0.0, float(most), "points", integer=True)),
            (categories, "png", "measured and filled cells",
             [("box", svg.hex_colour(MEASURED_COLOUR), "measured"), ("box", svg.hex_colour(FILLED_COLOUR), "filled"),
              *([("box", svg.hex_colour(FILL_POINTS_COLOUR), "fill points only")]
                if np.any(kind == FILL_POINTS_ONLY) else []), hole], None)]
    panels = []
    for image, kind, title, legend, bar in maps:
        image[~valid] = NO_DATA_RGB
        panels.append(_map_panel(grid, LAYER_PANEL_PX, image, kind, title, legend, bar))
    return svg.figure(panels, "maps of the error, count and filled layers", "layers")


def histogram_figure(dem) -> str:
    """Histogram of the DEM's finite elevations."""
    z = np.asarray(dem, dtype=np.float64)
    z = z[np.isfinite(z)]
    cells, edges = np.histogram(z, bins=min(100, max(10, int(np.sqrt(z.size)))))
    pad = 0.02 * (edges[-1] - edges[0])
    frame = svg.Frame(*HISTOGRAM_PANEL, (edges[0] - pad, edges[-1] + pad), (1.05 * max(int(cells.max()), 1), 0.0))
    # The bars' outline: up and along each bin, from the axis back to the axis.
    x = np.concatenate([[edges[0]], np.repeat(edges, 2)[1:-1], [edges[-1]]])
    y = np.concatenate([[0.0], np.repeat(cells, 2), [0.0]])
    outline = svg.pairs(frame.px(np.column_stack([x, y])), "L{} {}")
    bars = f'<path d="M{outline[1:]}z" fill="{HISTOGRAM_COLOUR}"/>'
    return svg.figure([svg.Panel(frame, bars, "", "elevation (m)", "cells")], "histogram of the DEM elevations",
                      "histogram")
