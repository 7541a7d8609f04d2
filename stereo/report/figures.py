"""The report's figures, each rendered to PNG bytes.

Owns :func:`matches_figure` (accepted and rejected matches over both images,
as figure 1 of 002), :func:`epipolar_figure` (corresponding epipolar lines
in both images), :func:`relief_figure` (the DEM as shaded relief),
:func:`layers_figure` (maps of the error, count and filled layers),
:func:`histogram_figure` (the elevations) and the helpers they share
(:func:`display_image`, :func:`clip_line`, :func:`epipolar_samples`).

Matplotlib is imported inside the functions and drives an explicit
``Figure`` with an Agg canvas: importing this module neither loads
matplotlib nor touches pyplot's global state, so a run that writes no report
never pays for it.
"""

from __future__ import annotations

import io
import math

import cv2
import numpy as np
from scipy import ndimage

from stereo.io.geotiff import GeoGrid

# 80 dots per inch with type a quarter larger than at 100: the same type in pixels, a
# third fewer pixels to draw and encode (the report's size and build time).
DPI = 80
MAX_DISPLAY_PX = 640  # longest side of an image or DEM as drawn
MAX_DRAWN_POINTS = 3000  # per point set; a random subsample beyond
ACCEPTED_COLOUR = "#2ca02c"
# Rejection reasons in shades of red and orange, in order of first use.
REJECTED_COLOURS = ("#d62728", "#ff7f0e", "#e377c2", "#8c1c13", "#bcbd22", "#ff9896")
GCP_COLOUR = "#00d5ff"  # bright on grey images, apart from the blunders' red
LINE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")

# Cells without an elevation on the shaded-relief map: a colour that no
# terrain colour is near.
NO_DATA_COLOUR = "#d62dc8"


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


# The figures drawn over photographs (and the shaded relief) are stored as
# JPEG: PNG keeps every grain of the images losslessly, which is most of a
# report's size; line art (the histogram) stays PNG.
JPEG_QUALITY = 60


def _jpeg(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="jpeg", dpi=DPI, pil_kwargs={"quality": JPEG_QUALITY})
    return buf.getvalue()


def display_image(image, max_px: int = MAX_DISPLAY_PX) -> np.ndarray:
    """``image`` scaled to ``[0, 1]`` between its 1st and 99th percentiles
    and shrunk (area averaging) so that its longest side is at most
    ``max_px``. A colour ``(H, W, C)`` image is averaged to grey; NaN
    becomes 0."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    scale = max(img.shape) / max_px
    if scale > 1:
        size = (max(1, round(img.shape[1] / scale)), max(1, round(img.shape[0] / scale)))
        img = cv2.resize(np.nan_to_num(img), size, interpolation=cv2.INTER_AREA)
    finite = np.isfinite(img)
    if not finite.any():
        return np.zeros(img.shape, np.float32)
    lo, hi = np.percentile(img[finite], [1.0, 99.0])
    out = (img - lo) / (hi - lo) if hi > lo else img - lo
    return np.clip(np.nan_to_num(out), 0.0, 1.0)


def _side_by_side(image1: np.ndarray, image2: np.ndarray, titles: tuple[str, str]):
    """A figure of the two images side by side: ``(figure, axes, shapes)``."""
    shapes = (np.shape(image1)[:2], np.shape(image2)[:2])
    aspect = max(s[0] / s[1] for s in shapes)
    fig = _figure(12.0, min(9.0, 6.0 * aspect + 1.0))
    axes = fig.subplots(1, 2)
    for ax, image, shape, title in zip(axes, (image1, image2), shapes, titles):
        _show(ax, image, shape, title)
    return fig, axes, shapes


def _show(ax, image, shape: tuple[int, int], title: str) -> None:
    """Draw ``image`` in the pixel coordinates of an image of ``shape``:
    pixel centres at integers, v downwards."""
    h, w = shape
    ax.imshow(display_image(image), cmap="gray", vmin=0.0, vmax=1.0, extent=(-0.5, w - 0.5, h - 0.5, -0.5),
              interpolation="bilinear")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_title(title, fontsize=12)
    ax.set_xlabel("u (px)", fontsize=11)
    ax.set_ylabel("v (px)", fontsize=11)
    ax.tick_params(labelsize=10)


def _subsample(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    return np.sort(rng.choice(n, k, replace=False)) if n > k else np.arange(n)


def matches_figure(image1, image2, accepted_uv1, accepted_uv2, rejected_uv1, rejected_reason,
                   max_points: int = MAX_DRAWN_POINTS, seed: int = 0) -> bytes:
    """Both images with the accepted matches in green (``uv1`` on the first,
    ``uv2`` on the second) and the rejected grid points of the first image
    coloured by reason, as figure 1 of 002. At most ``max_points`` of each
    set are drawn (a seeded random subsample)."""
    rng = np.random.default_rng(seed)
    fig, axes, shapes = _side_by_side(image1, image2, ("first image", "second image"))
    keep = _subsample(len(accepted_uv1), max_points, rng)
    marker = {"s": 3, "linewidths": 0, "rasterized": True}
    label = f"accepted ({len(accepted_uv1):,})"
    axes[0].scatter(accepted_uv1[keep, 0], accepted_uv1[keep, 1], c=ACCEPTED_COLOUR, label=label, **marker)
    axes[1].scatter(accepted_uv2[keep, 0], accepted_uv2[keep, 1], c=ACCEPTED_COLOUR, label=label, **marker)
    reasons = np.asarray(rejected_reason, dtype=str)
    names, first = np.unique(reasons, return_index=True)
    for i, name in enumerate(names[np.argsort(first)]):
        which = np.flatnonzero(reasons == name)
        which = which[_subsample(len(which), max_points, rng)]
        axes[0].scatter(rejected_uv1[which, 0], rejected_uv1[which, 1], c=REJECTED_COLOURS[i % len(REJECTED_COLOURS)],
                        label=f"{name.replace('_', ' ')} ({int((reasons == name).sum()):,})", **marker)
    for ax in axes:
        ax.legend(loc="upper right", fontsize=9, markerscale=3, framealpha=0.8)
    return _jpeg(fig)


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
    nearest = np.argmin(((pts[None, :, :] - targets[:, None, :]) ** 2).sum(axis=2), axis=1)
    return pts[np.unique(nearest)]


def epipolar_figure(image1, image2, Q, M_I, uv1=None, n: int = 8) -> bytes:
    """Corresponding epipolar lines drawn in both images.

    For points ``u`` spread over the first image (:func:`epipolar_samples` of
    ``uv1``): in the second image the epipolar line ``Q u`` (002 section 1:
    ``u'^T Q u = 0``) and the point ``u' = M_I u`` (002 eq. (1)), in the
    first image the line ``Q^T u'``. The lines pass through ``u'`` and ``u``
    when ``M_I`` is compatible with ``Q`` (``M_I^T Q`` skew-symmetric, 002
    eqs. (10)-(11)), so the figure shows that too. Each pair in its own
    colour.
    """
    fig, axes, shapes = _side_by_side(image1, image2, ("first image: lines Q^T u' through u",
                                                       "second image: lines Q u through u' = M_I u"))
    samples = epipolar_samples(np.empty((0, 2)) if uv1 is None else uv1, shapes[0], n)
    u = np.column_stack([samples, np.ones(len(samples))])
    u2 = u @ M_I.T
    lines2 = u @ Q.T
    lines1 = u2 @ Q
    for i in range(len(u)):
        colour = LINE_COLOURS[i % len(LINE_COLOURS)]
        for ax, line, point, (h, w) in ((axes[0], lines1[i], u[i], shapes[0]), (axes[1], lines2[i], u2[i], shapes[1])):
            seg = clip_line(line, w, h)
            if seg is not None:
                ax.plot([seg[0][0], seg[1][0]], [seg[0][1], seg[1][1]], color=colour, linewidth=1.2)
            if abs(point[2]) > 1e-12:
                ax.plot(point[0] / point[2], point[1] / point[2], "+", color=colour, markersize=10, markeredgewidth=2)
    return _jpeg(fig)


def _nearest_filled(dem: np.ndarray) -> np.ndarray:
    """``dem`` with each NaN replaced by its nearest valid cell, so that the
    hillshade has no false cliffs at the data's edge."""
    empty = ~np.isfinite(dem)
    if not empty.any():
        return dem
    idx = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
    return dem[tuple(idx)]


def gcp_figure(image1, image2, gcp_table, names=("left", "right")) -> bytes:
    """Where the GCPs were clicked in both images, with their residual vectors
    (from the observation to its projection by the refined cameras) drawn
    enlarged by one factor, stated in the titles, so that the longest spans
    about a tenth of the image; blunders in red. Rows of a third image are
    not drawn."""
    rows = [r for r in gcp_table if all(k in r for k in ("image", "u", "v", "du_px", "dv_px"))]
    longest = max((math.hypot(r["du_px"], r["dv_px"]) for r in rows), default=0.0)
    width = max(np.shape(image1)[1], np.shape(image2)[1])
    factor = max(1.0, 0.1 * width / longest) if longest > 0 else 1.0
    titles = tuple(f"{name} image: GCP residuals x {factor:.3g}" for name in names)
    fig, axes, _ = _side_by_side(image1, image2, titles)
    for ax, name in zip(axes, names):
        for r in (r for r in rows if r["image"] == name):
            colour = REJECTED_COLOURS[0] if r.get("blunder") else GCP_COLOUR
            ax.plot(r["u"], r["v"], "o", color=colour, markersize=4)
            ax.annotate("", xy=(r["u"] + factor * r["du_px"], r["v"] + factor * r["dv_px"]), xytext=(r["u"], r["v"]),
                        arrowprops={"arrowstyle": "->", "color": colour, "linewidth": 1.5})
            ax.annotate(str(r["id"]), (r["u"], r["v"]), xytext=(4, 4), textcoords="offset points", fontsize=10,
                        color=colour)
    return _jpeg(fig)


def relief_figure(dem, grid: GeoGrid) -> bytes:
    """The DEM as shaded relief (hillshade, sun from the north-west at 45
    degrees, soft-light blended with a terrain colour map over the 2nd-98th
    elevation percentiles), axes in easting and northing, a colour bar in
    metres. NaN cells show :data:`NO_DATA_COLOUR`. Large grids are decimated to
    at most :data:`MAX_DISPLAY_PX` cells a side."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LightSource, Normalize

    step = max(1, math.ceil(max(dem.shape) / MAX_DISPLAY_PX))
    d = np.asarray(dem, dtype=np.float64)[::step, ::step]
    valid = np.isfinite(d)
    lo, hi = np.percentile(d[valid], [2.0, 98.0])
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    norm = Normalize(lo, hi)
    cmap = colormaps["terrain"]
    cell = grid.resolution * step
    filled = _nearest_filled(d)
    if min(filled.shape) < 2:  # no slope to shade
        rgba = cmap(norm(filled))
    else:
        # Gentle terrain shades flat at true scale: exaggerate (at most 10
        # times) until the steeper slopes (90th percentile) reach 45 degrees.
        steep = float(np.percentile(np.hypot(*np.gradient(filled, cell))[valid], 90.0))
        exaggeration = float(np.clip(1.0 / steep, 1.0, 10.0)) if steep > 0 else 1.0
        rgba = LightSource(azdeg=315, altdeg=45).shade(filled, cmap=cmap, norm=norm, blend_mode="soft",
                                                       vert_exag=exaggeration, dx=cell, dy=cell)
    rgba[..., 3] = valid
    h, w = grid.shape
    aspect = h / w
    fig = _figure(8.0, min(10.0, max(3.0, 6.5 * aspect + 1.0)))
    ax = fig.subplots()
    ax.imshow(rgba, extent=(grid.x_min, grid.x_max, grid.y_min, grid.y_max), interpolation="nearest")
    ax.set_xlabel("easting (m)")
    ax.set_ylabel("northing (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=11)
    # Cells without an elevation in a colour no terrain has (the terrain map's top is nearly white).
    ax.set_facecolor(NO_DATA_COLOUR)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="elevation (m)", shrink=0.85)
    return _jpeg(fig)


def layers_figure(dem, count, error, filled, grid: GeoGrid) -> bytes:
    """The DEM's quality layers as three maps on its grid, axes in easting
    and northing: the predicted height uncertainty (``dem_error.tif``, 1
    sigma, colour bar in metres up to its 98th percentile), the points per
    cell and the filled cells; cells without an elevation show
    :data:`NO_DATA_COLOUR`. Large grids are decimated as in
    :func:`relief_figure`."""
    from matplotlib.colors import BoundaryNorm, ListedColormap

    step = max(1, math.ceil(max(np.shape(dem)) / MAX_DISPLAY_PX))
    valid = np.isfinite(np.asarray(dem, dtype=np.float64)[::step, ::step])
    sigma = np.where(valid, np.asarray(error, dtype=np.float64)[::step, ::step], np.nan)
    points = np.where(valid, np.asarray(count, dtype=np.float64)[::step, ::step], np.nan)
    interpolated = np.where(valid, np.asarray(filled, dtype=np.float64)[::step, ::step], np.nan)
    h, w = grid.shape
    fig = _figure(14.0, min(7.0, max(3.0, 4.3 * h / w + 1.2)))
    axes = fig.subplots(1, 3)
    extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
    finite = sigma[np.isfinite(sigma)]
    top = float(np.percentile(finite, 98.0)) if finite.size else 1.0
    most = int(np.nanmax(points)) if np.isfinite(points).any() else 0
    panels = (
        (sigma, "predicted height uncertainty (1 sigma)", "magma", None, {"vmin": 0.0, "vmax": max(top, 1e-6)},
         "sigma (m)"),
        (points, "points per cell", "viridis", None, {"vmin": 0, "vmax": max(most, 1)}, "points"),
        (interpolated, "measured (grey) and filled (orange) cells", ListedColormap(["#8c8c8c", "#ff9f1c"]),
         BoundaryNorm([-0.5, 0.5, 1.5], 2), {}, None),
    )
    for ax, (values, title, cmap, norm, limits, label) in zip(axes, panels):
        image = ax.imshow(values, extent=extent, cmap=cmap, norm=norm, interpolation="nearest", **limits)
        ax.set_facecolor(NO_DATA_COLOUR)
        ax.set_title(title, fontsize=12)
        ax.set_xlabel("easting (m)")
        ax.set_ylabel("northing (m)")
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.tick_params(labelsize=10)
        if label is not None:
            fig.colorbar(image, ax=ax, label=label, shrink=0.8)
    return _jpeg(fig)


def histogram_figure(dem) -> bytes:
    """Histogram of the DEM's finite elevations."""
    z = np.asarray(dem, dtype=np.float64)
    z = z[np.isfinite(z)]
    fig = _figure(7.0, 3.2)
    ax = fig.subplots()
    ax.hist(z, bins=min(100, max(10, int(np.sqrt(z.size)))), color="#6b8e23", edgecolor="none")
    ax.set_xlabel("elevation (m)")
    ax.set_ylabel("cells")
    ax.ticklabel_format(axis="x", useOffset=False, style="plain")
    ax.tick_params(labelsize=10)
    return _png(fig)
