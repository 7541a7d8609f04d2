"""Matching a pair too large to hold: geometry once, dense matching by tiles (issue 18).

Owns the matcher of image files read by window
(:class:`~stereo.io.images.ImageSource`), never whole:

* :func:`coarse_images`: one coarse pyramid level of each image, built strip
  by strip (:mod:`stereo.io.pyramid_strips`), its validity mask, and the
  image's :class:`~stereo.match.pyramid.Radiometry` from a regular sample of
  its pixels;
* :func:`coarse_geometry`: ``M_I``, ``Q`` and the seeds of the sparse stage
  (:func:`~stereo.match.pipeline.sparse_geometry`) on that level, in level-0
  pixels;
* :func:`plan_tiles`: square tiles of the first image, each with the window
  of the first image its pyramid and windows see, and the window of the
  second image that ``M_I`` and the parallax range near the tile reach;
* :func:`match_tile`: the dense stage of one tile
  (:func:`~stereo.match.dense.match_region` on the two windows), a picklable
  module-level task, written to a file so that the tiles can run in other
  processes or on a Dask cluster (:mod:`stereo.batch.executor`) and the
  matches never be held all at once.
* :func:`polish_chips` and :func:`polished_geometry`: ``Q`` polished on
  its lines (:mod:`stereo.match.across`) on windows of both images read
  again around a central chip of each tile, with the tile's matches.

A tile is matched exactly as :func:`~stereo.match.pipeline.match_pair` with
``tile`` matches it, but that the second image's window is read for the tile
alone; the tiles' matches are the dense matches of the whole pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from dataclasses import fields as dataclass_fields
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from stereo.config import Config, MatchingConfig
from stereo.errors import InputError
from stereo.geometry.projection import translation
from stereo.geometry.residuals import onto_epipolar_lines
from stereo.io.images import IMAGE_TILE, ImageSource
from stereo.io.pyramid_strips import pyr_down_strips
from stereo.match.across import (
    ACROSS_REACH_PX,
    ALONG_REACH_PX,
    Chip,
    compatible_m_i,
    polish_q,
    remeasured_in_chips,
    usable_matches,
)
from stereo.match.bandwidth import blurred, central_window, gaussian_kernel, pair_blur
from stereo.match.bootstrap import check_tiepoints
from stereo.match.dense import (
    DenseMatches,
    coarse_search_radius,
    match_region,
    second_window,
    tile_margin,
    tile_window,
)
from stereo.match.epipolar import REJECT_OUTSIDE, REJECT_REASONS
from stereo.match.interest import interest_points
from stereo.match.pipeline import (
    MatchResult,
    PairGeometry,
    check_matched_share,
    refit_geometry,
    sparse_geometry,
    tiepoint_warnings,
)
from stereo.match.pyramid import Radiometry, build_pyramid, mask_pyramid, pyramid_depth
from stereo.progress import tell
from stereo.tasks import run_tasks
from stereo.timing import Clock

# The sparse stage runs on the finest level of at most this many pixels: it
# fixes M_I, Q and the seeds, which the dense matches of every tile refine
# (Q and M_I are fitted again to them), so it needs the coarse levels' reach,
# not the finest detail; a level of this size keeps its memory a small part
# of the ceiling.
GEOMETRY_MAX_PIXELS = 1_000_000
# The radiometry is decided on every SAMPLE_STEP-th row and column.
SAMPLE_STEP = 4
# A coarse pixel is valid when all the fine pixels under the kernels that
# made it are: its pyramid-reduced mask is 1 within this tolerance.
_MASK_TOLERANCE = 1e-3
# Seeds this far beyond a tile's window (level-0 px, times the tile's side)
# still tell the parallax range the tile's second window must reach.
_SEED_REACH = 0.5


def coarse_level(shape: tuple[int, int], max_pixels: int = GEOMETRY_MAX_PIXELS) -> int:
    """The finest pyramid level of an image of ``shape`` with at most ``max_pixels`` pixels."""
    h, w = shape
    level = 0
    while math.ceil(h / 2**level) * math.ceil(w / 2**level) > max_pixels:
        level += 1
    return level


@dataclass(frozen=True)
class CoarseImage:
    """Pyramid level ``level`` of an image file (grey values in storage
    units, float32), its validity mask at that level (all the level-0 pixels
    under it valid) and the whole image's radiometry."""

    image: np.ndarray
    mask: np.ndarray
    level: int
    radiometry: Radiometry


def _sampled(strips, sample: list):
    """``strips`` passed on, every :data:`SAMPLE_STEP`-th row and column of
    each kept in ``sample`` (the strips start on multiples of the step)."""
    for strip in strips:
        sample.append(strip[::SAMPLE_STEP, ::SAMPLE_STEP].copy())
        yield strip


def coarse_image(source: ImageSource, level: int) -> CoarseImage:
    """Level ``level`` of ``source`` and its mask, read in one pass of strips."""
    sample: list[np.ndarray] = []
    strips = list(_sampled(source.strips(IMAGE_TILE), sample)) if level == 0 else None
    if strips is not None:
        image = np.concatenate(strips)
        radiometry = Radiometry.of(np.concatenate(sample))
        return CoarseImage(image, radiometry.mask(image), 0, radiometry)
    # The mask needs the radiometry (the clipped value), the radiometry a
    # pass over the image: the grey level is reduced in the first pass, the
    # mask in a second one, which reads the file again.
    grey = _reduced(_sampled(source.strips(IMAGE_TILE), sample), source.height, level)
    radiometry = Radiometry.of(np.concatenate(sample))
    masks = (radiometry.mask(s).astype(np.float32) for s in source.strips(IMAGE_TILE))
    mask = _reduced(masks, source.height, level) >= 1.0 - _MASK_TOLERANCE
    return CoarseImage(grey, mask, level, radiometry)


def _reduced(strips, height: int, level: int) -> np.ndarray:
    for _ in range(level):
        strips = pyr_down_strips(strips, height)
        height = (height + 1) // 2
    return np.concatenate(list(strips))


def coarse_geometry(coarse1: CoarseImage, coarse2: CoarseImage, tie1: np.ndarray | None, tie2: np.ndarray | None,
                    config: Config) -> PairGeometry:
    """The sparse stage on two coarse levels (the same level of both images),
    in level-0 pixels (:meth:`~stereo.match.pipeline.PairGeometry.at_level_zero`).
    ``tie1``, ``tie2``: level-0 tie points, or None (found by SIFT)."""
    m = config.matching
    level = coarse1.level
    scale = 2.0**-level
    img1 = coarse1.radiometry.normalize(coarse1.image, coarse1.mask)
    img2 = coarse2.radiometry.normalize(coarse2.image, coarse2.mask)
    levels = pyramid_depth(img1.shape, m.pyramid_min_size)
    pyr1, pyr2 = build_pyramid(img1, levels), build_pyramid(img2, levels)
    masks1, masks2 = mask_pyramid(coarse1.mask, levels), mask_pyramid(coarse2.mask, levels)
    half = m.window // 2
    points = [interest_points(pyr1[lv], max(8, m.interest_cell >> lv), m.interest_per_cell, masks1[lv],
                              border=half + 1) for lv in range(levels)]
    ties = (None, None) if tie1 is None else (np.asarray(tie1, float) * scale, np.asarray(tie2, float) * scale)
    geometry = sparse_geometry(pyr1, masks1, pyr2, masks2, points, *ties, config)
    return geometry.at_level_zero(level)


@dataclass(frozen=True)
class Tile:
    """One tile of the dense stage: ``region`` (col0, row0, col1, row1) of
    the first image, whose grid points it matches; ``window1`` the first
    image's window it reads (the region and its margin) and ``window2`` the
    second image's, both (col0, row0, col1, row1), level-0 pixels;
    ``reach`` (px) how far from ``M_I`` the parallax near it goes."""

    index: int
    region: tuple[int, int, int, int]
    window1: tuple[int, int, int, int]
    window2: tuple[int, int, int, int]
    reach: float

    @property
    def pixels(self) -> int:
        """Pixels of the two windows together, which the tile's memory grows with."""
        (a0, b0, a1, b1), (p0, q0, p1, q1) = self.window1, self.window2
        return (a1 - a0) * (b1 - b0) + max(0, p1 - p0) * max(0, q1 - q0)


def plan_tiles(shape1: tuple[int, int], shape2: tuple[int, int], geometry: PairGeometry, matching: MatchingConfig,
               tile_px: int) -> list[Tile]:
    """Square tiles of ``tile_px`` px over the first image, row by row, with
    their windows (:class:`Tile`). A tile's second window is where ``M_I``
    takes its first window, widened by the margin and by its ``reach``: the
    largest parallax off ``M_I`` of the seeds near it plus the coarsest
    level's search, so that every candidate the search visits is read."""
    h1, w1 = shape1
    h2, w2 = shape2
    if isinstance(tile_px, bool) or not isinstance(tile_px, int) or tile_px < 1:
        raise InputError(f"tiling.tile_px: expected an integer >= 1, got {tile_px!r}")
    tree = cKDTree(geometry.seed_uv) if len(geometry.seed_t) else None
    all_reach = float(np.abs(geometry.seed_t).max()) if len(geometry.seed_t) else 0.0
    tiles = []
    for r0 in range(0, h1, tile_px):
        for c0 in range(0, w1, tile_px):
            c1, r1 = min(w1, c0 + tile_px), min(h1, r0 + tile_px)
            margin = tile_margin((r1 - r0, c1 - c0), matching)
            window1 = tile_window((c0, r0, c1, r1), shape1, matching)
            levels = pyramid_depth((window1[3] - window1[1], window1[2] - window1[0]), matching.pyramid_min_size)
            reach = all_reach
            if tree is not None:
                centre = [(c0 + c1) / 2, (r0 + r1) / 2]
                near = tree.query_ball_point(centre, (0.5 + _SEED_REACH) * math.hypot(c1 - c0, r1 - r0))
                if near:
                    reach = float(np.abs(geometry.seed_t[near]).max())
            coarse = coarse_search_radius(geometry.seed_uv, geometry.seed_t, levels - 1, matching)
            reach += coarse * 2 ** (levels - 1)
            window2 = second_window(window1, geometry.M_I, margin + reach, (h2, w2))
            tiles.append(Tile(len(tiles), (c0, r0, c1, r1), window1, window2, reach))
    return tiles


@dataclass(frozen=True)
class TileTask:
    """What a worker needs to match one tile: the two image files and their
    radiometries, the geometry (``M_I``, the epipole, the seeds), the
    matching config, the file to write the matches to, which accepted
    matches to return (:func:`kept_matches`: ``every``, the GCP clicks), and
    the first image's blur, one for all tiles (:func:`central_blur`)."""

    tile: Tile
    paths: tuple[str, str]
    radiometry: tuple[Radiometry, Radiometry]
    M_I: np.ndarray
    epipole1: np.ndarray
    seed_uv: np.ndarray
    seed_t: np.ndarray
    matching: MatchingConfig
    out: str
    every: int = 1
    gcp_uv1: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    gcp_uv2: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    first_blur: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))


MATCH_FIELDS = ("uv1", "uv2", "across", "score", "reason", "near_step", "precision", "retried", "fill")


def match_tile(task: TileTask) -> dict:
    """The dense stage of ``task.tile`` (:func:`~stereo.match.dense.match_region`
    on its two windows, read from the files), its matches written to
    ``task.out`` (``.npz``, :data:`MATCH_FIELDS`, level-0 pixels); returns
    the tile's counts (grid points, accepted, in the overlap, rejected by
    reason) and its :func:`kept_matches` (``sample``, ``near_gcps``)."""
    tile = task.tile
    a0, b0, a1, b1 = tile.window1
    p0, q0, p1, q1 = tile.window2
    c0, r0, c1, r1 = tile.region
    with ImageSource(task.paths[0]) as source:
        grey1 = source.read(slice(b0, b1), slice(a0, a1))
        shape1 = source.shape
    mask1 = task.radiometry[0].mask(grey1)
    img1 = task.radiometry[0].normalize(grey1, mask1)
    if p1 - p0 >= task.matching.window and q1 - q0 >= task.matching.window:
        with ImageSource(task.paths[1]) as source:
            grey2 = source.read(slice(q0, q1), slice(p0, p1))
            shape2 = source.shape
        mask2 = task.radiometry[1].mask(grey2)
        img2 = task.radiometry[1].normalize(grey2, mask2)
        M_tile = translation(-p0, -q0) @ task.M_I @ translation(a0, b0)
        e_tile = translation(-a0, -b0) @ task.epipole1
        seeds = task.seed_uv - [a0, b0]
        levels = pyramid_depth(img1.shape, task.matching.pyramid_min_size)
        coarse = coarse_search_radius(task.seed_uv, task.seed_t, levels - 1, task.matching)
        dense = match_region(img1, mask1, img2, mask2, M_tile, e_tile, seeds, task.seed_t, task.matching,
                             region=(c0 - a0, r0 - b0, c1 - a0, r1 - b0), coarse_radius=coarse,
                             parallax_reach=tile.reach, frames=((tile.window1, shape1), (tile.window2, shape2)),
                             first_blur=task.first_blur)
        dense = replace(dense, uv1=dense.uv1 + [a0, b0], uv2=dense.uv2 + [p0, q0], across=dense.across + [p0, q0])
    else:
        dense = DenseMatches.empty()
    np.savez(task.out, **{name: getattr(dense, name) for name in MATCH_FIELDS})
    sample, near = kept_matches(dense, task.every, task.gcp_uv1, task.gcp_uv2)
    grid = ~dense.fill
    return {"sample": sample, "near_gcps": near, "grid_points": int(grid.sum()),
            "accepted": int(np.count_nonzero(grid & (dense.reason == 0))),
            "overlap": int(np.count_nonzero(grid & (dense.reason != REJECT_OUTSIDE))),
            "rejected": {name: int(np.count_nonzero(dense.reason == code)) for code, name in REJECT_REASONS.items()},
            "fill_points": int(dense.fill.sum())}


def load_tile(path: str | Path) -> DenseMatches:
    """The matches :func:`match_tile` wrote to ``path``."""
    with np.load(path) as data:
        return DenseMatches(*(data[name] for name in MATCH_FIELDS))


# The accepted matches kept in memory for the refit of Q and M_I, the
# orientation's bundle, the self-check and the report: about this many, a
# regular subsample of every tile's (the refit's linear fit uses them all).
SAMPLE_MATCHES = 200_000
# Every accepted match this close (px) to a GCP's click is kept too: the
# GCPs are moved onto the match field at its full density
# (:mod:`stereo.recon.gcp_refine`, whose fits reach 12 px).
GCP_NEIGHBOURHOOD_PX = 24.0


@dataclass(frozen=True)
class KeptMatches:
    """Accepted dense matches of some tiles (any subset of them), as
    :class:`~stereo.match.dense.DenseMatches` holds them."""

    uv1: np.ndarray
    uv2: np.ndarray
    across: np.ndarray
    score: np.ndarray
    near_step: np.ndarray
    precision: np.ndarray
    retried: np.ndarray
    fill: np.ndarray

    @classmethod
    def of(cls, dense: DenseMatches, keep: np.ndarray) -> KeptMatches:
        return cls(*(getattr(dense, f.name)[keep] for f in dataclass_fields(cls)))

    @classmethod
    def concatenate(cls, parts: list[KeptMatches]) -> KeptMatches:
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclass_fields(cls)))


def kept_matches(dense: DenseMatches, every: int, gcp_uv1: np.ndarray, gcp_uv2: np.ndarray
                 ) -> tuple[KeptMatches, KeptMatches]:
    """Of a tile's matches on the grid (not its fill points, which move no
    geometry), the accepted ones kept in memory: every ``every``-th (the
    sample) and those within :data:`GCP_NEIGHBOURHOOD_PX` of a GCP's click,
    ``gcp_uv1`` (G, 2) in the first image or ``gcp_uv2`` in the second."""
    ok = np.flatnonzero((dense.reason == 0) & ~dense.fill)
    near = np.zeros(len(ok), bool)
    first = ~dense.retried[ok]  # the GCPs are moved onto the first searches' matches (DenseMatches)
    for clicks, uv in ((gcp_uv1, dense.uv1[ok]), (gcp_uv2, dense.uv2[ok])):
        if len(clicks) and len(uv):
            near |= np.isfinite(cKDTree(clicks).query(uv, distance_upper_bound=GCP_NEIGHBOURHOOD_PX)[0])
    return KeptMatches.of(dense, ok[::every]), KeptMatches.of(dense, ok[near & first])


@dataclass(frozen=True)
class TiledMatch:
    """The matching of a pair by tiles: ``M_I`` and ``Q`` fitted again to
    the dense matches; ``tiles`` and the files of their matches
    (:func:`load_tile`; ``uv2`` on the searched lines, :func:`final_matches`
    moves them onto ``Q``'s); ``sample`` a :class:`MatchResult` of a regular
    subsample of the accepted matches (on ``Q``'s lines, with the counts of
    them all); ``near_gcps`` every accepted match close to a GCP click, on
    ``Q``'s lines; ``coarse`` the level the geometry was found on."""

    M_I: np.ndarray
    Q: np.ndarray
    tiles: list
    files: list
    sample: MatchResult
    near_gcps: KeptMatches
    coarse: tuple
    timings: dict


def check_image(coarse: CoarseImage, name: str, matching: MatchingConfig, shape: tuple[int, int]) -> None:
    """Refuse an image smaller than the coarsest pyramid level, or blank, as
    :func:`~stereo.match.pipeline.prepare` does, from its coarse level."""
    height, width = shape
    if min(height, width) < matching.pyramid_min_size:
        raise InputError(f"{name}: {width} x {height} pixels; the matcher needs at least matching.pyramid_min_size "
                         f"({matching.pyramid_min_size} px) on the short side")
    values = coarse.image[coarse.mask]
    if values.size < 64 or float(np.ptp(values)) == 0.0:
        raise InputError(f"{name}: the image is blank (no texture to match)")


def central_blur(paths: tuple[str, str], radiometry: tuple[Radiometry, Radiometry], M_I: np.ndarray) -> np.ndarray:
    """The first image's blur (:func:`stereo.match.bandwidth.pair_blur`) for
    the pair of image files ``paths``, measured on the first image's central
    window and the part of the second image ``M_I`` takes it to, read from
    the files at full resolution."""
    with ImageSource(paths[0]) as src1, ImageSource(paths[1]) as src2:
        a0, b0, a1, b1 = central_window(src1.shape)
        p0, q0, p1, q1 = second_window((a0, b0, a1, b1), M_I, 0.0, src2.shape)
        if p1 - p0 < 2 or q1 - q0 < 2:
            return np.zeros((2, 2))
        grey1 = src1.read(slice(b0, b1), slice(a0, a1))
        grey2 = src2.read(slice(q0, q1), slice(p0, p1))
    mask1, mask2 = radiometry[0].mask(grey1), radiometry[1].mask(grey2)
    M = translation(-p0, -q0) @ M_I @ translation(a0, b0)
    return pair_blur(radiometry[0].normalize(grey1, mask1), mask1, radiometry[1].normalize(grey2, mask2), mask2, M)


# The polish of Q (stereo.match.across) measures matches in windows of both
# images read again after the tiles (a central chip of each tile, the tiles'
# images being no longer in memory): about this many first-image pixels in
# all, as many as the whole-image matcher polishes on at its largest (two
# tiles of 1024 px), spread over the image as the tiles are.
POLISH_CHIP_PIXELS = 2_000_000


def _chip_region(region: tuple[int, int, int, int], side: int) -> tuple[int, int, int, int]:
    """The square of ``side`` px (at most the region's) at the centre of ``region``."""
    c0, r0, c1, r1 = region
    w, h = min(side, c1 - c0), min(side, r1 - r0)
    a0, b0 = c0 + (c1 - c0 - w) // 2, r0 + (r1 - r0 - h) // 2
    return a0, b0, a0 + w, b0 + h


def _read_window(source: ImageSource, radiometry: Radiometry, window: tuple[int, int, int, int],
                 kernel: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """A window (col0, row0, col1, row1) of an image file, normalised as the
    tiles normalise it and blurred by ``kernel``, and its validity mask."""
    c0, r0, c1, r1 = window
    grey = source.read(slice(r0, r1), slice(c0, c1))
    mask = radiometry.mask(grey)
    return blurred(radiometry.normalize(grey, mask), mask, kernel), mask


def polish_chips(paths: tuple[str, str], radiometry: tuple[Radiometry, Radiometry], blurs: tuple, tiles: list,
                 files: list, matching: MatchingConfig) -> tuple[list[Chip], np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`~stereo.match.across.polish_q` measures a tiled pair's
    ``Q`` on: a central chip of each tile (:data:`POLISH_CHIP_PIXELS` in
    all), its accepted grid matches loaded from the tile's file, and windows
    of both image files around them, each blurred by its covariance of
    ``blurs`` (:func:`central_blur`; the first image's, then the second's)
    as the whole-image polish blurs them, with a margin for the shaped
    windows, their reach along and across the lines and the blur. Returns the chips
    (:class:`~stereo.match.across.Chip`), their matches ``uv1``, ``uv2``
    (N, 2, on the searched lines) and which are usable (N,): not near
    steps, nor added by retries."""
    kernels = [gaussian_kernel(b) for b in blurs]
    reach = max(ACROSS_REACH_PX, ALONG_REACH_PX)
    margin = 2 * matching.window + 4 * reach + max(0 if k is None else k.shape[0] // 2 for k in kernels)
    side = max(matching.window, int(math.sqrt(POLISH_CHIP_PIXELS / max(1, len(tiles)))))
    chips, uv1, uv2, usable = [], [], [], []
    with ImageSource(paths[0]) as src1, ImageSource(paths[1]) as src2:
        (h1, w1), (h2, w2) = src1.shape, src2.shape
        for tile, path in zip(tiles, files):
            region = _chip_region(tile.region, side)
            c0, r0, c1, r1 = region
            dense = load_tile(path)
            keep = ((dense.reason == 0) & ~dense.fill & (dense.uv1[:, 0] >= c0) & (dense.uv1[:, 0] < c1)
                    & (dense.uv1[:, 1] >= r0) & (dense.uv1[:, 1] < r1))
            if not keep.any():
                continue
            b = dense.uv2[keep]
            window1 = (max(0, c0 - margin), max(0, r0 - margin), min(w1, c1 + margin), min(h1, r1 + margin))
            lo, hi = np.floor(b.min(axis=0)).astype(int) - margin, np.ceil(b.max(axis=0)).astype(int) + margin + 1
            window2 = (max(0, lo[0]), max(0, lo[1]), min(w2, hi[0]), min(h2, hi[1]))
            if window2[2] <= window2[0] or window2[3] <= window2[1]:
                continue
            image1, mask1 = _read_window(src1, radiometry[0], window1, kernels[0])
            image2, mask2 = _read_window(src2, radiometry[1], window2, kernels[1])
            chips.append(Chip(image1, mask1, window1[:2], image2, mask2, window2[:2], region))
            uv1.append(dense.uv1[keep])
            uv2.append(b)
            usable.append(~(dense.near_step | dense.retried)[keep])
    if not chips:
        return [], np.empty((0, 2)), np.empty((0, 2)), np.empty(0, bool)
    return chips, np.concatenate(uv1), np.concatenate(uv2), np.concatenate(usable)


def polished_geometry(paths: tuple[str, str], radiometry: tuple[Radiometry, Radiometry], first_blur: np.ndarray,
                      tiles: list, files: list, sample: KeptMatches, Q: np.ndarray, M_I: np.ndarray, config: Config
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``Q`` polished on its lines as the whole-image matcher polishes it
    (:func:`~stereo.match.pipeline.match_pair`), on the :func:`polish_chips`
    of the tiles, and ``M_I`` compatible with it fitted to the ``sample``'s
    usable matches (:func:`~stereo.match.across.compatible_m_i`)."""
    m = config.matching
    second_blur = central_blur((paths[1], paths[0]), (radiometry[1], radiometry[0]), np.linalg.inv(M_I))
    chips, uv1, uv2, usable = polish_chips(paths, radiometry, (first_blur, second_blur), tiles, files, m)
    if len(uv1):
        usable = usable_matches(usable)

        def measure(a, b, affine, Q):
            return remeasured_in_chips(chips, a, b, affine, Q, m.window, m.min_score)

        Q = polish_q(measure, uv1[usable], uv2[usable], Q, M_I, config)
    fit = usable_matches(~(sample.near_step | sample.retried))
    return Q, compatible_m_i(sample.uv1[fit], sample.uv2[fit], Q)


def match_files(paths: tuple[str, str], tie1: np.ndarray | None, tie2: np.ndarray | None, config: Config,
                tile_px: int, cache: Path, executor=None, gcp_uv: tuple[np.ndarray, np.ndarray] | None = None,
                names: tuple[str, str] = ("first image", "second image")) -> TiledMatch:
    """Match two image files by tiles (module docstring): geometry on a
    coarse level, the dense stage tile by tile (on ``executor``'s workers,
    :mod:`stereo.batch.executor`, or in this process when None), the
    tiles' matches written under ``cache``, then ``Q`` and ``M_I`` fitted
    again to a sample of them (:func:`~stereo.match.pipeline.refit_geometry`)
    and polished (:func:`polished_geometry`).
    ``gcp_uv``: the GCPs' clicks in each image, whose neighbourhoods are kept
    whole (:func:`kept_matches`). A tile that fails is an error naming it."""
    m = config.matching
    clock = Clock()
    with ImageSource(paths[0]) as src1, ImageSource(paths[1]) as src2:
        shape1, shape2 = src1.shape, src2.shape
        if tie1 is not None:
            tie1, tie2 = np.asarray(tie1, float), np.asarray(tie2, float)
            check_tiepoints(tie1, tie2, shape1, shape2)
        level = coarse_level(shape1)
        coarse = (coarse_image(src1, level), coarse_image(src2, level))
    for c, name, shape in zip(coarse, names, (shape1, shape2)):
        check_image(c, name, m, shape)
    clock.lap("pyramids")
    geometry = coarse_geometry(*coarse, tie1, tie2, config)
    clock.lap("sparse_matching")

    first_blur = central_blur(paths, (coarse[0].radiometry, coarse[1].radiometry), geometry.M_I)
    tiles = plan_tiles(shape1, shape2, geometry, m, tile_px)
    grid_points = math.ceil(shape1[0] / m.grid_step) * math.ceil(shape1[1] / m.grid_step)
    every = max(1, grid_points // SAMPLE_MATCHES)
    gcp_uv = gcp_uv or (np.empty((0, 2)), np.empty((0, 2)))
    files = [str(Path(cache) / f"tile_{t.index:05d}.npz") for t in tiles]
    tasks = [TileTask(t, (str(paths[0]), str(paths[1])), (coarse[0].radiometry, coarse[1].radiometry),
                      geometry.M_I, geometry.epipole1, geometry.seed_uv, geometry.seed_t, m, f, every, *gcp_uv,
                      first_blur)
             for t, f in zip(tiles, files)]
    results = _run_tiles(tasks, executor)
    clock.lap("dense_matching")

    accepted = sum(r["accepted"] for r in results)
    check_matched_share(accepted, sum(r["overlap"] for r in results))
    sample = KeptMatches.concatenate([r["sample"] for r in results])
    near = KeptMatches.concatenate([r["near_gcps"] for r in results])
    Q, M_I, _ = refit_geometry(sample.uv1, sample.uv2, sample.across, sample.near_step | sample.retried, config)
    Q, M_I = polished_geometry(paths, (coarse[0].radiometry, coarse[1].radiometry), first_blur, tiles, files, sample,
                               Q, M_I, config)
    uv2 = onto_epipolar_lines(Q, sample.uv1, sample.uv2)
    near = replace(near, uv2=onto_epipolar_lines(Q, near.uv1, near.uv2))
    clock.lap("refit")

    notes = geometry.notes + tiepoint_warnings(Q, geometry.tie1, geometry.tie2, geometry.tiepoints_used)
    counts = {
        "pyramid_levels": pyramid_depth(shape1, m.pyramid_min_size),
        "geometry_level": level,
        **geometry.counts,
        "grid_points": int(sum(r["grid_points"] for r in results)),
        "accepted": int(accepted),
        "rejected": {name: int(sum(r["rejected"][name] for r in results)) for name in REJECT_REASONS.values()},
        "fill_points": int(sum(r["fill_points"] for r in results)),
        "tiles": len(tiles),
        "tile_px": int(tile_px),
        "sample_every": int(every),
    }
    empty = np.empty((0, 2))
    result = MatchResult(
        M_I=M_I, Q=Q, uv1=sample.uv1, uv2=uv2, score=sample.score, rejected_uv1=empty,
        rejected_reason=np.empty(0, dtype=object), interest=empty, interest_accepted=np.empty(0, bool),
        tiepoints_used=geometry.tiepoints_used, counts=counts, timings=clock.timings, warnings=notes,
        across=sample.across, tie1=geometry.tie1, tie2=geometry.tie2, precision=sample.precision,
        retried=sample.retried, fill=sample.fill)
    return TiledMatch(M_I, Q, tiles, files, result, near, coarse, clock.timings)


def _run_tiles(tasks: list[TileTask], executor) -> list[dict]:
    """Every task's :func:`match_tile` result, in the tasks' order; a tile
    that fails raises :class:`~stereo.errors.StereoError` naming it."""
    n = len(tasks)

    def matched(task: TileTask) -> dict:  # in this process: say which tile runs
        tell(f"tile {task.tile.index + 1} of {n}")
        return match_tile(task)

    def where(i: int) -> str:
        c0, r0, c1, r1 = tasks[i].tile.region
        return f"dense matching: tile {i + 1} of {n} (rows {r0}-{r1 - 1}, columns {c0}-{c1 - 1} of the first image)"

    results: list = [None] * n
    for done, (i, result) in enumerate(run_tasks(matched if executor is None else match_tile, tasks, executor,
                                                 where), 1):
        results[i] = result
        if executor is not None:
            tell(f"tile {done} of {n}")
    return results


def final_matches(path: str | Path, Q: np.ndarray) -> KeptMatches:
    """A tile's accepted matches (:func:`load_tile`), fill points too, ``uv2`` moved onto the epipolar lines of
    ``Q``."""
    dense = load_tile(path)
    kept = KeptMatches.of(dense, dense.reason == 0)
    return replace(kept, uv2=onto_epipolar_lines(Q, kept.uv1, kept.uv2))
