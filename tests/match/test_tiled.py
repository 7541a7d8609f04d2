"""Matching by tiles read by window (stereo.match.tiled) against the whole-image matcher and exact truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tifffile

from stereo.config import Config
from stereo.io.images import ImageSource
from stereo.io.pairfolder import read_pair
from stereo.match.pipeline import PairGeometry, match_pair
from stereo.match.pyramid import Radiometry, build_pyramid, mask_pyramid, normalize_radiometry, valid_mask
from stereo.geometry.residuals import epipolar_distance, onto_epipolar_lines
from stereo.match import tiled
from stereo.match.across import polish_geometry
from stereo.match.dense import DenseMatches
from stereo.match.tiled import (
    MATCH_FIELDS,
    KeptMatches,
    Tile,
    coarse_image,
    coarse_level,
    final_matches,
    match_files,
    plan_tiles,
    polished_geometry,
)

from .synthetic import skew, translated_pair

ROOT = Path(__file__).resolve().parents[2]
URBAN = ROOT / "sample_pairs" / "urban"


def test_radiometry_decides_as_the_whole_image_does():
    rng = np.random.default_rng(3)
    image = rng.integers(1, 4000, (120, 150)).astype(np.float32)
    image[:15] = 4000  # a saturated band: taken as no data
    image[:, :4] = 0
    r = Radiometry.of(image)
    assert r.clipped == 4000
    np.testing.assert_array_equal(r.mask(image), valid_mask(image))
    mask = valid_mask(image)
    np.testing.assert_array_equal(r.normalize(image, r.mask(image)), normalize_radiometry(image, mask))


def test_coarse_image_is_the_pyramid_level(tmp_path):
    rng = np.random.default_rng(0)
    image = (rng.random((700, 530)) * 200 + 20).astype(np.uint8)
    image[:, :37] = 0  # no data at the left
    path = tmp_path / "big.tif"
    tifffile.imwrite(path, image, tile=(128, 128))
    with ImageSource(path) as source:
        coarse = coarse_image(source, 2)
    pyramid = build_pyramid(image.astype(np.float32), 3)
    np.testing.assert_allclose(coarse.image, pyramid[2], atol=1e-3)
    masks = mask_pyramid(image != 0, 3)
    # Valid exactly where the level's kernels saw valid pixels only: within a pixel of mask_pyramid's border.
    assert np.mean(coarse.mask != masks[2]) < 0.02
    assert not np.any(coarse.mask[:, :8])


def test_coarse_level_has_at_most_the_pixels():
    assert coarse_level((1000, 1000), 1_000_000) == 0
    assert coarse_level((8192, 8192), 1_000_000) == 4
    assert coarse_level((3000, 5000), 1_000_000) == 2


def test_geometry_of_a_coarse_level_maps_to_level_zero():
    rng = np.random.default_rng(1)
    M = np.array([[1.1, 0.05, 30.0], [-0.04, 0.95, -12.0], [1e-5, 2e-5, 1.0]])
    uv = rng.uniform(0, 2000, (50, 2))
    level = 3
    k = 2.0**level
    # M at level 3: u3' = S M S^-1 u3, S = diag(1/8, 1/8, 1).
    S = np.diag([1 / k, 1 / k, 1.0])
    M3 = S @ M @ np.linalg.inv(S)
    Q = rng.normal(size=(3, 3))
    Q3 = np.linalg.inv(S).T @ Q @ np.linalg.inv(S)
    g = PairGeometry(M3, Q3, np.array([1.0, 2.0, 1.0]), uv / k, np.ones(50), uv[:4] / k, uv[:4] / k,
                     np.ones(4, bool), {}, [])
    g0 = g.at_level_zero(level)
    np.testing.assert_allclose(g0.M_I, M / M[2, 2], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.abs(g0.Q), np.abs(Q / np.linalg.norm(Q)), atol=1e-9)
    np.testing.assert_allclose(g0.seed_uv, uv)
    np.testing.assert_allclose(g0.seed_t, np.full(50, k))


@pytest.fixture(scope="module")
def urban_both(tmp_path_factory):
    pair = read_pair(URBAN)
    config = Config()
    whole = match_pair(pair.left.data, pair.right.data, *pair.tiepoints, config)
    cache = tmp_path_factory.mktemp("tiles")
    tiled = match_files((pair.left.path, pair.right.path), *pair.tiepoints, config, 192, cache)
    every = KeptMatches.concatenate([final_matches(f, tiled.Q) for f in tiled.files])
    return pair, whole, tiled, every


def test_tiles_cover_the_image_once(urban_both):
    pair, whole, tiled, _ = urban_both
    regions = np.array([t.region for t in tiled.tiles])
    area = np.sum((regions[:, 2] - regions[:, 0]) * (regions[:, 3] - regions[:, 1]))
    assert area == pair.left.width * pair.left.height
    for t in tiled.tiles:
        a0, b0, a1, b1 = t.window1
        c0, r0, c1, r1 = t.region
        assert a0 <= c0 and b0 <= r0 and a1 >= c1 and b1 >= r1
        assert a0 % 2 == 0 and b0 % 2 == 0  # on the whole image's grid and pyramid


def _same_pixels(uv_a: np.ndarray, rows_a: np.ndarray, uv_b: np.ndarray, rows_b: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``rows_a`` and ``rows_b`` whose points ``uv_a``, ``uv_b`` are the same pixel."""
    index = {tuple(p): i for i, p in zip(rows_a, np.rint(uv_a[rows_a]).astype(int).tolist())}
    pairs = [(index[tuple(p)], j) for j, p in zip(rows_b, np.rint(uv_b[rows_b]).astype(int).tolist())
             if tuple(p) in index]
    return np.array(pairs, int).reshape(-1, 2).T


def test_tiled_matches_equal_the_whole_image_matches(urban_both):
    _, whole, tiled, every = urban_both
    # As many matches, mostly the same grid points (the semi-global aggregation at parallax steps runs its
    # paths within a tile, so near steps a few choices differ), the same parallax to a fraction of a pixel.
    grid_whole, grid_every = np.flatnonzero(whole.measured), np.flatnonzero(~every.fill)
    assert abs(len(grid_every) - len(grid_whole)) < 0.03 * len(grid_whole)
    a, b = _same_pixels(whole.uv1, grid_whole, every.uv1, grid_every)
    assert len(a) > 0.9 * len(grid_whole)
    diff = np.linalg.norm(whole.uv2[a] - every.uv2[b], axis=1)
    # The retries' matches hang on their neighbourhoods, which tiles cut: the first searches' agree closer.
    first = ~whole.retried[a] & ~every.retried[b]
    assert np.median(diff[first]) < 0.1 and np.mean(diff[first] > 1.0) < 0.02
    assert np.median(diff) < 0.1 and np.mean(diff > 1.0) < 0.04
    # The fill points lie around the grid points that failed, after the retries, which tiles cut: about as
    # many, and where both have one, the same match.
    fill_whole, fill_every = np.flatnonzero(whole.fill), np.flatnonzero(every.fill)
    assert abs(len(fill_every) - len(fill_whole)) < 0.05 * len(fill_whole)
    a, b = _same_pixels(whole.uv1, fill_whole, every.uv1, fill_every)
    diff = np.linalg.norm(whole.uv2[a] - every.uv2[b], axis=1)
    assert len(a) > 0.4 * len(fill_whole)
    first = ~whole.retried[a] & ~every.retried[b]
    assert np.median(diff[first]) < 0.15 and np.mean(diff[first] > 1.0) < 0.08
    assert np.median(diff) < 0.2 and np.mean(diff > 1.0) < 0.12
    # Q refitted to the sample puts the whole image's matches on its lines as well.
    assert np.median(epipolar_distance(tiled.Q, whole.uv1, whole.uv2)) < 0.1


def test_second_window_reaches_the_parallax(urban_both):
    pair, _, tiled, every = urban_both
    geometry = PairGeometry(tiled.M_I, tiled.Q, np.array([0, 0, 1.0]), every.uv1[::50], np.zeros(len(every.uv1[::50])),
                            np.empty((0, 2)), np.empty((0, 2)), np.empty(0, bool), {}, [])
    for t in plan_tiles(pair.left.shape, pair.right.shape, geometry, Config().matching, 192):
        p0, q0, p1, q1 = t.window2
        c0, r0, c1, r1 = t.region
        inside = ((every.uv1[:, 0] >= c0) & (every.uv1[:, 0] < c1) & (every.uv1[:, 1] >= r0)
                  & (every.uv1[:, 1] < r1))
        uv2 = every.uv2[inside]
        assert np.all((uv2[:, 0] >= p0) & (uv2[:, 0] < p1) & (uv2[:, 1] >= q0) & (uv2[:, 1] < q1))


def test_tiled_polish_brings_a_wrong_q_onto_the_true_lines_as_the_whole_image_polish(tmp_path, monkeypatch):
    """A ``Q`` turned 1.5 degrees off the true lines (1 px or more at the
    matches): polished on central chips of four tiles (a 100-px square of
    each, the images read again from their files), it puts the true matches
    within a tenth of a pixel of its lines, as the whole-image polish does,
    and ``M_I`` is compatible with it."""
    angle = 0.2
    image1, image2, Q, match, _ = translated_pair(300, angle, seed=4)
    paths = (str(tmp_path / "a.tif"), str(tmp_path / "b.tif"))
    for path, image in zip(paths, (image1, image2)):
        tifffile.imwrite(path, np.where(image > 0, np.round(image * 4000 + 100), 0).astype(np.uint16))
    greys = [tifffile.imread(path).astype(np.float32) for path in paths]
    radiometry = tuple(Radiometry.of(g) for g in greys)
    v, u = np.mgrid[1:300:2, 1:300:2]
    uv1 = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    truth = match(uv1)
    seen = np.all((truth > 12) & (truth < 288), axis=1) & np.all((uv1 > 12) & (uv1 < 288), axis=1)
    uv1, truth = uv1[seen], truth[seen]
    turned = angle + np.radians(1.5)
    Q_wrong = skew(np.array([np.cos(turned), np.sin(turned), 0.0]))
    uv2 = onto_epipolar_lines(Q_wrong, uv1, truth)
    n = len(uv1)
    dense = DenseMatches(uv1, uv2, uv2, np.ones(n), np.zeros(n, np.int8), np.zeros(n, bool), np.full(n, 0.1),
                         np.zeros(n, bool), np.zeros(n, bool))
    tiles, files = [], []
    for i, (c0, r0) in enumerate([(0, 0), (150, 0), (0, 150), (150, 150)]):
        region = (c0, r0, c0 + 150, r0 + 150)
        inside = (uv1[:, 0] >= c0) & (uv1[:, 0] < c0 + 150) & (uv1[:, 1] >= r0) & (uv1[:, 1] < r0 + 150)
        files.append(str(tmp_path / f"tile_{i}.npz"))
        np.savez(files[-1], **{name: getattr(dense, name)[inside] for name in MATCH_FIELDS})
        tiles.append(Tile(i, region, region, region, 0.0))
    monkeypatch.setattr(tiled, "POLISH_CHIP_PIXELS", 4 * 100 * 100)
    sample = KeptMatches.of(dense, np.arange(0, n, 7))
    polished, M_I = polished_geometry(paths, radiometry, np.zeros((2, 2)), tiles, files, sample, Q_wrong, np.eye(3),
                                      Config())

    def rms(Q_):
        return np.sqrt(np.mean(epipolar_distance(Q_, uv1, truth) ** 2))

    assert rms(Q_wrong) > 0.9
    assert rms(polished) < 0.1
    S = M_I.T @ polished
    assert np.abs(S + S.T).max() < 1e-6 * np.abs(S).max()  # M_I compatible with Q (002 eq. (11))
    images = [r.normalize(g, r.mask(g)) for r, g in zip(radiometry, greys)]
    masks = [r.mask(g) for r, g in zip(radiometry, greys)]
    whole, _ = polish_geometry(images[0], masks[0], images[1], masks[1], uv1, uv2, np.ones(n, bool), Q_wrong,
                               np.eye(3), Config())
    assert rms(whole) < 0.1
