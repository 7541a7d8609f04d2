"""Match tables (stereo.io.matches): chunk by chunk, the table np.savetxt writes of the whole."""

from __future__ import annotations

import io

import numpy as np
import pytest

from stereo.errors import InputError
from stereo.io.matches import MatchesWriter, write_matches

HEADER = "u_left,v_left,u_right,v_right,score"


def matches(n, seed=0):
    rng = np.random.default_rng(seed)
    uv1 = rng.uniform(0, 4000, (n, 2))
    return uv1, uv1 + rng.normal(0, 30, (n, 2)), rng.uniform(0.5, 1.0, n)


def savetxt(uv1, uv2, score) -> bytes:
    """The table as np.savetxt writes it: the format the files have always had."""
    out = io.StringIO()
    np.savetxt(out, np.column_stack([uv1, uv2, score]), fmt="%.3f,%.3f,%.3f,%.3f,%.4f", header=HEADER, comments="")
    return out.getvalue().encode("ascii")


def test_chunks_make_the_table_of_the_whole(tmp_path):
    uv1, uv2, score = matches(500)
    assert write_matches(tmp_path / "whole.csv", HEADER, uv1, uv2, score).read_bytes() == savetxt(uv1, uv2, score)
    with MatchesWriter(tmp_path / "matches.csv", HEADER) as table:
        for part in np.split(np.arange(500), [1, 1, 200]):  # a one-match and an empty chunk among them
            table.append(uv1[part], uv2[part], score[part])
    assert (tmp_path / "matches.csv").read_bytes() == savetxt(uv1, uv2, score)


def test_no_chunk_and_one_match(tmp_path):
    with MatchesWriter(tmp_path / "none.csv", HEADER):
        pass
    assert (tmp_path / "none.csv").read_bytes() == (HEADER + "\n").encode("ascii")
    one = matches(1, seed=3)
    assert write_matches(tmp_path / "one.csv", HEADER, *one).read_bytes() == savetxt(*one)


@pytest.mark.parametrize(
    "chunk, message",
    [
        ((np.zeros((3, 2)), np.zeros((2, 2)), np.zeros(3)), r"uv2: expected shape \(3, 2\), got \(2, 2\)"),
        ((np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 1))), r"score: expected shape \(3,\)"),
        ((np.zeros(3), np.zeros(3), np.zeros(3)), r"uv1: expected shape \(3, 2\)"),
    ],
)
def test_a_bad_chunk_is_refused_and_leaves_no_file(tmp_path, chunk, message):
    with pytest.raises(InputError, match=message):
        with MatchesWriter(tmp_path / "m.csv", HEADER) as table:
            table.append(*matches(4))
            table.append(*chunk)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="the header must be one line"):
        MatchesWriter(tmp_path / "m.csv", HEADER + "\nu,v")
