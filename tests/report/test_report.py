"""The HTML run report (stereo.report)."""

from __future__ import annotations

import base64
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereo.errors import InputError
from stereo.io.geotiff import GeoGrid
from stereo.report import ReportContent, write_report
from stereo.report.figures import NO_DATA_RGB, clip_line, epipolar_samples
from stereo.report.raster import MAX_DISPLAY_PX, colour_lut, display_image, hillshade, soft_light
from stereo.report.svg import Frame, dots, nice_ticks, tick_labels

FIGURE = re.compile(r'<svg class="figure"')
MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}


def skew(e):
    return np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]], dtype=float)


def inputs(size=256, n=5000, n_rejected=800, seed=0, all_nan=False):
    """The fields of a :class:`ReportContent` of a synthetic pair with a
    compatible (M_I, Q): Q = [e']_x M_I, so that M_I^T Q is skew-symmetric."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:size, 0:size]
    image1 = (np.sin(u / 7.0) * np.cos(v / 5.0) * 900 + rng.normal(0, 90, (size, size))).astype(np.float32)
    image2 = np.roll(image1, 4, axis=1)
    M_I = np.array([[1.0, 0.02, 4.0], [0.01, 1.0, 2.0], [1e-5, 0.0, 1.0]])
    Q = skew([3 * size, size / 2, 1.0]) @ M_I
    uv1 = rng.random((n, 2)) * (size - 1)
    h = np.column_stack([uv1, np.ones(n)]) @ M_I.T
    rejected = rng.random((n_rejected, 2)) * (size - 1)
    reasons = rng.choice(np.array(["low_score", "no_texture", "outside_second_image"], dtype=object), n_rejected)
    grid = GeoGrid(512340.0, 4203420.0, 0.5, 180, 120, 32633)
    X, Y = grid.cell_centres()
    dem = (2150 + 30 * np.sin((X - 512340) / 20) * np.cos((Y - 4203120) / 15)).astype(np.float32)
    dem[:10, :20] = np.nan
    if all_nan:
        dem[:] = np.nan
    gcps = [
        {"id": f"G{i:02d}", "image": "left" if i % 2 else "right", "x": 512340.0 + 7 * i, "y": 4203300.0,
         "z": 2151.0, "residual_px": 0.2 + 0.05 * i, "residual_m": 0.1 * i, "blunder": i == 4}
        for i in range(9)
    ]
    return {
        "image1": image1, "image2": image2, "accepted_uv1": uv1, "accepted_uv2": h[:, :2] / h[:, 2:],
        "rejected_uv1": rejected, "rejected_reason": reasons, "M_I": M_I, "Q": Q, "dem": dem, "grid": grid,
        "gcp_table": gcps,
        "counts": {"accepted": n, "rejected": {"low_score": 300, "no_texture": 250}, "tiles": 1},
        "timings": {"match": 2.5, "match.pyramids": 0.2, "orientation": 0.5, "dem": 0.25},
    }


class _Structure(HTMLParser):
    """Tags opened and closed, and the rows of each table."""

    VOID = frozenset({"meta", "img", "br", "hr", "link", "input"})

    def __init__(self):
        super().__init__()
        self.stack, self.errors, self.rows = [], [], []
        self._row = None

    def handle_starttag(self, tag, attrs):
        if tag == "tr":
            self._row = {"class": dict(attrs).get("class"), "cells": []}
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unexpected </{tag}> with open {self.stack[-3:]}")
            return
        self.stack.pop()
        if tag == "tr":
            self.rows.append(self._row)

    def handle_data(self, data):
        if self._row is not None and self.stack and self.stack[-1] in ("td", "th"):
            self._row["cells"].append(data)


def parse(text):
    parser = _Structure()
    parser.feed(text)
    parser.close()
    assert not parser.errors and not parser.stack, (parser.errors, parser.stack)
    return parser


def embedded_images(text):
    """``(kind, bytes)`` of each inline image."""
    return [(kind, base64.b64decode(b)) for kind, b in re.findall(r"data:image/(png|jpeg);base64,([A-Za-z0-9+/=]+)",
                                                                   text)]


def figures_by_label(text):
    """Each figure's text (up to the next figure) by its accessible name."""
    starts = [m.start() for m in FIGURE.finditer(text)] + [len(text)]
    return {re.search(r'aria-label="([^"]*)"', text[a:b]).group(1): text[a:b] for a, b in zip(starts, starts[1:])}


def decoded(svg_text):
    """The first raster of ``svg_text`` as an RGB array."""
    _, data = embedded_images(svg_text)[0]
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The report of :func:`inputs` (written once for the tests that only read it)."""
    path = tmp_path_factory.mktemp("report") / "report.html"
    write_report(path, ReportContent(title="stereo run: <pair & co>", **inputs()))
    return path


def test_report_is_one_html_file_with_four_figures(report):
    assert [p.name for p in report.parent.iterdir()] == ["report.html"]
    text = report.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    parse(text)
    assert len(FIGURE.findall(text)) == 4  # matches, epipolar lines, relief, histogram
    images = embedded_images(text)
    assert all(data.startswith(MAGIC[kind]) for kind, data in images)
    assert [kind for kind, _ in images] == ["jpeg", "jpeg", "jpeg"]  # the two photographs once each, the relief
    # Each photograph is embedded once and drawn by reference in both figures over the pair.
    assert text.count('href="#photo-first"') == text.count('href="#photo-second"') == 2
    for label in ("u (px)", "v (px)", "easting (m)", "northing (m)", "elevation (m)", "cells"):
        assert f">{label}</text>" in text, label
    assert "<h2>Summary</h2>" in text and text.index("<h2>Summary</h2>") < text.index("<h2>Matches</h2>")
    assert "<title>stereo run: &lt;pair &amp; co&gt;</title>" in text
    assert "src=\"http" not in text and "<link" not in text and "<script" not in text  # nothing external


def test_gcp_table_lists_every_id_and_flags_the_blunder(report):
    rows = parse(report.read_text(encoding="utf-8")).rows
    header = next(r for r in rows if r["cells"][:2] == ["id", "image"])
    assert header["cells"] == ["id", "image", "x", "y", "z", "residual_px", "residual_m", "blunder"]
    gcp_rows = {r["cells"][0]: r for r in rows if r["cells"] and r["cells"][0].startswith("G0")}
    assert sorted(gcp_rows) == [f"G{i:02d}" for i in range(9)]
    assert [k for k, r in gcp_rows.items() if r["class"] == "blunder"] == ["G04"]
    assert gcp_rows["G04"]["cells"][-1] == "yes" and gcp_rows["G03"]["cells"][-1] == "no"
    assert gcp_rows["G02"]["cells"][2] == "512354.00"  # coordinates to the centimetre


def test_counts_and_timings_tables(report):
    cells = {r["cells"][0]: r["cells"][1:] for r in parse(report.read_text(encoding="utf-8")).rows if r["cells"]}
    assert cells["accepted"] == ["5,000"]
    assert cells["rejected.low_score"] == ["300"]
    assert cells["match.pyramids"] == ["0.200"]
    assert cells["total (sum of stages)"] == ["3.250"]  # sub-stages (dotted) are not added twice


def test_all_nan_dem_says_no_elevation(tmp_path):
    path = tmp_path / "report.html"
    write_report(path, ReportContent(**inputs(all_nan=True)))
    text = path.read_text(encoding="utf-8")
    parse(text)
    assert "no elevation" in text
    assert len(FIGURE.findall(text)) == 2  # matches and epipolar lines, no relief or histogram


def test_zero_rejected_points_and_zero_matches(tmp_path):
    args = inputs(n_rejected=0)
    write_report(tmp_path / "a.html", ReportContent(**args))
    assert len(FIGURE.findall((tmp_path / "a.html").read_text(encoding="utf-8"))) == 4
    args.update(accepted_uv1=np.empty((0, 2)), accepted_uv2=np.empty((0, 2)), rejected_uv1=[], rejected_reason=[])
    write_report(tmp_path / "b.html", ReportContent(**args))
    text = (tmp_path / "b.html").read_text(encoding="utf-8")
    assert len(FIGURE.findall(text)) == 4 and "accepted (0)" in text


def test_integer_ids_warnings_and_a_one_row_dem(tmp_path):
    args = inputs(size=64, n=300, n_rejected=30)
    grid = GeoGrid(512340.0, 4203420.0, 1.0, 5, 1)
    args.update(gcp_table=[{"id": 1001, "residual_px": 0.5, "blunder": False}], dem=np.arange(5.0)[None] + 2000,
                grid=grid, warnings=["tie point 3 is 40 px from its epipolar line: <check it>"])
    write_report(tmp_path / "r.html", ReportContent(**args))
    text = (tmp_path / "r.html").read_text(encoding="utf-8")
    rows = parse(text).rows
    assert ["1001", "0.500", "no"] in [r["cells"] for r in rows]
    assert "tie point 3 is 40 px from its epipolar line: &lt;check it&gt;" in text
    assert len(FIGURE.findall(text)) == 4  # a one-row DEM is drawn unshaded
    assert "local metric frame" in text


def test_bad_inputs_are_refused(tmp_path):
    args = inputs()
    with pytest.raises(InputError, match="does not match the grid"):
        write_report(tmp_path / "r.html", ReportContent(**{**args, "dem": args["dem"][:-1]}))
    with pytest.raises(InputError, match="differ in length"):
        write_report(tmp_path / "r.html", ReportContent(**{**args, "accepted_uv2": args["accepted_uv2"][:-1]}))
    with pytest.raises(InputError, match="rejected_reason"):
        write_report(tmp_path / "r.html", ReportContent(**{**args, "rejected_reason": args["rejected_reason"][:-1]}))
    with pytest.raises(InputError, match="image1"):
        write_report(tmp_path / "r.html", ReportContent(**{**args, "image1": np.zeros(5)}))
    assert not (tmp_path / "r.html").exists()


def test_writing_a_report_never_imports_matplotlib(tmp_path):
    """Its import alone would be a large part of the report's time."""
    code = (
        "import sys\n"
        "import stereo.report\n"
        "from tests.report.test_report import inputs\n"
        f"stereo.report.write_report({str(tmp_path / 'r.html')!r},\n"
        "                            stereo.report.ReportContent(**inputs(size=64, n=200, n_rejected=20)))\n"
        "assert not any(m.startswith('matplotlib') for m in sys.modules), 'matplotlib imported'\n"
    )
    root = Path(__file__).resolve().parents[2]  # where the tests package imports from
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120,
                          cwd=root)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "r.html").exists()


def test_the_maps_show_holes_in_magenta_and_say_so(report):
    text = report.read_text(encoding="utf-8")
    relief = figures_by_label(text)["shaded relief of the DEM"]
    assert "no elevation</text>" in relief and ">elevation (m)</text>" in relief  # legend and colour bar
    rgb = decoded(relief).astype(int)
    assert rgb.shape[:2] == (120, 180)  # the grid's cells, not decimated
    hole = rgb[2:8, 2:18].reshape(-1, 3)  # inputs() leaves dem[:10, :20] empty
    assert np.abs(hole - NO_DATA_RGB).max() < 40  # JPEG's tolerance
    assert np.abs(rgb[60:, 60:].reshape(-1, 3) - NO_DATA_RGB).sum(axis=1).min() > 100  # no magenta on terrain


def test_the_matches_legend_counts_each_set(report):
    matches = figures_by_label(report.read_text(encoding="utf-8"))["accepted and rejected matches"]
    args = inputs()
    for name in ("low_score", "no_texture", "outside_second_image"):
        n = int((args["rejected_reason"] == name).sum())
        assert f">{name.replace('_', ' ')} ({n:,})</text>" in matches
    assert matches.count(">accepted (5,000)</text>") == 2  # on both images


def test_gcp_residual_vectors_point_along_the_residual_enlarged_by_the_stated_factor(tmp_path):
    args = inputs(size=256)
    gcps = [{"id": "A", "image": "left", "u": 100.0, "v": 50.0, "du_px": 0.8, "dv_px": -0.6, "residual_px": 1.0},
            {"id": "B", "image": "left", "u": 30.0, "v": 200.0, "du_px": -0.2, "dv_px": 0.1, "residual_px": 0.22,
             "blunder": True},
            {"id": "C", "image": "right", "u": 180.0, "v": 120.0, "du_px": 0.0, "dv_px": 0.4, "residual_px": 0.4}]
    write_report(tmp_path / "r.html", ReportContent(**{**args, "gcp_table": gcps}))
    figure = figures_by_label((tmp_path / "r.html").read_text(encoding="utf-8"))["GCP positions and residual vectors"]
    factor = 0.1 * 256 / 1.0  # the longest residual spans a tenth of the image
    assert figure.count(f"GCP residuals x {factor:.3g}</text>") == 2
    lines = re.findall(r'<line x1="([-\d.]+)" y1="([-\d.]+)" x2="([-\d.]+)" y2="([-\d.]+)" stroke="(#\w+)"', figure)
    assert len(lines) == 3
    scale = 560 / 256  # panel pixels per image pixel
    by_start = {(round(float(x1) / scale - 0.5), round(float(y1) / scale - 0.5)): (float(x2) - float(x1),
                                                                                   float(y2) - float(y1), colour)
                for x1, y1, x2, y2, colour in lines}
    for g in gcps:
        dx, dy, colour = by_start[(round(g["u"]), round(g["v"]))]
        np.testing.assert_allclose([dx, dy], [factor * scale * g["du_px"], factor * scale * g["dv_px"]], atol=0.15)
        assert (colour == "#d62728") == bool(g.get("blunder"))
    assert ">blunder</text>" in figure


# --- figure helpers ------------------------------------------------------------


def test_display_image_is_normalised_and_shrunk():
    rng = np.random.default_rng(1)
    image = rng.normal(3000.0, 200.0, (1500, 1000))
    shown = display_image(image)
    assert max(shown.shape) == MAX_DISPLAY_PX and shown.shape == (MAX_DISPLAY_PX, round(MAX_DISPLAY_PX * 1000 / 1500))
    assert shown.min() == 0.0 and shown.max() == 1.0
    assert 0.45 < np.median(shown) < 0.55
    small = display_image(np.arange(12.0).reshape(3, 4))
    assert small.shape == (3, 4)
    assert np.all(display_image(np.full((4, 4), 7.0)) == 0.0)  # flat: no division by zero


@pytest.mark.parametrize(
    ("line", "ends"),
    [
        ((0.0, 1.0, -50.0), [(-0.5, 50.0), (99.5, 50.0)]),   # v = 50
        ((1.0, 0.0, -20.0), [(20.0, -0.5), (20.0, 79.5)]),   # u = 20
        ((1.0, -1.0, 0.0), [(-0.5, -0.5), (79.5, 79.5)]),    # v = u, through two corners
    ],
)
def test_clip_line_ends_on_the_image_border(line, ends):
    seg = clip_line(line, 100, 80)
    got = sorted(tuple(np.round(p, 9)) for p in seg)
    assert got == sorted(ends)


def test_clip_line_of_a_random_line_and_of_a_line_missing_the_image():
    rng = np.random.default_rng(2)
    for _ in range(50):
        line = rng.normal(size=3) * [1, 1, 50]
        seg = clip_line(line, 120, 90)
        if seg is None:
            continue
        for p in seg:
            assert abs(line[0] * p[0] + line[1] * p[1] + line[2]) < 1e-9 * np.abs(line).sum() * 120
            assert -0.5 - 1e-9 <= p[0] <= 119.5 + 1e-9 and -0.5 - 1e-9 <= p[1] <= 89.5 + 1e-9
            on_border = np.isclose(p[0], -0.5) or np.isclose(p[0], 119.5) or np.isclose(p[1], -0.5) \
                or np.isclose(p[1], 89.5)
            assert on_border
    assert clip_line((0.0, 1.0, -500.0), 100, 80) is None  # v = 500 is below the image


def test_epipolar_samples_spread_over_the_matches():
    rng = np.random.default_rng(3)
    uv = rng.random((20000, 2)) * [400, 300] + [100, 50]
    pts = epipolar_samples(uv, (400, 600))
    assert len(pts) == 8
    assert all(any(np.array_equal(p, q) for q in uv[np.abs(uv[:, 0] - p[0]) < 1e-12]) for p in pts)
    # One point in each cell of a 4 x 2 lattice over the matches' box.
    cells = {(int((p[0] - 100) // 100), int((p[1] - 50) // 150)) for p in pts}
    assert cells == {(i, j) for i in range(4) for j in range(2)}
    empty = epipolar_samples(np.empty((0, 2)), (300, 400))
    assert len(empty) == 8 and np.all((empty >= [40, 30]) & (empty <= [360, 270]))


def test_the_summary_gives_q_and_the_matched_share_from_the_quality_block(tmp_path):
    quality = {"verdict": "good", "reasons": [], "figures": {"matched_share": 0.776, "tiepoint_median_px": 1.17,
                                                             "q_halves_rms_px": 0.005}}
    path = tmp_path / "report.html"
    write_report(path, ReportContent(title="t", **{**inputs(), "quality": quality}))
    rows = {r["cells"][0]: r["cells"][1] for r in parse(path.read_text(encoding="utf-8")).rows if len(r["cells"]) == 2}
    assert rows["self-check verdict"] == "good" and rows["overlap matched"] == "77.6%"
    assert rows["tie points from their epipolar lines, median (px)"] == "1.17"
    assert rows["Q refitted on halves, RMS change (px)"] == "0.005"


@pytest.mark.parametrize("name", ["terrain", "magma", "viridis"])
def test_colour_maps_are_matplotlibs(name):
    from matplotlib import colormaps

    theirs = np.round(255 * colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3])
    assert np.abs(colour_lut(name).astype(int) - theirs).max() <= 1


def test_shaded_relief_is_matplotlibs_soft_light_hillshade():
    from matplotlib import colormaps
    from matplotlib.colors import LightSource, Normalize

    rng = np.random.default_rng(4)
    y, x = np.mgrid[0:60, 0:90]
    dem = 300 + 20 * np.sin(x / 9.0) * np.cos(y / 13.0) + 5 * (x / 90.0) + rng.normal(0, 0.2, (60, 90))
    norm, cmap = Normalize(290.0, 320.0), colormaps["terrain"]
    theirs = LightSource(azdeg=315, altdeg=45).shade(dem, cmap=cmap, norm=norm, blend_mode="soft", vert_exag=3.0,
                                                     dx=2.0, dy=2.0)[..., :3]
    ours = soft_light(cmap(norm(dem))[..., :3], hillshade(dem, 2.0, 3.0))
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_a_45_degree_slope_facing_the_sun_is_fully_lit_and_the_opposite_one_grazed():
    """The sun at 45 degrees from the north-west: on a plane (one intensity,
    not stretched) the cosine of the angle between the normal and the sun."""
    y, x = np.mgrid[0:20, 0:20].astype(float)
    faces_nw = (x + y) * 2.0 / np.sqrt(2)  # falls 1 m a metre towards the north-west, on 2 m cells
    np.testing.assert_allclose(hillshade(faces_nw, 2.0), 1.0, atol=1e-12)
    np.testing.assert_allclose(hillshade(-faces_nw, 2.0), 0.0, atol=1e-12)
    np.testing.assert_allclose(hillshade(np.zeros((5, 5)), 2.0), np.sin(np.radians(45)), atol=1e-12)


@pytest.mark.parametrize(
    ("lo", "hi", "most", "expected"),
    [
        (-0.5, 1023.5, 6, [0, 200, 400, 600, 800, 1000]),
        (4203420.0, 4203120.0, 4, [4203200, 4203300, 4203400]),  # a map's northing, top to bottom
        (0.0, 1.234, 5, [0.0, 0.5, 1.0]),
        (-3.0, 3.0, 7, [-3, -2, -1, 0, 1, 2, 3]),
    ],
)
def test_nice_ticks(lo, hi, most, expected):
    ticks = nice_ticks(lo, hi, most)
    np.testing.assert_allclose(ticks, expected, atol=1e-9)
    assert len(ticks) <= most


def test_tick_labels_are_plain_with_the_decimals_of_the_step():
    assert tick_labels(nice_ticks(4203120.0, 4203420.0, 4)) == ["4203200", "4203300", "4203400"]
    assert tick_labels(nice_ticks(-0.3, 0.3, 4)) == ["-0.2", "0.0", "0.2"]
    assert tick_labels(np.array([-1e-17, 0.05, 0.1])) == ["0.00", "0.05", "0.10"]


def test_an_image_frame_puts_the_pixel_edges_on_its_edges():
    frame = Frame.of_image((300, 400), 560)
    assert (frame.width, frame.height) == (560, 420)
    np.testing.assert_allclose(frame.px([(-0.5, -0.5), (399.5, 299.5), (199.5, 149.5)]),
                               [(0, 0), (560, 420), (280, 210)])


def test_dots_put_every_point_back_where_it_was():
    rng = np.random.default_rng(5)
    xy = rng.random((500, 2)) * [560, 420]
    path = re.fullmatch(r'<path d="M([^"]*)" .*', dots(xy, "#000")).group(1)
    moves = np.array([[int(a), int(b)] for a, b in re.findall(r"(-?\d+)[ ]?(-?\d+)h0m?", path)])
    assert len(moves) == 500
    back = np.cumsum(moves, axis=0)
    assert sorted(map(tuple, back.tolist())) == sorted(map(tuple, np.round(xy).astype(int).tolist()))
