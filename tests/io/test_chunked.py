"""The chunk writers' shared life (stereo.io.chunked): a failure leaves no file and no temporary, an existing file
is never replaced, a closed writer takes no chunk."""

from __future__ import annotations

import errno
from pathlib import Path

import laspy
import numpy as np
import pytest

import stereo.io.chunked as chunked
from stereo.errors import InputError, InputFileError
from stereo.io.las import LasWriter
from stereo.io.matches import MatchesWriter
from stereo.io.ply import PlyWriter, read_ply

N = 1000


def cloud(n=N, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([359700.0, 7651500.0, 2200.0], [360200.0, 7652000.0, 2400.0], (n, 3))
    return xyz, rng.integers(0, 65536, n).astype(np.uint16), rng.uniform(0.6, 1.0, n)


def ply_writer(path):
    return PlyWriter(path, fields=("score",), rgb=True)


def ply_chunk(writer, xyz, grey, score):
    writer.append(xyz, rgb=np.repeat((grey >> 8).astype(np.uint8)[:, None], 3, axis=1), score=score)


def las_writer(path):
    return LasWriter(path, offsets_from=cloud()[0], extra_names=("score",), crs_wkt=None)


def las_chunk(writer, xyz, grey, score):
    writer.append(xyz, grey, {"score": score})


def csv_writer(path):
    return MatchesWriter(path, "u_left,v_left,u_right,v_right,score")


def csv_chunk(writer, xyz, _grey, score):
    writer.append(xyz[:, :2], xyz[:, 1:], score)


WRITERS = {
    "points.ply": (ply_writer, ply_chunk, lambda p: len(read_ply(p)["x"])),
    "points.laz": (las_writer, las_chunk, lambda p: laspy.read(p).header.point_count),
    "matches.csv": (csv_writer, csv_chunk, lambda p: len(p.read_text().splitlines()) - 1),
}


@pytest.fixture(params=list(WRITERS))
def writer(request):
    return request.param, *WRITERS[request.param]


def test_chunks_then_close_give_every_point(tmp_path, writer):
    name, make, append, count = writer
    xyz, grey, score = cloud()
    with make(tmp_path / name) as out:
        for part in np.array_split(np.arange(N), 3):
            append(out, xyz[part], grey[part], score[part])
    assert out.close() == tmp_path / name  # closing again is harmless
    assert count(tmp_path / name) == N
    assert [p.name for p in tmp_path.iterdir()] == [name]
    with pytest.raises(InputError, match="writer is closed; it writes no more"):
        append(out, xyz, grey, score)


def test_an_exception_in_the_body_removes_the_partial_file_and_temporaries(tmp_path, writer):
    name, make, append, _ = writer
    xyz, grey, score = cloud()
    with pytest.raises(KeyboardInterrupt):
        with make(tmp_path / name) as out:
            append(out, xyz, grey, score)
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="writer is aborted; it writes no more"):
        out.close()


def test_an_interrupt_while_finishing_removes_the_partial_file(tmp_path, writer, monkeypatch):
    name, make, append, _ = writer
    xyz, grey, score = cloud()
    out = make(tmp_path / name)
    append(out, xyz, grey, score)

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(out, "_finish", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with out:
            pass
    assert list(tmp_path.iterdir()) == []


def test_an_existing_file_is_never_replaced(tmp_path, writer):
    name, make, _, _ = writer
    (tmp_path / name).write_text("the user's")
    with pytest.raises(InputFileError, match=f"{name}: exists; a .* writer makes a new file and replaces none"):
        make(tmp_path / name)
    assert [p.name for p in tmp_path.iterdir()] == [name] and (tmp_path / name).read_text() == "the user's"


class FullDisk:
    """A file on a disk with ``room`` bytes left: the write that would pass it fails."""

    def __init__(self, fh, room):
        self._fh, self._room = fh, room

    def write(self, data):
        self._room -= len(memoryview(data).cast("B"))
        if self._room < 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self._fh.write(data)

    def __getattr__(self, name):
        return getattr(self._fh, name)


@pytest.mark.parametrize("room", [0, 2000])
def test_a_full_disk_names_the_file_and_leaves_nothing(tmp_path, writer, monkeypatch, room):
    """The disk full at once (the first write fails: a header, or PLY's body) or after 2000 bytes (a chunk
    fails or, for LAZ, whose compressor holds 50 000 points, the close)."""
    name, make, append, _ = writer
    xyz, grey, score = cloud()
    monkeypatch.setattr(chunked, "open", lambda *args, **kwargs: FullDisk(open(*args, **kwargs), room),
                        raising=False)
    with pytest.raises(InputFileError, match=rf"{name}: cannot write \w+ \(No space left on device\)"):
        with make(tmp_path / name) as out:
            append(out, xyz, grey, score)
    assert list(tmp_path.iterdir()) == []


def test_an_unwritable_folder_names_the_file(tmp_path, writer):
    name, make, _, _ = writer
    with pytest.raises(InputFileError, match=rf"missing[/\\]{name}: cannot write \w+ \(No such file or directory\)"):
        make(tmp_path / "missing" / name)
    assert list(tmp_path.iterdir()) == []


def test_temporaries_are_hidden_beside_the_target(tmp_path):
    with PlyWriter(tmp_path / "points.ply") as ply:
        ply.append(cloud(3)[0])
        (part,) = tmp_path.iterdir()
        assert part.name.startswith(".points.ply.part-") and part.parent == tmp_path
    assert [p.name for p in tmp_path.iterdir()] == ["points.ply"]
    assert Path(ply.path).stat().st_size > 0
