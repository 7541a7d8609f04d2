"""Binary PLY point clouds (stereo.io.ply)."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import InputError, InputFileError
from stereo.io.ply import PlyWriter, read_ply, write_ply


def utm_points(n=500, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([
        rng.uniform(359700.0, 360200.0, n), rng.uniform(7651500.0, 7652000.0, n), rng.uniform(2200.0, 2400.0, n),
    ])


def coloured_cloud(n, seed=0):
    """UTM points, their grey colours and ``score``, ``sigma`` fields."""
    rng = np.random.default_rng(seed)
    grey = rng.integers(0, 256, n).astype(np.uint8)
    return utm_points(n, seed), np.column_stack([grey, grey, grey]), {"score": rng.uniform(0.6, 1.0, n),
                                                                      "sigma": rng.uniform(0.0, 0.05, n)}


def reference_ply(xyz, rgb, fields) -> bytes:
    """The bytes of points.ply spelled out from the format (the module's docstring), independently of the writer:
    the header, then little-endian records of double x, y, z, one float a field and uchar red, green, blue."""
    header = ["ply", "format binary_little_endian 1.0", "comment written by stereo", f"element vertex {len(xyz)}",
              "property double x", "property double y", "property double z",
              *(f"property float {name}" for name in fields), "property uchar red", "property uchar green",
              "property uchar blue", "end_header", ""]
    body = b"".join(
        np.float64(x).tobytes() + np.float64(y).tobytes() + np.float64(z).tobytes()
        + b"".join(np.float32(fields[name][i]).tobytes() for name in fields) + bytes(rgb[i].tolist())
        for i, (x, y, z) in enumerate(xyz)
    )
    return "\n".join(header).encode("ascii") + body


def chunks(n, sizes):
    """Index arrays of consecutive chunks of ``sizes`` (the rest in a last chunk) covering ``range(n)``."""
    edges = np.cumsum([0, *sizes])
    return [np.arange(a, b) for a, b in zip(edges[:-1], edges[1:])] + [np.arange(edges[-1], n)]


def test_round_trip_keeps_utm_coordinates_exact(tmp_path):
    xyz = utm_points()
    score = np.random.default_rng(1).uniform(0.6, 1.0, len(xyz))
    back = read_ply(write_ply(tmp_path / "points.ply", xyz, score=score))
    assert list(back) == ["x", "y", "z", "score"]
    got = np.column_stack([back["x"], back["y"], back["z"]])
    np.testing.assert_allclose(got, xyz, rtol=0, atol=1e-9)
    assert back["score"].dtype == np.float32
    np.testing.assert_allclose(back["score"], score, rtol=1e-7)
    # Why float64: the same northings in float32 are off by up to a quarter of a metre.
    assert np.abs(xyz[:, 1].astype(np.float32) - xyz[:, 1]).max() > 0.1


def test_header_and_size(tmp_path):
    path = write_ply(tmp_path / "p.ply", utm_points(7), score=np.ones(7), count=np.arange(7))
    raw = path.read_bytes()
    header, _, body = raw.partition(b"end_header\n")
    text = header.decode("ascii")
    assert text.startswith("ply\nformat binary_little_endian 1.0\n")
    assert "element vertex 7\n" in text
    for line in ("property double x", "property double y", "property double z", "property float score",
                 "property float count"):
        assert line in text
    assert len(body) == 7 * (3 * 8 + 2 * 4)


def test_empty_cloud(tmp_path):
    back = read_ply(write_ply(tmp_path / "e.ply", np.empty((0, 3)), score=np.empty(0)))
    assert back["x"].shape == (0,) and back["score"].shape == (0,)


@pytest.mark.parametrize(
    "xyz, fields, message",
    [
        (np.zeros((5, 2)), {}, r"xyz: expected an \(N, 3\) array"),
        (np.zeros((5, 3)), {"score": np.zeros(4)}, r"score: expected shape \(5,\)"),
        (np.zeros((5, 3)), {"x": np.zeros(5)}, "not a usable property name"),
        (np.zeros((5, 3)), {"bad name": np.zeros(5)}, "not a usable property name"),
    ],
)
def test_write_rejects(tmp_path, xyz, fields, message):
    with pytest.raises(InputError, match=message):
        write_ply(tmp_path / "p.ply", xyz, **fields)


def test_read_rejects_truncated_and_non_ply(tmp_path):
    path = write_ply(tmp_path / "t.ply", utm_points(10))
    path.write_bytes(path.read_bytes()[:-5])
    with pytest.raises(InputFileError, match="t.ply: truncated PLY"):
        read_ply(path)
    (tmp_path / "n.ply").write_text("solid ascii stl\n")
    with pytest.raises(InputFileError, match="n.ply: not a PLY file"):
        read_ply(tmp_path / "n.ply")
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(InputFileError, match="expected binary"):
        read_ply(tmp_path / "a.ply")


def test_chunks_make_the_file_of_the_whole_cloud_byte_for_byte(tmp_path):
    xyz, rgb, fields = coloured_cloud(300)
    expected = reference_ply(xyz, rgb, fields)
    assert write_ply(tmp_path / "whole.ply", xyz, rgb=rgb, **fields).read_bytes() == expected
    with PlyWriter(tmp_path / "chunked.ply", fields=("score", "sigma"), rgb=True) as ply:
        for part in chunks(len(xyz), [1, 0, 120, 57]):  # a one-point and an empty chunk among them
            ply.append(xyz[part], rgb=rgb[part], **{name: col[part] for name, col in fields.items()})
        assert [p.name[:18] for p in tmp_path.glob(".*")] == [".chunked.ply.part-"]  # the body, beside the target
    assert ply.count == 300
    assert (tmp_path / "chunked.ply").read_bytes() == expected
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chunked.ply", "whole.ply"]  # the temporary is gone


def test_no_chunk_and_one_point(tmp_path):
    with PlyWriter(tmp_path / "none.ply", fields=("score",)):
        pass
    assert (tmp_path / "none.ply").read_bytes() == write_ply(tmp_path / "e.ply", np.empty((0, 3)),
                                                             score=np.empty(0)).read_bytes()
    assert read_ply(tmp_path / "none.ply")["score"].shape == (0,)
    xyz, rgb, fields = coloured_cloud(1, seed=4)
    with PlyWriter(tmp_path / "one.ply", fields=fields, rgb=True) as ply:
        ply.append(xyz, rgb=rgb, **fields)
    assert (tmp_path / "one.ply").read_bytes() == reference_ply(xyz, rgb, fields)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"fields": {"score": np.zeros(4)}}, "the chunk lacks the field 'sigma'"),
        ({"fields": {"score": np.zeros(4), "sigma": np.zeros(4), "views": np.zeros(4)}},
         "the chunk has the field 'views'"),
        ({"rgb": None}, "the chunk lacks rgb"),
        ({"fields": {"score": np.zeros(4), "sigma": np.zeros(3)}}, r"sigma: expected shape \(4,\)"),
    ],
)
def test_a_chunk_of_other_fields_is_refused_and_leaves_no_file(tmp_path, change, message):
    good = {"xyz": utm_points(4), "rgb": np.zeros((4, 3), np.uint8), "fields": {"score": np.ones(4),
                                                                                "sigma": np.ones(4)}}
    chunk = {**good, **change}
    with pytest.raises(InputError, match=message) as raised:
        with PlyWriter(tmp_path / "p.ply", fields=("score", "sigma"), rgb=True) as ply:
            ply.append(good["xyz"], rgb=good["rgb"], **good["fields"])
            ply.append(chunk["xyz"], rgb=chunk["rgb"], **chunk["fields"])
    assert "p.ply" in str(raised.value)
    assert list(tmp_path.iterdir()) == []


def test_a_writer_without_colours_refuses_them(tmp_path):
    with pytest.raises(InputError, match="the chunk has rgb; the file's points have no colours"):
        with PlyWriter(tmp_path / "p.ply") as ply:
            ply.append(utm_points(3), rgb=np.zeros((3, 3), np.uint8))
    with pytest.raises(InputError, match="repeat one"):
        PlyWriter(tmp_path / "p.ply", fields=("score", "score"))
    assert list(tmp_path.iterdir()) == []
