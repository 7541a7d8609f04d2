"""The HTML run report (stereo.report)."""

from __future__ import annotations

import base64
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from stereo.errors import InputError
from stereo.io.geotiff import GeoGrid
from stereo.report import ReportContent, write_report
from stereo.report.figures import MAX_DISPLAY_PX, clip_line, display_image, epipolar_samples

IMAGE = re.compile(r"data:image/(png|jpeg);base64,")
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


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The report of :func:`inputs` (written once for the tests that only read it)."""
    path = tmp_path_factory.mktemp("report") / "report.html"
    write_report(path, ReportContent(title="stereo run: <pair & co>", **inputs()))
    return path


def test_report_is_one_html_file_with_four_embedded_figures(report):
    assert [p.name for p in report.parent.iterdir()] == ["report.html"]
    text = report.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    parse(text)
    assert len(IMAGE.findall(text)) == 4
    images = embedded_images(text)
    assert all(data.startswith(MAGIC[kind]) for kind, data in images)
    assert [kind for kind, _ in images] == ["jpeg", "jpeg", "jpeg", "png"]  # photographs as JPEG, the histogram PNG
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
    assert len(IMAGE.findall(text)) == 2  # matches and epipolar lines, no relief or histogram


def test_zero_rejected_points_and_zero_matches(tmp_path):
    args = inputs(n_rejected=0)
    write_report(tmp_path / "a.html", ReportContent(**args))
    assert len(IMAGE.findall((tmp_path / "a.html").read_text(encoding="utf-8"))) == 4
    args.update(accepted_uv1=np.empty((0, 2)), accepted_uv2=np.empty((0, 2)), rejected_uv1=[], rejected_reason=[])
    write_report(tmp_path / "b.html", ReportContent(**args))
    assert len(IMAGE.findall((tmp_path / "b.html").read_text(encoding="utf-8"))) == 4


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
    assert len(IMAGE.findall(text)) == 4  # a one-row DEM is drawn unshaded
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


def test_importing_and_writing_never_touch_pyplot(tmp_path):
    code = (
        "import sys\n"
        "import stereo.report\n"
        "assert not any(m.startswith('matplotlib') for m in sys.modules), 'matplotlib imported at import'\n"
        "from tests.report.test_report import inputs\n"
        f"stereo.report.write_report({str(tmp_path / 'r.html')!r},\n"
        "                            stereo.report.ReportContent(**inputs(size=64, n=200, n_rejected=20)))\n"
        "assert 'matplotlib' in sys.modules\n"
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'\n"
    )
    root = Path(__file__).resolve().parents[2]  # where the tests package imports from
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120,
                          cwd=root)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "r.html").exists()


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
