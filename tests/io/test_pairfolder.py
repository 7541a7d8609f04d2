"""Pair folders: reading with every check, writing (stereo.io.pairfolder)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import yaml

from stereo.errors import InputError, InputFileError
from stereo.io.geotiff import GeoGrid, read_geotiff
from stereo.io.images import read_image, write_image
from stereo.io.pairfolder import GroundControl, read_pair, write_pair

SHAPES = {"left": (48, 64), "right": (50, 60), "third": (44, 70)}
N_TIE = 6
N_GCP = 9


def make_folder(root, third=False, seed=0, **kwargs):
    """A small valid pair (or triplet) folder; GCP rows are id-major (id 1 left, id 1 right, ...)."""
    rng = np.random.default_rng(seed)
    views = ("left", "right", "third") if third else ("left", "right")
    images = {v: rng.integers(0, 256, SHAPES[v]).astype(float) for v in views}

    def inside(view, n):
        h, w = SHAPES[view]
        return np.column_stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)])

    xyz = np.column_stack([rng.uniform(359700, 360100, N_GCP), rng.uniform(7651500, 7651900, N_GCP),
                           rng.uniform(2200, 2400, N_GCP)])
    ids = np.repeat([f"g{k + 1}" for k in range(N_GCP)], len(views))
    image = np.tile(views, N_GCP)
    uv = np.vstack([inside(v, 1) for v in image])
    gcps = GroundControl(ids, np.repeat(xyz, len(views), axis=0), image, uv)
    folder = write_pair(
        root / ("triplet" if third else "pair"), images["left"], images["right"],
        (inside("left", N_TIE), inside("right", N_TIE)), gcps,
        third=images.get("third"), tiepoints_third=(inside("left", N_TIE), inside("third", N_TIE)) if third else None,
        **kwargs,
    )
    return folder, images, gcps


@pytest.fixture
def pair(tmp_path):
    return make_folder(tmp_path, crs="EPSG:32740", dem_resolution=0.5)[0]


@pytest.fixture
def triplet(tmp_path):
    return make_folder(tmp_path, third=True)[0]


def edit_line(path, line, text):
    lines = path.read_text().splitlines()
    lines[line - 1] = text
    path.write_text("\n".join(lines) + "\n")


def field_at(path, line, column):
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    return lines[line - 1].split(",")[header.index(column)]


def set_field(path, line, column, value):
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    fields = lines[line - 1].split(",")
    fields[header.index(column)] = value
    edit_line(path, line, ",".join(fields))


# ------------------------------------------------------------------ round trips


def test_write_then_read_pair(tmp_path):
    grid = GeoGrid(359700.0, 7651900.0, 1.0, 8, 6, 32740)
    cameras = {"left": np.arange(12.0).reshape(3, 4) + 1, "right": np.eye(3, 4)}
    folder, images, gcps = make_folder(
        tmp_path, crs=32740, dem_resolution=0.5, extra_yaml={"matching": {"window": 9}, "dem.fill_max_px": 3},
        truth_dem=(np.full(grid.shape, 2300.0), grid), truth_cameras=cameras,
    )
    pair = read_pair(folder)
    assert pair.views == ("left", "right") and pair.third is None and pair.tiepoints_third is None
    np.testing.assert_array_equal(pair.left.data, images["left"])
    np.testing.assert_array_equal(pair.right.data, images["right"])
    assert pair.left.bits == 8 and pair.left.path == folder / "left.tif"
    assert pair.crs_epsg == 32740 and pair.dem_resolution == 0.5
    assert pair.config_overrides == {"matching": {"window": 9}, "dem.fill_max_px": 3}
    np.testing.assert_array_equal(pair.gcps.ids, gcps.ids)
    np.testing.assert_array_equal(pair.gcps.image, gcps.image)
    np.testing.assert_allclose(pair.gcps.world_xyz, gcps.world_xyz, atol=5e-5)
    np.testing.assert_allclose(pair.gcps.uv, gcps.uv, atol=5e-7)
    assert [t.shape for t in pair.tiepoints] == [(N_TIE, 2), (N_TIE, 2)]
    assert pair.truth_cameras_path == folder / "truth" / "cameras.json"
    np.testing.assert_array_equal(pair.truth_cameras["left"], cameras["left"])
    dem, got = read_geotiff(pair.truth_dem)
    assert got == grid and np.all(dem == 2300.0)
    assert pair.ref_dsm is None


def test_written_files_follow_the_contract(tmp_path):
    folder, _, gcps = make_folder(tmp_path, third=True, crs="EPSG:32631")
    assert (folder / "tiepoints.csv").read_text().splitlines()[0] == "u_left,v_left,u_right,v_right"
    assert (folder / "tiepoints_third.csv").read_text().splitlines()[0] == "u_left,v_left,u_third,v_third"
    gcp_lines = (folder / "gcps.csv").read_text().splitlines()
    assert gcp_lines[0] == "id,x,y,z,image,u,v" and len(gcp_lines) == 1 + len(gcps)
    first = gcp_lines[1].split(",")
    assert first[0] == "g1" and first[4] == "left"
    assert len(first[1].split(".")[1]) == 4 and len(first[5].split(".")[1]) == 6  # %.4f metres, %.6f pixels
    assert yaml.safe_load((folder / "pair.yaml").read_text()) == {"crs": "EPSG:32631"}
    assert sorted(p.name for p in folder.iterdir()) == [
        "gcps.csv", "left.tif", "pair.yaml", "right.tif", "third.tif", "tiepoints.csv", "tiepoints_third.csv"]


def test_write_keeps_sixteen_bits(tmp_path):
    folder, _, _ = make_folder(tmp_path, bits=16)
    assert read_image(folder / "left.tif").bits == 16


def test_triplet_views(triplet):
    pair = read_pair(triplet)
    assert pair.views == ("left", "right", "third") and pair.third.shape == SHAPES["third"]
    assert len(pair.gcps) == 3 * N_GCP and pair.tiepoints_third[1].shape == (N_TIE, 2)
    ids, xyz, uv = pair.gcps.by_point(pair.views)
    assert list(ids) == [f"g{k + 1}" for k in range(N_GCP)] and uv.shape == (N_GCP, 3, 2)
    np.testing.assert_array_equal(uv[:, 2], pair.gcps.select("third").uv)
    two = read_pair(triplet, views=("left", "right"))
    assert two.views == ("left", "right") and two.tiepoints_third is None
    assert set(two.gcps.image) == {"left", "right"} and len(two.gcps) == 2 * N_GCP


def test_by_point_marks_unobserved_views_with_nan():
    gcps = GroundControl(["b", "a", "b"], [[1, 2, 3], [4, 5, 6], [1, 2, 3]], ["left", "left", "right"],
                         [[1, 1], [2, 2], [3, 3]])
    ids, xyz, uv = gcps.by_point(("left", "right"))
    assert list(ids) == ["b", "a"]
    np.testing.assert_array_equal(xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(uv[0], [[1, 1], [3, 3]])
    assert np.all(np.isnan(uv[1, 1])) and np.all(uv[1, 0] == 2)


def test_header_whitespace_and_blank_lines_are_tolerated(pair):
    path = pair / "tiepoints.csv"
    edit_line(path, 1, " u_left , v_left,u_right ,v_right")
    path.write_text(path.read_text() + "\n\n")
    assert len(read_pair(pair).tiepoints[0]) == N_TIE


def test_image_formats_other_than_tif(pair):
    left = read_image(pair / "left.tif")
    (pair / "left.tif").unlink()
    write_image(pair / "left.png", left.data)
    assert read_pair(pair).left.path.name == "left.png"


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "line, column, value, message",
    [
        (3, "v_right", "abc", r"tiepoints.csv: line 3, column v_right: expected a number, got 'abc'"),
        (2, "u_left", "nan", r"tiepoints.csv: line 2, column u_left: expected a finite number, got 'nan'"),
        (5, "u_right", "-inf", r"tiepoints.csv: line 5, column u_right: expected a finite number"),
        (4, "u_right", "61.0", r"tiepoints.csv: line 4: tie point \(61, .*\) is outside the right image \(60x50"),
        (6, "v_left", "-0.6", r"tiepoints.csv: line 6: tie point .* outside the left image"),
    ],
)
def test_bad_tiepoint_values(pair, line, column, value, message):
    set_field(pair / "tiepoints.csv", line, column, value)
    with pytest.raises(InputError, match=message):
        read_pair(pair)


@pytest.mark.parametrize(
    "header, message",
    [
        ("u_left,v_left,u_right,v_rihgt",
         r"line 1: expected the header u_left,v_left,u_right,v_right.*missing v_right"),
        ("u_left,v_left,u_right", "missing v_right"),
        ("u_left,v_left,u_right,v_right,score", "unexpected 'score'"),
        ("v_left,u_left,u_right,v_right", "out of order"),
        ("465.51,526.51,472.28,555.42", "missing u_left"),
    ],
)
def test_bad_tiepoint_header(pair, header, message):
    edit_line(pair / "tiepoints.csv", 1, header)
    with pytest.raises(InputError, match=message) as err:
        read_pair(pair)
    assert "tiepoints.csv" in str(err.value)


def test_tiepoint_row_with_missing_field(pair):
    edit_line(pair / "tiepoints.csv", 4, "1.0,2.0,3.0")
    with pytest.raises(InputError, match=r"tiepoints.csv: line 4: expected 4 comma-separated values .*got 3"):
        read_pair(pair)


def test_too_few_tiepoints(pair):
    path = pair / "tiepoints.csv"
    path.write_text("\n".join(path.read_text().splitlines()[:4]) + "\n")
    with pytest.raises(InputError, match="tiepoints.csv: at least 4 tie points are needed, got 3"):
        read_pair(pair)


def test_empty_tiepoints_file(pair):
    (pair / "tiepoints.csv").write_text("")
    with pytest.raises(InputError, match="tiepoints.csv: empty file; expected tie points"):
        read_pair(pair)


def test_missing_gcps(pair):
    (pair / "gcps.csv").unlink()
    with pytest.raises(InputFileError, match=r"gcps.csv: file not found; expected .* with header"):
        read_pair(pair)


def test_missing_tiepoints_are_left_to_the_matcher(pair, triplet):
    (pair / "tiepoints.csv").unlink()
    assert read_pair(pair).tiepoints is None
    (triplet / "tiepoints_third.csv").unlink()
    read = read_pair(triplet)
    assert read.tiepoints_third is None and len(read.tiepoints[0]) >= 4


@pytest.mark.parametrize(
    "line, column, value, message",
    [
        (4, "image", "middle", r"gcps.csv: line 4, column image: expected 'left' or 'right', got 'middle'"),
        (5, "image", "third", r"gcps.csv: line 5, column image: 'third' but the folder has no third image"),
        (6, "z", "high", r"gcps.csv: line 6, column z: expected a number, got 'high'"),
        (7, "x", "inf", r"gcps.csv: line 7, column x: expected a finite number"),
        (2, "id", "", r"gcps.csv: line 2, column id: expected a point id"),
        (8, "u", "64.2", r"gcps.csv: line 8: GCP observation \(64.2, .*\) is outside the left image"),
        (9, "v", "55", r"gcps.csv: line 9: GCP observation .* outside the right image"),
        (3, "y", "7651000.0", r"gcps.csv: line 3: GCP 'g1' has x, y, z = .* but line 2 gives .* same world"),
    ],
)
def test_bad_gcp_values(pair, line, column, value, message):
    set_field(pair / "gcps.csv", line, column, value)
    with pytest.raises(InputError, match=message):
        read_pair(pair)


def test_duplicated_gcp_observation_names_both_lines(pair):
    path = pair / "gcps.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines + [lines[3]]) + "\n")
    duplicate = len(lines) + 1
    with pytest.raises(InputError, match=rf"gcps.csv: line {duplicate}: GCP 'g2' is observed in the left image "
                                         rf"twice \(lines 4 and {duplicate}\)"):
        read_pair(pair)


def test_too_few_gcp_ids(pair):
    path = pair / "gcps.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:1 + 2 * 7]) + "\n")
    with pytest.raises(InputError, match="gcps.csv: at least 8 distinct GCP ids are needed, got 7"):
        read_pair(pair)


def test_third_rows_are_ignored_when_third_is_not_used_but_checked_when_it_is(triplet):
    set_field(triplet / "gcps.csv", 4, "u", "500")  # line 4: g1 in the third image
    assert len(read_pair(triplet, views=("left", "right")).gcps) == 2 * N_GCP
    with pytest.raises(InputError, match="gcps.csv: line 4: GCP observation .* outside the third image"):
        read_pair(triplet)


@pytest.mark.parametrize(
    "text, error, message",
    [
        ("crs: WGS84\n", InputError, r"pair.yaml: crs: expected 'EPSG:<code>'.* got 'WGS84'"),
        ("crs: EPSG:4326\n", InputError, r"pair.yaml: crs: EPSG:4326 \(WGS 84\) is a geographic"),
        ("crs: 32740\n", InputError, r"pair.yaml: crs: expected .* got 32740"),
        ("dem_resolution: -1\n", InputError,
         r"pair.yaml: dem_resolution: expected a positive number of metres, got -1"),
        ("dem_resolution: abc\n", InputError, r"pair.yaml: dem_resolution: .* got 'abc'"),
        ("dem_resolution: true\n", InputError, r"pair.yaml: dem_resolution: .* got True"),
        ("dem_resolution: .nan\n", InputError, r"pair.yaml: dem_resolution: .* got nan"),
        ("crs: EPSG:32740\n  bad: [\n", InputFileError, r"pair.yaml: line \d+: not valid YAML"),
        ("- a\n- b\n", InputError, r"pair.yaml: expected a mapping of keys .* got a list"),
        ("1: 2\n", InputError, r"pair.yaml: keys must be strings, got 1"),
    ],
)
def test_bad_pair_yaml(pair, text, error, message):
    (pair / "pair.yaml").write_text(text)
    with pytest.raises(error, match=message):
        read_pair(pair)


def test_pair_yaml_optional_and_local(pair):
    (pair / "pair.yaml").write_text("crs: local\n")
    p = read_pair(pair)
    assert p.crs_epsg is None and p.dem_resolution is None and p.config_overrides == {}
    (pair / "pair.yaml").unlink()
    assert read_pair(pair).crs_epsg is None
    (pair / "pair.yaml").write_text("# only a comment\n")
    assert read_pair(pair).config_overrides == {}


def test_ambiguous_and_missing_images(pair):
    write_image(pair / "left.png", np.zeros((4, 4)))
    with pytest.raises(InputFileError, match=r"the left image is ambiguous \(left.png, left.tif\)"):
        read_pair(pair)
    (pair / "left.png").unlink()
    (pair / "right.tif").unlink()
    with pytest.raises(InputFileError, match=r"pair: no right image; expected right.<ext>"):
        read_pair(pair)


def test_corrupt_image_is_named(pair):
    (pair / "right.tif").write_bytes(b"II*\x00" + b"\x00" * 20)
    with pytest.raises(InputFileError, match=r"right.tif: not a readable TIFF"):
        read_pair(pair)


def test_bad_views_and_missing_folder(pair, tmp_path):
    with pytest.raises(InputFileError, match="views include 'third' but there is no third"):
        read_pair(pair, views=("left", "right", "third"))
    with pytest.raises(InputError, match=r"views: expected \('left', 'right'\) or"):
        read_pair(pair, views=("right", "left"))
    with pytest.raises(InputFileError, match="nowhere: pair folder not found"):
        read_pair(tmp_path / "nowhere")


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", r"cameras.json: line 1: not valid JSON"),
        ('{"left": [[1, 2, 3]], "right": []}', r"cameras.json: left: expected a 3x4 matrix"),
        ('{"left": [[1, 2, 3, 4], [1, 2, 3, 4], [1, 2, 3, 4]]}', r"cameras.json: expected cameras 'left' and 'right'"),
        ("[1, 2]", r"cameras.json: expected a JSON object"),
    ],
)
def test_bad_truth_cameras_are_left_out_saying_why(pair, content, message):
    """The truth is optional: a bad truth file does not stop reading the pair, its problem is kept."""
    (pair / "truth").mkdir()
    (pair / "truth" / "cameras.json").write_text(content)
    read = read_pair(pair)
    assert read.truth_cameras is None and re.search(message, read.truth_problem)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(crs="WGS84"), "write_pair: crs: expected"),
        (dict(dem_resolution=0), "write_pair: dem_resolution"),
        (dict(dem_resolution=True), "write_pair: dem_resolution"),
        (dict(extra_yaml={"crs": "EPSG:1"}), "set by its own argument"),
        (dict(extra_yaml={"matching.window": np.int64(9)}), "values must be plain YAML values"),
        (dict(truth_cameras={"left": np.eye(3)}), r"truth_cameras: 'left': expected a finite 3x4"),
    ],
)
def test_write_pair_rejects(tmp_path, kwargs, message):
    with pytest.raises(InputError, match=message):
        make_folder(tmp_path, **kwargs)


def test_write_pair_rejects_bad_gcp_ids_and_views(tmp_path):
    images = np.zeros((10, 10))
    tie = np.zeros((4, 4))
    with pytest.raises(InputError, match="id 'a,b' must be non-empty, without commas"):
        write_pair(tmp_path / "x", images, images, tie, GroundControl(["a,b"], [[0, 0, 0]], ["left"], [[1, 1]]))
    with pytest.raises(InputError, match="image 'third' is not one of"):
        write_pair(tmp_path / "x", images, images, tie, GroundControl(["a"], [[0, 0, 0]], ["third"], [[1, 1]]))
    with pytest.raises(InputError, match="third and tiepoints_third must be given together"):
        write_pair(tmp_path / "x", images, images, tie, GroundControl([], np.empty((0, 3)), [], np.empty((0, 2))),
                   third=images)


# ------------------------------------------------------------------ the real data


def test_shared_pleiades_pair(shared_data):
    pair = read_pair(shared_data / "pleiades_pair")
    assert pair.views == ("left", "right")
    assert pair.left.bits == 16 and pair.left.shape == (1024, 1024)
    assert 1000 < pair.left.data.max() < 4096  # 12-bit data in uint16
    assert pair.crs_epsg == 32740 and pair.dem_resolution == 0.5 and pair.config_overrides == {}
    assert len(pair.tiepoints[0]) == 5 and len(pair.gcps) == 24
    assert len(set(pair.gcps.ids)) == 12
    assert pair.ref_dsm.name == "ref_dsm.tif" and pair.truth_dem is None
    assert pair.truth_cameras_path.name == "cameras_fit.json"
    assert set(pair.truth_cameras) == {"left", "right"}


def test_shared_pleiades_triplet(shared_data):
    pair = read_pair(shared_data / "pleiades_triplet")
    assert pair.views == ("left", "right", "third") and pair.crs_epsg == 32631
    assert len(pair.tiepoints_third[0]) == 5 and len(pair.gcps) == 36
    ids, xyz, uv = pair.gcps.by_point(pair.views)
    assert len(ids) == 12 and not np.isnan(uv).any()
    # The fitted cameras reproject the GCPs to their observations (RMS 0.01-0.02 px by the data README).
    for i, view in enumerate(pair.views):
        P = pair.truth_cameras[view]
        x = np.hstack([xyz, np.ones((len(xyz), 1))]) @ P.T
        assert np.abs(x[:, :2] / x[:, 2:] - uv[:, i]).max() < 0.1  # measured 0.014-0.027 px
    two = read_pair(shared_data / "pleiades_triplet", views=("left", "right"))
    assert two.third is None and len(two.gcps) == 24
