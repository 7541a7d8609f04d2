"""The orthoimage of the synthetic ground and its mip-mapped sampling.

Owns :func:`make_texture` (the ground's radiance on a north-up grid twice as
fine as the heightfield) and :class:`Texture` (its Gaussian pyramid, sampled
at each ray hit with the pyramid level matched to the pixel's ground
footprint, so that the rendered images are not aliased), and
:class:`ProceduralTexture`, the same radiance evaluated at the ray hits of
a large scene, whose orthoimage would not fit in memory.

The radiance mixes, per land-cover class, the natural textures that
scikit-image ships (grass, gravel, brick; mirrored into seamless tiles,
rotated and scaled, each at two scales) over an albedo made of band-limited
noise at several octaves, with weakly textured patches (fields, lawns,
asphalt) as real scenes have, all shaded by the sun on the heightfield's
normals (Lambert):

    radiance = shade * (albedo + sum_k amplitude_k * detail_k)

The smooth factors live on a coarse grid or the heightfield's; only the
details live on the texture grid. The texture is assembled in strips of rows
so that no full-size temporary is ever made: the orthoimage of a 1024-pixel
pair has some 50 million cells, and fresh memory is the renderer's largest
cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import skimage.data

from stereo.io.geotiff import GeoGrid
from stereo.synth.noise import fractal_noise, octaves, smoothstep
from stereo.synth.terrain import ROAD, ROCK, ROOF, Terrain

MIP_LEVELS = 7
SUN_AZIMUTH_DEG = 135.0
SUN_ELEVATION_DEG = 45.0
AMBIENT = 0.4
# The albedo noise is made on a grid this many heightfield cells apart.
COARSE_FACTOR = 4
# Heightfield rows per strip of the assembly.
STRIP_ROWS = 128
# Weight of the coarse copy of each natural texture.
COARSE_WEIGHT = 0.7


@dataclass(frozen=True, eq=False)
class Texture:
    """Radiance in [0, 1] on ``grid``, with its Gaussian pyramid.

    ``levels[k]`` is ``cv2.pyrDown`` applied ``k`` times; its cell ``j``
    is centred on cell ``j 2^k`` of level 0.
    """

    levels: tuple
    grid: GeoGrid

    @classmethod
    def from_radiance(cls, radiance: np.ndarray, grid: GeoGrid) -> Texture:
        levels = [np.ascontiguousarray(radiance, dtype=np.float32)]
        while len(levels) < MIP_LEVELS and min(levels[-1].shape) >= 4:
            levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_REFLECT))
        return cls(tuple(levels), grid)

    def sample(self, x, y, extent) -> np.ndarray:
        """Radiance at world ``(x, y)`` ``(N,)`` seen by pixels whose ground
        footprint is ``extent`` metres: bilinear within the two pyramid levels
        around ``log2(extent / cell)``, linear between them."""
        col, row = self.grid.xy_to_colrow(x, y)
        level = np.clip(np.log2(np.maximum(np.asarray(extent, dtype=float), 1e-9) / self.grid.resolution),
                        0.0, len(self.levels) - 1.0)
        low = np.floor(level).astype(np.intp)
        frac = level - low
        out = np.zeros(len(col))
        for k in range(len(self.levels)):
            sel = np.nonzero(low == k)[0]
            if sel.size == 0:
                continue
            value = self._level(k, col[sel], row[sel])
            if k + 1 < len(self.levels):
                value += frac[sel] * (self._level(k + 1, col[sel], row[sel]) - value)
            out[sel] = value
        return out

    def _level(self, k: int, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        scale = 0.5**k
        img = self.levels[k]
        mc = (col * scale).astype(np.float32).reshape(-1, 1)
        mr = (row * scale).astype(np.float32).reshape(-1, 1)
        n = len(mc)
        width = min(n, 1024)
        rows = -(-n // width)
        maps = np.zeros((2, rows * width), dtype=np.float32)
        maps[0, :n] = mc[:, 0]
        maps[1, :n] = mr[:, 0]
        out = cv2.remap(img, maps[0].reshape(rows, width), maps[1].reshape(rows, width), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
        return out.ravel()[:n].astype(float)


def _seamless(image: np.ndarray) -> np.ndarray:
    """A tile twice the size, mirrored so that it repeats without seams."""
    top = np.hstack([image, image[:, ::-1]])
    return np.vstack([top, top[::-1]])


_SOURCES = {"grass": skimage.data.grass, "gravel": skimage.data.gravel, "brick": skimage.data.brick}


@dataclass(frozen=True, eq=False)
class _Layer:
    """A seamless tile mapped onto the texture grid: texture cell ``p``
    (col, row) shows tile pixel ``A p + b`` (periodic).

    ``tiled`` is the tile repeated 3 x 3. The layer is warped in blocks of
    at most ``BLOCK`` x ``BLOCK`` cells, whose source extent (at most
    ``sqrt(2) BLOCK`` pixels, as one tile pixel spans at least one cell) fits
    in it once moved by whole periods: OpenCV's warp is an order of magnitude
    slower where it has to extrapolate a border (BORDER_WRAP).
    """

    tiled: np.ndarray
    period: np.ndarray
    A: np.ndarray
    b: np.ndarray

    BLOCK = 1024

    @classmethod
    def random(cls, rng: np.random.Generator, tile: np.ndarray, texel: float) -> _Layer:
        """Rotated by a random angle, shifted at random, one tile pixel
        spanning ``texel`` (>= 1) cells."""
        angle = rng.uniform(0.0, 2 * math.pi)
        c, s = math.cos(angle) / texel, math.sin(angle) / texel
        b = np.array([rng.uniform(0, tile.shape[1]), rng.uniform(0, tile.shape[0])])
        period = np.array([tile.shape[1], tile.shape[0]], dtype=float)
        return cls(np.tile(tile, (3, 3)), period, np.array([[c, -s], [s, c]]), b)

    def rows(self, r0: int, r1: int, cols: int) -> np.ndarray:
        """Rows ``r0 .. r1 - 1`` (at most ``BLOCK`` of them) of the layer,
        uint8 ``(r1 - r0, cols)``."""
        out = np.empty((r1 - r0, cols), dtype=np.uint8)
        for c0 in range(0, cols, self.BLOCK):
            c1 = min(cols, c0 + self.BLOCK)
            corners = np.array([[c0, r0], [c1, r0], [c0, r1], [c1, r1]], dtype=float)
            shift = np.floor((corners @ self.A.T + self.b).min(axis=0) / self.period) * self.period
            offset = self.A @ np.array([c0, r0], dtype=float) + self.b - shift
            M = np.hstack([self.A, offset[:, None]])
            cv2.warpAffine(self.tiled, M, (c1 - c0, r1 - r0), dst=out[:, c0:c1],
                           flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        return out


@dataclass(frozen=True, eq=False)
class _Detail:
    """A natural texture at two scales (a fine layer and one 6-10 times
    coarser), normalised to zero mean and unit deviation."""

    fine: _Layer
    coarse: _Layer
    mean: float
    std: float

    @classmethod
    def random(cls, rng: np.random.Generator, name: str, cell: float) -> _Detail:
        """Source pixels of 0.1-0.2 m, at least one cell."""
        tile = _seamless(_SOURCES[name]())  # uint8, warped as such: less memory traffic than float
        texel = max(1.0, rng.uniform(0.1, 0.2) / cell)
        fine = _Layer.random(rng, tile, texel)
        coarse = _Layer.random(rng, tile, texel * rng.uniform(6.0, 10.0))
        m, sd = float(tile.mean()), float(tile.std())
        # The two layers are independent: their deviations add in quadrature.
        return cls(fine, coarse, (1 + COARSE_WEIGHT) * m, sd * math.sqrt(1 + COARSE_WEIGHT**2))

    def rows(self, r0: int, r1: int, cols: int) -> np.ndarray:
        """Raw (unnormalised) float32 rows ``r0 .. r1 - 1``."""
        raw = self.fine.rows(r0, r1, cols).astype(np.float32)
        raw += np.float32(COARSE_WEIGHT) * self.coarse.rows(r0, r1, cols)
        return raw


def _upsampled_rows(field: np.ndarray, factor: int, r0: int, r1: int, shape: tuple[int, int]) -> np.ndarray:
    """Rows ``r0 .. r1 - 1`` of ``field`` interpolated bilinearly to a grid
    ``factor`` times finer (cell ``j`` of it at ``(j + 0.5) / factor - 0.5``
    of ``field``, as ``cv2.resize``), cropped to ``shape[1]`` columns.

    Equal to the same rows of the whole field resized: a margin of one
    source row keeps the strip's border out of them."""
    s0 = max(0, r0 // factor - 1)
    s1 = min(field.shape[0], -(-r1 // factor) + 1)
    up = cv2.resize(np.ascontiguousarray(field[s0:s1]), (field.shape[1] * factor, (s1 - s0) * factor),
                    interpolation=cv2.INTER_LINEAR)
    return up[r0 - s0 * factor: r1 - s0 * factor, : shape[1]]


def _lambert_rows(z: np.ndarray, cell: float, r0: int, r1: int) -> np.ndarray:
    """Cosine of the sun's incidence on the heightfield's normals, >= 0, for
    rows ``r0 .. r1 - 1`` (central differences, one-sided at the edges)."""
    lo, hi = max(0, r0 - 1), min(z.shape[0], r1 + 1)
    block = z[lo:hi]
    block = np.where(np.isfinite(block), block, np.float32(np.nanmin(block) if np.isfinite(block).any() else 0.0))
    dz_drow, dz_dcol = np.gradient(block.astype(np.float32), cell)
    zx, zy = dz_dcol[r0 - lo: r1 - lo], -dz_drow[r0 - lo: r1 - lo]
    az, el = math.radians(SUN_AZIMUTH_DEG), math.radians(SUN_ELEVATION_DEG)
    sun = (math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el))
    shade = (-zx * sun[0] - zy * sun[1] + sun[2]) / np.sqrt(zx * zx + zy * zy + 1.0)
    return np.maximum(shade, 0.0).astype(np.float32)


def texture_grid(heightfield_grid: GeoGrid) -> GeoGrid:
    """The texture's grid: the heightfield's extent in cells half as large."""
    g = heightfield_grid
    return GeoGrid(g.x_min, g.y_max, g.resolution / 2, 2 * g.width, 2 * g.height, g.epsg)


def _noise(rng: np.random.Generator, shape: tuple[int, int], cell: float, longest: float,
           shortest: float) -> np.ndarray:
    """Unit-deviation octaves from ``longest`` to ``shortest`` metres on a
    grid of ``shape`` and ``cell``."""
    waves = octaves(longest / cell, max(shortest / cell, 2.0))
    field = fractal_noise(rng, shape, waves, (waves / waves[0]) ** 0.3)
    return field / np.float32(max(float(field[::4, ::4].std()), 1e-6))


def _texture_inputs(rng: np.random.Generator, terrain: Terrain, cell: float) -> tuple[dict, np.ndarray | None, dict]:
    """The random parts of a texture, drawn in a fixed order: the smooth
    fields (on a grid ``COARSE_FACTOR`` times coarser than the heightfield),
    the roofs' albedos (urban scenes) and the natural details on texture
    cells of ``cell`` metres."""
    hf = terrain.heightfield
    shape_h = hf.grid.shape
    coarse_shape = (-(-shape_h[0] // COARSE_FACTOR) + 1, -(-shape_h[1] // COARSE_FACTOR) + 1)
    coarse_cell = hf.grid.resolution * COARSE_FACTOR
    fields = {
        "low": _noise(rng, coarse_shape, coarse_cell, 128.0, 32.0),
        "mid": _noise(rng, coarse_shape, coarse_cell, 16.0, 4.0),
        "mix": _noise(rng, coarse_shape, coarse_cell, 120.0, 15.0),
        "weak": _noise(rng, coarse_shape, coarse_cell, 160.0, 30.0),
    }
    urban = bool((terrain.cover == ROOF).any())
    roof_albedo = rng.uniform(0.3, 0.8, int(terrain.patch.max()) + 1).astype(np.float32) if urban else None
    names = ("grass", "gravel", "brick") if urban else ("grass", "gravel")
    details = {name: _Detail.random(rng, name, cell) for name in names}
    return fields, roof_albedo, details


def _factor_rows(fields: dict, terrain: Terrain, roof_albedo, details: dict, lo: int, hi: int) -> tuple:
    """``(offset, weights)`` on heightfield rows ``lo .. hi - 1``: the radiance
    there is ``offset + sum_k weights[k] * raw detail_k`` (the details'
    normalisation folded in)."""
    hf = terrain.heightfield
    smooth = {k: _upsampled_rows(f, COARSE_FACTOR, lo, hi, hf.grid.shape) for k, f in fields.items()}
    albedo, amplitude, share = _materials(smooth, terrain.cover[lo:hi], terrain.patch[lo:hi], roof_albedo)
    shade = AMBIENT + (1.0 - AMBIENT) * _lambert_rows(hf.z, hf.grid.resolution, lo, hi)
    offset = albedo * shade
    weights = {}
    for name, detail in details.items():
        w = amplitude * share[name] * shade / np.float32(detail.std)
        offset -= w * np.float32(detail.mean)
        weights[name] = w
    return offset, weights


def make_texture(rng: np.random.Generator, terrain: Terrain) -> Texture:
    """The orthoimage of ``terrain`` (see the module docstring)."""
    hf = terrain.heightfield
    grid = texture_grid(hf.grid)
    shape_h, shape = hf.grid.shape, grid.shape
    fields, roof_albedo, details = _texture_inputs(rng, terrain, grid.resolution)
    radiance = np.empty(shape, dtype=np.float32)
    for h0 in range(0, shape_h[0], STRIP_ROWS):
        h1 = min(shape_h[0], h0 + STRIP_ROWS)
        # The smooth factors for one more row on each side, so that their
        # interpolation to the strip's texture rows is the same as over the whole grid.
        lo, hi = max(0, h0 - 1), min(shape_h[0], h1 + 1)
        offset, weights = _factor_rows(fields, terrain, roof_albedo, details, lo, hi)
        r0, r1 = 2 * (h0 - lo), 2 * (h1 - lo)
        out = radiance[2 * h0: 2 * h1]
        out[:] = _upsampled_rows(offset, 2, r0, r1, shape)
        for name, detail in details.items():
            out += _upsampled_rows(weights[name], 2, r0, r1, shape) * detail.rows(2 * h0, 2 * h1, shape[1])
    np.clip(radiance, 0.02, 1.0, out=radiance)
    return Texture.from_radiance(radiance, grid)


def _remap_points(image: np.ndarray, col: np.ndarray, row: np.ndarray, border: int) -> np.ndarray:
    """Bilinear samples of ``image`` at the points ``(col, row)`` ``(N,)`` by
    OpenCV (the maps laid out in rows of 1024: OpenCV's maps are images)."""
    n = len(col)
    width = max(1, min(n, 1024))
    rows = -(-n // width)
    maps = np.zeros((2, rows * width), dtype=np.float32)
    maps[0, :n] = col
    maps[1, :n] = row
    out = cv2.remap(image, maps[0].reshape(rows, width), maps[1].reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=border)
    return out.ravel()[:n]


@dataclass(frozen=True, eq=False)
class _TilePyramid:
    """A layer's seamless tile and its Gaussian pyramid, sampled periodically.

    The tile is mirror-symmetric (:func:`_seamless`), so its periodic
    extension is its reflection: ``cv2.pyrDown`` with ``BORDER_REFLECT`` gives
    the exact pyramid of the infinite periodic layer, each level's period
    half the one before."""

    layer: _Layer
    levels: tuple
    texel: float

    @classmethod
    def of(cls, layer: _Layer) -> _TilePyramid:
        h, w = int(layer.period[1]), int(layer.period[0])
        levels = [np.ascontiguousarray(layer.tiled[:h, :w], dtype=np.float32)]
        while len(levels) < MIP_LEVELS and min(levels[-1].shape) >= 8:
            levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_REFLECT))
        return cls(layer, tuple(levels), 1.0 / math.sqrt(abs(float(np.linalg.det(layer.A)))))

    def sample(self, col: np.ndarray, row: np.ndarray, level: np.ndarray) -> np.ndarray:
        """The layer at texture cells ``(col, row)``, filtered to the fractional
        pyramid ``level`` (tile pixels of the level-0 tile per 2**level)."""
        q = np.column_stack([col, row]) @ self.layer.A.T + self.layer.b
        low = np.floor(level).astype(np.intp)
        frac = (level - low).astype(np.float32)
        out = np.zeros(len(col), dtype=np.float32)
        # A strip's footprints span a level or two: visit only those, whole when one is all.
        counts = np.bincount(low, minlength=len(self.levels))
        for k in np.nonzero(counts)[0]:
            sel = slice(None) if counts[k] == len(low) else np.nonzero(low == k)[0]
            value = self._at(k, q[sel])
            f = frac[sel]
            if k + 1 < len(self.levels) and f.any():
                value += f * (self._at(k + 1, q[sel]) - value)
            out[sel] = value
        return out

    def _at(self, k: int, q: np.ndarray) -> np.ndarray:
        img = self.levels[k]
        h, w = img.shape
        s = 0.5**k
        return _remap_points(img, np.mod(q[:, 0] * s, w), np.mod(q[:, 1] * s, h), cv2.BORDER_WRAP)


class ProceduralTexture:
    """The texture of a large scene, evaluated where the rays hit instead of
    held as an orthoimage (one of a 16384-pixel pair would have ~10^10 cells).

    The same radiance as :func:`make_texture` (smooth factors on the
    heightfield grid, the natural details on texture cells of ``cell``
    metres), with two differences: the factors are interpolated from the
    heightfield's cells rather than rasterised on the texture grid, and each
    detail layer is filtered from its tile's own pyramid to the pixel's
    footprint (trilinear, as :meth:`Texture.sample`) rather than the
    assembled orthoimage's. ``grid`` is the nominal texture grid (never
    allocated).
    """

    def __init__(self, rng: np.random.Generator, terrain: Terrain, cell: float):
        hf = terrain.heightfield
        g = hf.grid
        scale = max(1, round(g.resolution / cell))
        self.grid = GeoGrid(g.x_min, g.y_max, cell, scale * g.width, scale * g.height, g.epsg)
        self._hf_grid = g
        fields, roof_albedo, details = _texture_inputs(rng, terrain, cell)
        self._offset = np.empty(g.shape, dtype=np.float32)
        self._weights = {name: np.empty(g.shape, dtype=np.float32) for name in details}
        for h0 in range(0, g.height, STRIP_ROWS):
            h1 = min(g.height, h0 + STRIP_ROWS)
            lo, hi = max(0, h0 - 1), min(g.height, h1 + 1)
            offset, weights = _factor_rows(fields, terrain, roof_albedo, details, lo, hi)
            self._offset[h0:h1] = offset[h0 - lo: h1 - lo]
            for name, w in weights.items():
                self._weights[name][h0:h1] = w[h0 - lo: h1 - lo]
        self._layers = {name: (_TilePyramid.of(d.fine), _TilePyramid.of(d.coarse)) for name, d in details.items()}

    def sample(self, x, y, extent) -> np.ndarray:
        """Radiance in [0.02, 1] at world ``(x, y)`` ``(N,)`` seen by pixels
        whose ground footprint is ``extent`` metres."""
        col_h, row_h = self._hf_grid.xy_to_colrow(x, y)
        out = _remap_points(self._offset, col_h, row_h, cv2.BORDER_REPLICATE)
        col, row = self.grid.xy_to_colrow(x, y)
        extent = np.maximum(np.asarray(extent, dtype=float), 1e-9)
        for name, (fine, coarse) in self._layers.items():
            raw = np.zeros(len(col), dtype=np.float32)
            for layer, weight in ((fine, 1.0), (coarse, COARSE_WEIGHT)):
                level = np.clip(np.log2(extent / (self.grid.resolution * layer.texel)), 0.0,
                                len(layer.levels) - 1.0)
                raw += np.float32(weight) * layer.sample(col, row, level)
            out += _remap_points(self._weights[name], col_h, row_h, cv2.BORDER_REPLICATE) * raw
        return np.clip(out, 0.02, 1.0).astype(float)


def _materials(smooth: dict, cover: np.ndarray, patch: np.ndarray, roof_albedo) -> tuple:
    """Albedo, detail amplitude and the share of each natural texture, on
    rows of the heightfield grid."""
    gravel = smoothstep((smooth["mix"] + 0.3) / 0.8)
    share = {"grass": 1.0 - gravel, "gravel": gravel}
    # About an eighth of the natural ground is weakly textured (fields, lawns).
    texture_left = 1.0 - 0.9 * smoothstep((smooth["weak"] - 1.05) / 0.3)
    albedo = 0.45 + 0.07 * smooth["low"] + 0.05 * texture_left * smooth["mid"]
    amplitude = np.float32(0.13) * texture_left
    rock = cover == ROCK
    if rock.any():
        rock = cv2.GaussianBlur(rock.astype(np.float32), (0, 0), 1.0)
        share["grass"] *= 1.0 - rock
        share["gravel"] += rock * (1.0 - share["gravel"])
        albedo += np.float32(0.08) * rock
        amplitude += rock * (np.float32(0.13) - amplitude)
    if roof_albedo is not None:
        # Each roof its own brightness and a brick or gravel surface; streets
        # are dark, weakly textured asphalt.
        roof = cover == ROOF
        built = roof | (cover == ROAD)
        brick = roof & (patch % 3 == 0)
        share["brick"] = brick.astype(np.float32)
        share["gravel"] = np.where(built, np.float32(1.0), share["gravel"]) * ~brick
        share["grass"] = np.where(built, np.float32(0.0), share["grass"])
        albedo = np.where(roof, roof_albedo[patch] + 0.03 * smooth["mid"],
                          np.where(built, 0.25 + 0.02 * smooth["low"], albedo))
        amplitude = np.where(roof, np.float32(0.08), np.where(built, np.float32(0.03), amplitude))
    return albedo.astype(np.float32), amplitude.astype(np.float32), share
