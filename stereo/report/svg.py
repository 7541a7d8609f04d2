"""The report's plotting layer: panels with axes, drawn as inline SVG.

Owns :class:`Frame` (a panel's data area: its size in pixels and the data
at its edges), :class:`ColourBar`, :class:`Panel`, :func:`figure` (panels
side by side in one ``<svg>``), :func:`nice_ticks` and the elements the
figures draw with (:func:`raster`, :func:`dots`, :func:`segments`,
:func:`text`, :func:`pairs`, :func:`hex_colour`).

Text, axes, lines and points are vector: the browser draws them sharp at
any zoom and nothing has to be laid out by a plotting library or encoded;
only photographs and maps are rasters (:mod:`stereo.report.raster`),
embedded as data URIs. Sizes are SVG user units, CSS pixels until the page
shrinks a figure wider than itself. Ids (gradients, markers) are prefixed by
the figure's ``ident``, unique on the page: inline SVGs share its ids.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

FONT_PX = 14
TITLE_PX = 15
TICK_PX = 5
# A generous average glyph width in em, to size boxes and margins without font metrics.
CHAR_EM = 0.6
LINE_COLOUR = "#222"


def hex_colour(rgb) -> str:
    """``#rrggbb`` of three 0-255 values."""
    r, g, b = (int(c) for c in rgb)
    return f"#{r:02x}{g:02x}{b:02x}"


def text_width(s: str, size: float = FONT_PX) -> float:
    return len(s) * CHAR_EM * size


def text(x: float, y: float, s: str, size: float = FONT_PX, anchor: str = "middle", baseline: str = "auto",
         colour: str | None = None, extra: str = "") -> str:
    """A ``<text>`` element of ``s`` (escaped) at ``(x, y)``."""
    fill = f' fill="{colour}"' if colour else ""
    return (f'<text x="{x:.1f}" y="{y:.1f}" font-size="{size:g}" text-anchor="{anchor}" '
            f'dominant-baseline="{baseline}"{fill}{extra}>{html.escape(s)}</text>')


def pairs(xy: np.ndarray, fmt: str) -> str:
    """``fmt`` (two ``{}`` fields) filled with each row of the ``(N, 2)``
    array ``xy`` rounded to 0.1, concatenated."""
    a = np.round(np.asarray(xy, dtype=float).reshape(-1, 2), 1)
    return "".join(map(fmt.format, a[:, 0].tolist(), a[:, 1].tolist()))


def dots(xy: np.ndarray, colour: str, diameter: float = 2.5) -> str:
    """Round dots at the ``(N, 2)`` pixel positions ``xy`` (rounded to whole
    pixels): one path of zero-length strokes with round caps, each a
    relative move from the last in bands of 8 rows, the smallest SVG for
    thousands of points."""
    if not len(xy):
        return ""
    p = np.round(np.asarray(xy, dtype=float).reshape(-1, 2)).astype(np.int64)
    band = p[:, 1] // 8
    p = p[np.lexsort((np.where(band % 2, -p[:, 0], p[:, 0]), band))]  # back and forth along the bands
    steps = np.diff(p, axis=0, prepend=np.zeros((1, 2), np.int64))
    d = "".join(map("m{} {}h0".format, steps[:, 0].tolist(), steps[:, 1].tolist())).replace(" -", "-")
    return f'<path d="M{d[1:]}" stroke="{colour}" stroke-width="{diameter:g}" stroke-linecap="round" fill="none"/>'


def segments(starts: np.ndarray, ends: np.ndarray, colour: str, width: float = 1.2, extra: str = "") -> str:
    """Straight lines from each row of ``starts`` to the same row of
    ``ends`` (``(N, 2)`` pixels), one path."""
    if not len(starts):
        return ""
    both = np.column_stack([np.asarray(starts, float).reshape(-1, 2), np.asarray(ends, float).reshape(-1, 2)])
    a = np.round(both, 1)
    d = "".join(map("M{} {}L{} {}".format, *(a[:, k].tolist() for k in range(4))))
    return f'<path d="{d}" stroke="{colour}" stroke-width="{width:g}" fill="none"{extra}/>'


def raster(data: bytes, width: float, height: float, pixelated: bool = False) -> str:
    """JPEG or PNG ``data`` as an ``<image>`` stretched over ``width`` x
    ``height`` pixels; ``pixelated`` keeps map cells square when enlarged."""
    kind = "jpeg" if data[:2] == b"\xff\xd8" else "png"
    style = ' style="image-rendering:pixelated"' if pixelated else ""
    return (f'<image href="data:image/{kind};base64,{base64.b64encode(data).decode("ascii")}" '
            f'width="{width:.1f}" height="{height:.1f}" preserveAspectRatio="none"{style}/>')


def nice_ticks(lo: float, hi: float, most: int) -> np.ndarray:
    """At most ``most`` (at least 2) ticks between ``lo`` and ``hi`` (either
    order), at the multiples of 1, 2 or 5 times a power of ten."""
    a, b = sorted((float(lo), float(hi)))
    span = b - a
    if not span > 0 or not math.isfinite(span):
        return np.array([a]) if math.isfinite(a) else np.empty(0)
    most = max(2, most)
    magnitude = 10.0 ** math.floor(math.log10(span / most))
    for step in (m * magnitude for m in (1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)):  # the finest that fits
        first, last = math.ceil(a / step - 1e-9), math.floor(b / step + 1e-9)
        if last - first + 1 <= most:
            break
    return np.arange(first, last + 1) * step


def tick_labels(ticks: np.ndarray) -> list[str]:
    """Plain labels (no offset, no exponent) with the decimals the step
    between the ticks needs."""
    if len(ticks) < 2:
        return [f"{t:g}" for t in ticks]
    step = float(np.min(np.diff(ticks)))
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    values = np.where(np.abs(ticks) < 0.5 * step, 0.0, ticks)  # no "-0.0" from rounding
    return [f"{t:.{decimals}f}" for t in values.tolist()]


@dataclass(frozen=True)
class Frame:
    """A panel's data area: ``width`` x ``height`` pixels showing
    ``x_range`` from its left edge to its right and ``y_range`` from its top
    edge to its bottom (an image's ``v`` grows downwards, a map's northing
    upwards)."""

    width: float
    height: float
    x_range: tuple[float, float]
    y_range: tuple[float, float]

    @classmethod
    def of_image(cls, shape: tuple[int, int], longest: float) -> Frame:
        """The frame of an image of ``shape`` ``(H, W)`` in its pixel
        coordinates (pixel centres at integers, edges at ``-0.5`` and
        ``size - 0.5``), its longest side ``longest`` pixels."""
        h, w = shape
        return cls(*fit(shape, longest), (-0.5, w - 0.5), (-0.5, h - 0.5))

    def x_px(self, x) -> np.ndarray:
        x0, x1 = self.x_range
        return (np.asarray(x, dtype=float) - x0) * (self.width / (x1 - x0))

    def y_px(self, y) -> np.ndarray:
        y0, y1 = self.y_range
        return (np.asarray(y, dtype=float) - y0) * (self.height / (y1 - y0))

    def px(self, xy) -> np.ndarray:
        """``(N, 2)`` pixel positions in the frame of the ``(N, 2)`` data
        points ``xy``."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return np.column_stack([self.x_px(xy[:, 0]), self.y_px(xy[:, 1])])


def fit(shape: tuple[int, int], longest: float, shortest: float = 24.0) -> tuple[float, float]:
    """``(width, height)`` of a ``(H, W)`` array drawn with square cells,
    its longest side ``longest`` pixels (the shorter at least ``shortest``,
    so that a strip one cell wide stays visible)."""
    h, w = shape
    scale = longest / max(h, w)
    return max(shortest, w * scale), max(shortest, h * scale)


@dataclass(frozen=True)
class ColourBar:
    """A colour bar beside a panel: ``lut`` ``(256, 3)`` uint8 from ``lo``
    (bottom) to ``hi`` (top), labelled ``label``; ``integer`` for counts
    (no tick between whole numbers)."""

    lut: np.ndarray
    lo: float
    hi: float
    label: str
    integer: bool = False


@dataclass(frozen=True)
class Panel:
    """One panel of a figure.

    ``content`` is SVG in the frame's pixels (the raster, then what is
    drawn over it), clipped to the frame over a ``background`` fill.
    ``legend`` rows ``(kind, colour, label)``, kind ``dot``, ``line`` or
    ``box``, go in a box at the frame's upper right corner.
    """

    frame: Frame
    content: str = ""
    title: str = ""
    xlabel: str = ""
    ylabel: str = ""
    legend: Sequence[tuple[str, str, str]] = ()
    colourbar: ColourBar | None = None
    background: str = "none"


def _legend(rows: Sequence[tuple[str, str, str]], right: float, top: float) -> str:
    size = FONT_PX - 2
    row_h = 1.4 * size
    width = 30 + max(text_width(label, size) for _, _, label in rows)
    x0, y0 = right - width - 6, top + 6
    out = [f'<rect x="{x0:.1f}" y="{y0:.1f}" width="{width:.1f}" height="{row_h * len(rows) + 8:.1f}" rx="3" '
           'fill="white" fill-opacity="0.85" stroke="#999" stroke-width="0.8"/>']
    for i, (kind, colour, label) in enumerate(rows):
        cy = y0 + 4 + row_h * (i + 0.5)
        if kind == "dot":
            out.append(f'<circle cx="{x0 + 13:.1f}" cy="{cy:.1f}" r="4" fill="{colour}"/>')
        elif kind == "line":
            out.append(f'<path d="M{x0 + 5:.1f} {cy:.1f}h16" stroke="{colour}" stroke-width="2"/>')
        else:
            out.append(f'<rect x="{x0 + 7:.1f}" y="{cy - 5:.1f}" width="12" height="10" fill="{colour}" '
                       'stroke="#666" stroke-width="0.5"/>')
        out.append(text(x0 + 25, cy, label, size, "start", "central"))
    return "".join(out)


def _colourbar(bar: ColourBar, ident: str, x0: float, top: float, height: float) -> tuple[str, float]:
    """A colour bar whose left edge is at ``x0``, beside a frame from
    ``top`` of ``height`` pixels, with its ticks and label: its SVG and its
    width."""
    bar_w, bar_top, bar_h = 16.0, top + 0.075 * height, 0.85 * height
    stops = np.linspace(0, 255, 33).round().astype(int)
    gradient = "".join(f'<stop offset="{i / 255:.4f}" stop-color="{hex_colour(bar.lut[i])}"/>' for i in stops)
    lo, hi = (bar.lo, bar.hi) if bar.hi > bar.lo else (bar.lo, bar.lo + 1.0)
    ticks = nice_ticks(lo, hi, max(2, int(bar_h // 40)))
    if bar.integer:
        ticks = ticks[ticks == np.round(ticks)]
    labels = tick_labels(ticks)
    ys = bar_top + bar_h - (ticks - lo) / (hi - lo) * bar_h
    label_w = max((text_width(s) for s in labels), default=0.0)
    out = [f'<defs><linearGradient id="{ident}" x1="0" y1="1" x2="0" y2="0">{gradient}</linearGradient></defs>',
           f'<rect x="{x0:.1f}" y="{bar_top:.1f}" width="{bar_w:g}" height="{bar_h:.1f}" fill="url(#{ident})" '
           f'stroke="{LINE_COLOUR}" stroke-width="0.8"/>',
           segments(np.column_stack([np.full(len(ys), x0 + bar_w), ys]),
                    np.column_stack([np.full(len(ys), x0 + bar_w + TICK_PX), ys]), LINE_COLOUR, 1.0)]
    out += [text(x0 + bar_w + TICK_PX + 3, y, s, FONT_PX, "start", "central") for y, s in zip(ys, labels)]
    label_x = x0 + bar_w + TICK_PX + 8 + label_w
    out.append(text(0, 0, bar.label, FONT_PX, baseline="hanging",
                    extra=f' transform="translate({label_x:.1f},{top + height / 2:.1f}) rotate(-90)"'))
    return "".join(out), label_x + 1.3 * FONT_PX - x0


def _panel(p: Panel, ident: str) -> tuple[str, float, float]:
    """The SVG of one panel with its top-left corner at the origin, and its
    width and height."""
    f = p.frame
    w, h = f.width, f.height
    xt = nice_ticks(*f.x_range, max(2, int(w // 80)))
    yt = nice_ticks(*f.y_range, max(2, int(h // 60)))
    xl, yl = tick_labels(xt), tick_labels(yt)
    left = (1.5 * FONT_PX if p.ylabel else 0) + max((text_width(s) for s in yl), default=0) + TICK_PX + 6
    top = 1.9 * TITLE_PX if p.title else 8.0
    bottom = TICK_PX + 4 + 1.3 * FONT_PX + (1.6 * FONT_PX if p.xlabel else 0) + 4
    xs, ys = left + f.x_px(xt), top + f.y_px(yt)
    out = []
    if p.title:
        out.append(text(left + w / 2, 1.2 * TITLE_PX, p.title, TITLE_PX))
    out.append(f'<svg x="{left:.1f}" y="{top:.1f}" width="{w:.1f}" height="{h:.1f}" overflow="hidden">'
               f'<rect width="100%" height="100%" fill="{p.background}"/>{p.content}</svg>')
    out.append(f'<rect x="{left:.1f}" y="{top:.1f}" width="{w:.1f}" height="{h:.1f}" fill="none" '
               f'stroke="{LINE_COLOUR}" stroke-width="1"/>')
    out.append(segments(np.column_stack([xs, np.full(len(xs), top + h)]),
                        np.column_stack([xs, np.full(len(xs), top + h + TICK_PX)]), LINE_COLOUR, 1.0))
    out.append(segments(np.column_stack([np.full(len(ys), left - TICK_PX), ys]),
                        np.column_stack([np.full(len(ys), left), ys]), LINE_COLOUR, 1.0))
    out += [text(x, top + h + TICK_PX + 3, s, FONT_PX, baseline="hanging") for x, s in zip(xs, xl)]
    out += [text(left - TICK_PX - 3, y, s, FONT_PX, "end", "central") for y, s in zip(ys, yl)]
    if p.xlabel:
        out.append(text(left + w / 2, top + h + bottom - 6, p.xlabel, FONT_PX))
    if p.ylabel:
        out.append(text(0, 0, p.ylabel, FONT_PX, baseline="hanging",
                        extra=f' transform="translate(2,{top + h / 2:.1f}) rotate(-90)"'))
    if p.legend:
        out.append(_legend(p.legend, left + w, top))
    right = 12.0
    if p.colourbar is not None:
        bar, width = _colourbar(p.colourbar, f"{ident}-bar", left + w + 14, top, h)
        out.append(bar)
        right = 14 + width + 6
    return "".join(out), left + w + right, top + h + bottom


def figure(panels: Sequence[Panel], label: str, ident: str, defs: str = "") -> str:
    """``panels`` side by side, top-aligned, as one ``<svg>`` element of
    class ``figure`` whose accessible name is ``label``; ``defs`` (markers
    and the like, their ids prefixed by ``ident``) go in its ``<defs>``."""
    parts, x, height = [], 0.0, 0.0
    for i, p in enumerate(panels):
        body, w, h = _panel(p, f"{ident}-{i}")
        parts.append(f'<g transform="translate({x:.1f},0)">{body}</g>')
        x, height = x + w, max(height, h)
    return (f'<svg class="figure" xmlns="http://www.w3.org/2000/svg" role="img" aria-label="{html.escape(label)}" '
            f'viewBox="0 0 {x:.0f} {height:.0f}" width="{x:.0f}" height="{height:.0f}" '
            f'font-family="system-ui, sans-serif" fill="{LINE_COLOUR}">'
            + (f"<defs>{defs}</defs>" if defs else "") + "".join(parts) + "</svg>")
