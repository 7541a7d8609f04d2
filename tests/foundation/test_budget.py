"""The memory ceiling and the tiling it chooses (stereo.budget)."""

from __future__ import annotations

import pytest

from stereo.budget import AUTO_TILE_PX, parse_memory, plan_tiling, tiled_estimate
from stereo.config import TilingConfig
from stereo.errors import ConfigError


@pytest.mark.parametrize("text, gb", [("2GB", 2.0), ("1500MB", 1.5), ("2", 2.0), ("1.5GiB", 1.5 * 2**30 / 1e9),
                                      ("0.5 g", 0.5)])
def test_memory_sizes_parse(text, gb):
    assert parse_memory(text) == pytest.approx(gb)


@pytest.mark.parametrize("text", ["", "two GB", "-1GB", "0", "2PB", "GB"])
def test_bad_memory_sizes_name_the_flag(text):
    with pytest.raises(ConfigError, match="--max-memory: expected a memory size"):
        parse_memory(text)


def test_small_images_are_matched_whole():
    plan = plan_tiling((1024, 1024), TilingConfig(), 2, 4e9)
    assert not plan.tiled and plan.workers == 1


def test_large_images_are_tiled_under_the_ceiling():
    plan = plan_tiling((8192, 8192), TilingConfig(), 1, 12e9)
    assert plan.tile_px == AUTO_TILE_PX and plan.estimate <= 12e9
    for workers in (1, 2):
        plan = plan_tiling((8192, 8192), TilingConfig(), workers, 2e9)
        assert plan.tiled and plan.estimate <= 2e9 and plan.tile_px % 256 == 0
    # Two workers fit in 2 GB only with smaller tiles than one.
    assert plan_tiling((8192, 8192), TilingConfig(), 2, 2e9).tile_px < plan_tiling((8192, 8192), TilingConfig(), 1,
                                                                                   2e9).tile_px


def test_a_whole_image_over_the_ceiling_is_tiled():
    plan = plan_tiling((1400, 1400), TilingConfig(), 1, 0.9e9)
    assert plan.tiled and plan.estimate <= 0.9e9


def test_a_given_tile_side_is_used():
    plan = plan_tiling((512, 512), TilingConfig(tile_px=128), 1, 4e9)
    assert plan.tile_px == 128
    assert not plan_tiling((2048, 2048), TilingConfig(tile_px=2048), 1, 12e9).tiled  # one tile: the whole image


def test_a_ceiling_too_small_for_one_tile_says_what_would_do():
    with pytest.raises(ConfigError, match=r"--max-memory: 0.3 GB is too small .* the smallest ceiling that would do "
                                          r"is 0.\d GB"):
        plan_tiling((8192, 8192), TilingConfig(), 1, 0.3e9)
    smallest = tiled_estimate(256, 1)
    assert plan_tiling((8192, 8192), TilingConfig(), 1, smallest).tile_px == 256


def test_three_views_are_matched_whole_or_refused():
    assert not plan_tiling((4096, 4096), TilingConfig(), 1, 12e9, can_tile=False).tiled
    with pytest.raises(ConfigError, match="three views are matched whole"):
        plan_tiling((8192, 8192), TilingConfig(), 1, 2e9, can_tile=False)
