"""Binary PLY point clouds (stereo.io.ply)."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import InputError, InputFileError
from stereo.io.ply import read_ply, write_ply


def utm_points(n=500, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([
        rng.uniform(359700.0, 360200.0, n), rng.uniform(7651500.0, 7652000.0, n), rng.uniform(2200.0, 2400.0, n),
    ])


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
