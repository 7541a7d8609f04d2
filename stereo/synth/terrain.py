"""Heightfields: the surface the synthetic cameras see, and its generators.

Owns :class:`Heightfield` (elevations at the cell centres of a north-up
:class:`~stereo.io.geotiff.GeoGrid`, the surface between them bilinear),
:func:`bilinear` (the exact interpolation every module uses to evaluate that
surface) and the three kinds of terrain of ``stereo synth``:

* ``hills``: multi-octave smooth relief;
* ``mountain``: steep ridged relief with a cliff (a near-vertical step);
* ``urban``: gentle ground with box and gabled buildings on a street grid,
  hence sharp discontinuities and occlusions.

Elevations are multiples of ``1 / QUANTUM_INV`` metres (about a millimetre).
Each generator returns a :class:`Terrain`: the heightfield and a land-cover
map that the texture module paints. Everything is a deterministic function
of the random generator passed in.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from stereo.errors import ConfigError, InputError
from stereo.io.geotiff import GeoGrid
from stereo.synth.noise import fractal_noise, octaves, smoothstep

KINDS = ("hills", "mountain", "urban")

# Land-cover classes of Terrain.cover.
GROUND = 0
ROCK = 1
ROAD = 2
ROOF = 3

# Elevations are multiples of 1 / QUANTUM_INV metres.
QUANTUM_INV = 1024.0
# Relief as a fraction of the scene scale (the side of an image footprint).
HILLS_RELIEF = 0.08
MOUNTAIN_RELIEF = 0.3
URBAN_GROUND_RELIEF = 0.01
# Buildings: street blocks up to this side, roofs up to this height above
# the ground, gables rising at most this slope (metres, metres, ratio).
LARGEST_BLOCK_M = 70.0
TALLEST_BUILDING_M = 45.0
MAX_PITCH = 0.7
# Shortest wavelength of the relief, metres: finer detail belongs to the texture.
SHORTEST_RELIEF_WAVELENGTH_M = 6.0
# A relief asked for (``stereo synth --relief``) is over the ground the images
# see, a part of the heightfield: the whole heightfield's relief is taken as
# that over this share before it is made (to aim the cameras and size the
# grid), and the grid covers rays below this margin times the estimate.
SEEN_SHARE_OF_RELIEF = 0.7
RELIEF_BOUND_MARGIN = 1.3


def bilinear(array: np.ndarray, col, row) -> np.ndarray:
    """Bilinear interpolation of ``array`` at fractional ``(col, row)``.

    ``(0, 0)`` is the centre of the top-left cell; points outside
    ``[0, W - 1] x [0, H - 1]`` give NaN, as does any NaN among the four
    neighbours. Exact float64 arithmetic (unlike OpenCV's remap, which rounds
    the weights to 1/32), so that ray hits can be refined to below a
    millimetre.

    Parameters
    ----------
    array : (H, W) array
    col, row : arrays of one shape

    Returns
    -------
    float64 array of the shape of ``col``
    """
    h, w = array.shape
    col = np.asarray(col, dtype=float)
    row = np.asarray(row, dtype=float)
    inside = (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
    c0 = np.clip(np.floor(np.where(inside, col, 0.0)), 0, max(w - 2, 0)).astype(np.intp)
    r0 = np.clip(np.floor(np.where(inside, row, 0.0)), 0, max(h - 2, 0)).astype(np.intp)
    fc = col - c0
    fr = row - r0
    flat = array.ravel()
    i = r0 * w + c0
    dc = 1 if w > 1 else 0
    dr = w if h > 1 else 0
    top = flat[i] + (flat[i + dc] - flat[i]) * fc
    bottom = flat[i + dr] + (flat[i + dr + dc] - flat[i + dr]) * fc
    value = top + (bottom - top) * fr
    return np.where(inside, value, np.nan)


@dataclass(frozen=True, eq=False)
class Heightfield:
    """Elevations ``z`` (metres, NaN = no terrain) at the cell centres of
    ``grid``; the surface is their bilinear interpolant."""

    z: np.ndarray
    grid: GeoGrid

    def __post_init__(self) -> None:
        if self.z.shape != self.grid.shape:
            raise InputError(f"Heightfield: z has shape {self.z.shape}, the grid {self.grid.shape}")

    def sample(self, x, y) -> np.ndarray:
        """Surface elevation at world ``(x, y)`` (NaN off the surface)."""
        col, row = self.grid.xy_to_colrow(x, y)
        return bilinear(self.z, col, row)

    def z_range(self) -> tuple[float, float]:
        """Least and greatest elevation of the surface."""
        valid = self.z[np.isfinite(self.z)]
        if valid.size == 0:
            raise InputError("Heightfield: no finite elevation")
        return float(valid.min()), float(valid.max())

    def node_bounds(self) -> tuple[float, float, float, float]:
        """``(x_lo, y_lo, x_hi, y_hi)`` of the outermost cell centres: the
        extent of the bilinear surface."""
        g = self.grid
        x_lo, y_hi = g.colrow_to_xy(0.0, 0.0)
        x_hi, y_lo = g.colrow_to_xy(g.width - 1.0, g.height - 1.0)
        return float(x_lo), float(y_lo), float(x_hi), float(y_hi)


@dataclass(frozen=True, eq=False)
class Terrain:
    """A heightfield and what covers it.

    Attributes
    ----------
    heightfield : Heightfield
    cover : (H, W) uint8 array
        Land cover per cell: GROUND, ROCK, ROAD or ROOF.
    patch : (H, W) int32 array
        Object id per cell (a building for roofs), 0 elsewhere; the texture
        gives each object its own brightness.
    kind : str
    relief : float
        Range of elevation in metres.
    """

    heightfield: Heightfield
    cover: np.ndarray
    patch: np.ndarray
    kind: str
    relief: float


def _local_axes(grid: GeoGrid, centre) -> tuple[np.ndarray, np.ndarray]:
    """Row vector of x and column vector of y of the cell centres relative to
    ``centre`` (metres, float32, broadcastable to the grid)."""
    x, _ = grid.colrow_to_xy(np.arange(grid.width), 0.0)
    _, y = grid.colrow_to_xy(0.0, np.arange(grid.height))
    return (x - centre[0]).astype(np.float32)[None, :], (y - centre[1]).astype(np.float32)[:, None]


def _grid_centre(grid: GeoGrid) -> tuple[float, float]:
    return (0.5 * (grid.x_min + grid.x_max), 0.5 * (grid.y_min + grid.y_max))


def _unit(field: np.ndarray) -> np.ndarray:
    """``field`` scaled to the range [0, 1]."""
    lo, hi = float(field.min()), float(field.max())
    return (field - lo) / (hi - lo if hi > lo else 1.0)


def _smooth_relief(rng, grid: GeoGrid, scale: float, exponent: float) -> np.ndarray:
    """Multi-octave relief in [0, 1], wavelengths from 1.2 ``scale`` down to
    a few metres, amplitude proportional to wavelength**exponent."""
    cell = grid.resolution
    waves = octaves(1.2 * scale / cell, max(SHORTEST_RELIEF_WAVELENGTH_M / cell, 2.0))
    return _unit(fractal_noise(rng, grid.shape, waves, (waves / waves[0]) ** exponent))


def hills(rng: np.random.Generator, grid: GeoGrid, scale: float, base: float) -> Terrain:
    """Smooth multi-octave relief of ``HILLS_RELIEF * scale`` metres."""
    relief = HILLS_RELIEF * scale
    z = base + relief * _smooth_relief(rng, grid, scale, 1.4)
    cover = np.full(grid.shape, GROUND, dtype=np.uint8)
    return Terrain(Heightfield(z.astype(np.float32), grid), cover, np.zeros(grid.shape, np.int32), "hills", relief)


def mountain(rng: np.random.Generator, grid: GeoGrid, scale: float, base: float) -> Terrain:
    """Steep ridged relief of about ``MOUNTAIN_RELIEF * scale`` metres with a
    cliff: a near-vertical step a tenth of the relief high, one cell wide,
    fading out at its ends."""
    cell = grid.resolution
    relief = MOUNTAIN_RELIEF * scale
    smooth = _smooth_relief(rng, grid, scale, 1.6)
    waves = octaves(0.5 * scale / cell, max(SHORTEST_RELIEF_WAVELENGTH_M / cell, 2.0))
    ridged = np.zeros(grid.shape, dtype=np.float32)
    for wave, amp in zip(waves, (waves / waves[0]) ** 1.1, strict=True):
        n = fractal_noise(rng, grid.shape, [wave], [0.5])
        ridged += np.float32(amp) * (1.0 - np.minimum(np.abs(n), 1.0)) ** 2
    shape = _unit(0.45 * smooth + 0.55 * _unit(ridged)) ** 1.3
    x, y = _local_axes(grid, _grid_centre(grid))
    angle = rng.uniform(0.0, np.pi)
    p0 = rng.uniform(-0.15, 0.15, 2) * scale
    across = (x - p0[0]) * np.float32(np.cos(angle)) + (y - p0[1]) * np.float32(np.sin(angle))
    along = -(x - p0[0]) * np.float32(np.sin(angle)) + (y - p0[1]) * np.float32(np.cos(angle))
    half_length = 0.3 * scale
    step = smoothstep(across / cell + 0.5) * smoothstep((half_length - np.abs(along)) / (0.1 * scale))
    cliff = 0.1 * relief
    z = base + relief * shape + cliff * step
    slope = np.hypot(*np.gradient(z, cell))
    cover = np.where(slope > 0.7, ROCK, GROUND).astype(np.uint8)
    return Terrain(Heightfield(z.astype(np.float32), grid), cover, np.zeros(grid.shape, np.int32), "mountain",
                   float(z.max() - z.min()))


def urban(rng: np.random.Generator, grid: GeoGrid, scale: float, base: float) -> Terrain:
    """Gentle ground with buildings on a rotated street grid.

    Each block holds one building or two adjoining ones of different heights
    (flat or gabled roofs, 4 to 45 m tall), set back from the streets by a
    random margin; some blocks are left open.
    """
    ground_relief = max(3.0, URBAN_GROUND_RELIEF * scale)
    ground = base + ground_relief * _smooth_relief(rng, grid, scale, 1.2)
    block = rng.uniform(45.0, LARGEST_BLOCK_M)
    street = rng.uniform(10.0, 16.0)
    angle = rng.uniform(0.0, np.pi / 2)
    centre = _grid_centre(grid)
    x, y = _local_axes(grid, centre)
    c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
    along = x * c + y * s
    across = -x * s + y * c
    bi = np.floor(along / block).astype(np.int32)
    bj = np.floor(across / block).astype(np.int32)
    ls = along - bi * np.float32(block)
    lt = across - bj * np.float32(block)
    bi_min, bj_min = int(bi.min()), int(bj.min())
    bi -= bi_min
    bj -= bj_min
    shape = (int(bi.max()) + 1, int(bj.max()) + 1)

    has = rng.random(shape) < 0.85
    split = rng.random(shape) < 0.5
    frac = rng.uniform(0.35, 0.65, shape)
    height = np.clip(rng.lognormal(np.log(12.0), 0.55, (2,) + shape), 4.0, TALLEST_BUILDING_M)
    margin = rng.uniform(1.0, 6.0, (4,) + shape)
    gabled = rng.random((2,) + shape) < 0.25
    pitch = rng.uniform(0.3, MAX_PITCH, (2,) + shape)
    # Block centres in world coordinates, for the ground level under each building.
    ci = (np.arange(shape[0]) + bi_min + 0.5) * block
    cj = (np.arange(shape[1]) + bj_min + 0.5) * block
    cx = centre[0] + ci[:, None] * np.cos(angle) - cj[None, :] * np.sin(angle)
    cy = centre[1] + ci[:, None] * np.sin(angle) + cj[None, :] * np.cos(angle)
    col, row = grid.xy_to_colrow(cx, cy)
    floor = bilinear(ground, np.clip(col, 0, grid.width - 1), np.clip(row, 0, grid.height - 1))

    lo_s = street / 2 + margin[0][bi, bj]
    hi_s = block - street / 2 - margin[1][bi, bj]
    lo_t = street / 2 + margin[2][bi, bj]
    hi_t = block - street / 2 - margin[3][bi, bj]
    lot = has[bi, bj] & (ls > lo_s) & (ls < hi_s) & (lt > lo_t) & (lt < hi_t)
    cut = lo_s + frac[bi, bj] * (hi_s - lo_s)
    second = split[bi, bj] & (ls > cut)
    which = second.astype(np.intp)
    mid_t = 0.5 * (lo_t + hi_t)
    half_t = 0.5 * (hi_t - lo_t)
    roof = floor[bi, bj] + height[which, bi, bj]
    ridge = np.where(gabled[which, bi, bj], pitch[which, bi, bj] * (half_t - np.abs(lt - mid_t)), 0.0)
    z = np.where(lot, roof + ridge, ground)

    road = (ls < street / 2) | (ls > block - street / 2) | (lt < street / 2) | (lt > block - street / 2)
    cover = np.where(lot, ROOF, np.where(road, ROAD, GROUND)).astype(np.uint8)
    patch = np.where(lot, 1 + 2 * (bi * shape[1] + bj) + which, 0).astype(np.int32)
    return Terrain(Heightfield(z.astype(np.float32), grid), cover, patch, "urban", float(z.max() - z.min()))


def elevation_span(kind: str, scale: float, relief: float | None = None) -> tuple[float, float]:
    """``(typical, greatest)`` elevation above the base of a terrain of
    ``kind`` and ``scale``, known before it is made: the camera rig is aimed
    at the typical height and the terrain's extent covers every ray that
    passes below the greatest.

    With ``relief`` (the peak-to-valley height asked over the ground the
    images see, see :func:`scale_relief`), both are those of the kind's own
    relief scaled to it, the whole heightfield's relief taken as
    ``relief / SEEN_SHARE_OF_RELIEF`` and the greatest raised by
    ``RELIEF_BOUND_MARGIN``.
    """
    if relief is not None:
        typical, greatest = elevation_span(kind, scale)
        factor = relief / (SEEN_SHARE_OF_RELIEF * greatest)
        return typical * factor, greatest * factor * RELIEF_BOUND_MARGIN
    if kind == "hills":
        return 0.5 * HILLS_RELIEF * scale, HILLS_RELIEF * scale
    if kind == "mountain":
        return 0.35 * MOUNTAIN_RELIEF * scale, 1.1 * MOUNTAIN_RELIEF * scale
    if kind == "urban":
        ground = max(3.0, URBAN_GROUND_RELIEF * scale)
        return 0.5 * ground, ground + TALLEST_BUILDING_M + MAX_PITCH * LARGEST_BLOCK_M / 2
    raise ConfigError(f"terrain: expected one of {', '.join(KINDS)}, got {kind!r}")


_GENERATORS = {"hills": hills, "mountain": mountain, "urban": urban}


def make_terrain(kind: str, rng: np.random.Generator, grid: GeoGrid, scale: float, base: float) -> Terrain:
    """The terrain of one of :data:`KINDS` on ``grid``.

    Parameters
    ----------
    kind : "hills", "mountain" or "urban"
    rng : numpy Generator
    grid : GeoGrid
        Cells of the heightfield (finer than the images' ground sample distance).
    scale : float
        Side of an image footprint in metres; the relief scales with it.
    base : float
        Least ground elevation in metres.
    """
    if kind not in _GENERATORS:
        raise ConfigError(f"terrain: expected one of {', '.join(KINDS)}, got {kind!r}")
    terrain = _GENERATORS[kind](rng, grid, float(scale), float(base))
    # Elevations on a grid of 2^-10 m: exact in float32 at any height below 8 km, and
    # their low mantissa bits are zero, so the truth DEM compresses well.
    z = np.round(terrain.heightfield.z * np.float32(QUANTUM_INV)) / np.float32(QUANTUM_INV)
    return dataclasses.replace(terrain, heightfield=Heightfield(z.astype(np.float32), grid))


def scale_relief(terrain: Terrain, factor: float, base: float) -> Terrain:
    """``terrain`` with its elevations above ``base`` multiplied by
    ``factor`` (buildings, cliffs and ridges alike), on the same grid and
    quantum (:data:`QUANTUM_INV`); the land cover is kept as made."""
    z = np.float32(base) + (terrain.heightfield.z - np.float32(base)) * np.float32(factor)
    z = (np.round(z * np.float32(QUANTUM_INV)) / np.float32(QUANTUM_INV)).astype(np.float32)
    return dataclasses.replace(terrain, heightfield=Heightfield(z, terrain.heightfield.grid),
                               relief=float(z.max() - z.min()))
