"""The dense stage tells which pyramid level (and tile) is running (issue 19)."""

from __future__ import annotations

from stereo.match.pipeline import match_pair
from stereo.progress import listening, tell

from .synthetic import make_pair


def test_the_dense_stage_tells_each_level_in_order():
    pair = make_pair(256, 10.0, 1.0, seed=1)
    heard: list[str] = []
    with listening(heard.append):
        result = match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2)
    levels = result.counts["pyramid_levels"]
    assert heard == [f"level {k} of {levels}" for k in range(1, levels + 1)]


def test_tiles_prefix_the_levels():
    pair = make_pair(256, 10.0, 1.0, seed=1)
    heard: list[str] = []
    with listening(heard.append):
        match_pair(pair.image1, pair.image2, pair.tie1, pair.tie2, tile=128)
    assert heard[0].startswith("tile 1 of 4, level 1 of ") and heard[-1].startswith("tile 4 of 4, level ")


def test_without_a_listener_nothing_is_told():
    tell("level 1 of 3")  # no listener: no effect, no error
    heard: list[str] = []
    with listening(heard.append):
        tell("level 1 of 3")
    tell("level 2 of 3")
    assert heard == ["level 1 of 3"]
