"""The census transform and its Hamming cost against their definitions."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.match.census import census, census_offsets, hamming_cost


def direct_census(image, size):
    """Bit j set where neighbour j (row-major offsets, centre left out) is
    darker than the centre; edges mirrored with the edge pixel repeated."""
    offsets = census_offsets(size)
    r = int(offsets[-1])
    padded = np.pad(image, r, mode="symmetric")
    h, w = image.shape
    codes = np.zeros((h, w), np.uint64)
    for y in range(h):
        for x in range(w):
            bit = 0
            for dv in offsets:
                for du in offsets:
                    if du == 0 and dv == 0:
                        continue
                    if padded[y + r + dv, x + r + du] < image[y, x]:
                        codes[y, x] |= np.uint64(1) << np.uint64(bit)
                    bit += 1
    return codes


@pytest.mark.parametrize("size", [3, 5, 7, 9, 15])
def test_census_codes_match_the_definition(size):
    image = np.random.default_rng(size).random((13, 17)).astype(np.float32)
    codes = direct_census(image, size)
    planes = census(image, size)
    bits = len(census_offsets(size)) ** 2 - 1
    assert planes.shape == ((bits + 7) // 8, 13, 17)
    for j, plane in enumerate(planes):  # byte j holds bits 8 j to 8 j + 7
        assert np.array_equal(plane, (codes >> np.uint64(8 * j)) & np.uint64(255))


def test_offsets_are_every_pixel_up_to_7_then_7_spread_ones():
    assert census_offsets(5).tolist() == [-2, -1, 0, 1, 2]
    assert census_offsets(9).tolist() == [-4, -3, -1, 0, 1, 3, 4]
    assert census_offsets(15).tolist() == [-7, -5, -2, 0, 2, 5, 7]


def test_cost_is_blind_to_monotonic_grey_changes_and_finds_a_shift():
    rng = np.random.default_rng(1)
    image = rng.random((40, 50)).astype(np.float32)
    codes = census(image, 5)
    mask = np.ones_like(image)
    brighter = (3.0 * np.sqrt(image) + 0.2).astype(np.float32)  # order kept, contrast changed
    assert hamming_cost(codes, brighter, mask, 5).max() == 0.0
    shifted = np.roll(image, 1, axis=1)  # a different window everywhere
    inner = hamming_cost(codes, shifted, mask, 5)[5:-5, 5:-5]
    assert np.mean(inner < 0.15) < 0.05 and 0.4 < inner.mean() < 0.6  # random codes differ in about half their bits


def test_cost_is_one_where_the_window_leaves_the_target():
    image = np.random.default_rng(2).random((30, 30)).astype(np.float32)
    mask = np.ones_like(image)
    mask[:, 20:] = 0
    cost = hamming_cost(census(image, 5), image, mask, 5)
    assert (cost[:, 18:] == 1.0).all()  # within half a window of the unseen part
    assert (cost[:, :18] == 0.0).all()
