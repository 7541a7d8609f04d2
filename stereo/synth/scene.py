"""A whole synthetic pair: from a :class:`SynthSpec` to a pair folder with truth.

Owns :class:`SynthSpec` (the options of ``stereo synth``, validated),
:func:`render_pair` (frame, cameras, terrain, texture, rendering, control
points, measurements) and :func:`write_synthetic_pair` (the contract's pair
folder plus ``truth/dem.tif``, ``truth/cameras.json`` and
``truth/scene.json``, the renderer's parameters and measured figures).

Random streams are independent per component (frame, cameras, terrain,
texture, radiometry, sensor noise, control points), each spawned from the
seed, so a pair is a deterministic function of its spec.

Grids. The truth DEM has cells of the GSD; the heightfield that is rendered
has cells half as large, placed so that every other node of it is a truth
cell centre (the truth is exact there); the texture's cells are half as
large again. That is the exact scene, up to :data:`EXACT_MAX_SIZE` px;
above it (to :data:`MAX_SIZE`) the large scene's heightfield has cells of
a whole number of GSDs (at most :data:`LARGE_HEIGHTFIELD_CELLS` a side, each
node on a truth cell centre) and its texture is evaluated at the ray hits
(:class:`~stereo.synth.texture.ProceduralTexture`), so that the scene's
memory stops growing with the size.

Strips. :func:`prepare_pair` makes everything but the images and the truth
DEM; :meth:`SyntheticPair.view_strips` and :meth:`SyntheticPair.truth_strips`
render them by strips of :data:`IMAGE_STRIP_ROWS` rows, which
:func:`synthesize` writes as tiled TIFFs as they come: no image is ever held
whole. Pixels are rendered independently, the blur reads a halo of rows
(:data:`~stereo.synth.radiometry.PSF_HALO`) and the sensor noise is drawn in
row order, so the strips are exactly the image rendered whole (the sample
pairs, rendered whole, are reproduced pixel for pixel).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from stereo.errors import ConfigError, DegenerateError
from stereo.io.atomic import OutputKind, atomic_output_dir, check_output_dir
from stereo.io.geotiff import GeoGrid, write_geotiff_strips
from stereo.io.images import IMAGE_TILE, write_image_strips
from stereo.io.pairfolder import GroundControl, write_pair
from stereo.synth.cameras import (
    FOCAL_PER_PIXEL,
    Rig,
    base_to_height,
    design_rig,
    flying_height,
    footprint,
    ground_sample_distance,
)
from stereo.synth.control import ground_control, seen_by_all, spread, tie_points
from stereo.synth.radiometry import PSF_HALO, expose_rows, random_radiometry
from stereo.synth.raycast import RayCaster
from stereo.synth.terrain import KINDS, Terrain, bilinear, elevation_span, make_terrain, scale_relief
from stereo.synth.texture import ProceduralTexture, Texture, make_texture
from stereo.synth.visibility import overlap_fraction, pixel_lattice

# The frame: UTM zone 33 north (EPSG:32633) around easting 500 km, northing 4200 km.
EPSG = 32633
FRAME_ORIGIN = (500_000.0, 4_200_000.0)
FRAME_SPREAD = (40_000.0, 60_000.0)
BASE_ELEVATION_M = (150.0, 450.0)
GCP_COUNT = 12
GCP_NOISE_PX = 0.3
TIEPOINT_COUNT = 5
TIEPOINT_ERROR_PX = (2.0, 4.0)
VIEW_NAMES = ("left", "right", "third")
# Largest image side. Images are rendered, exposed and written by strips of
# IMAGE_STRIP_ROWS rows (the TIFF tile), never held whole.
MAX_SIZE = 16384
IMAGE_STRIP_ROWS = IMAGE_TILE
# Sides up to EXACT_MAX_SIZE (the largest before scenes were made by parts)
# render the exact scene: a heightfield of half-GSD cells and the texture
# rasterised on quarter-GSD cells, whose grid must stay within OpenCV's
# 32767-pixel limit (checked once the footprints are known). Larger sides
# would need some 16 GB of texture at 8192 px: they render a heightfield of
# at most LARGE_HEIGHTFIELD_CELLS a side (cells a whole number of GSDs, its
# nodes on truth cell centres) and the procedural texture, evaluated at the
# ray hits (stereo.synth.texture.ProceduralTexture).
EXACT_MAX_SIZE = 2048
TEXTURE_MAX_CELLS = 32767
LARGE_HEIGHTFIELD_CELLS = 4096
# Pixels rendered at once: ~100 MB of ray caster arrays.
RENDER_PIXELS = 1 << 20
# Truth DEM rows made at once: the GeoTIFF's tile (a truth row of a 16384 px
# pair has some 30000 cells, each made through a few float64 temporaries).
TRUTH_STRIP_ROWS = 256
# What truth/dem.tif covers (:func:`_truth_rows`), recorded in scene.json:
# scenes written when it covered the stereo coverage only render again.
TRUTH_COVERS = "columns seen by any view"
# Where along a truth cell's column (0 the lowest ground, 1 its top) it is
# projected to tell whether a view sees part of it.
COLUMN_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)
# A relief asked for stays below this fraction of the flying height, so that
# the terrain stays well below the cameras.
MAX_RELIEF_OF_HEIGHT = 0.5
MIN_RELIEF_M = 1.0
MAX_GCP_NOISE_PX = 5.0
# The relief asked for is met over the truth DEM's cells within this fraction,
# by at most RELIEF_ROUNDS rescalings (the cells move with the relief).
RELIEF_TOLERANCE = 1e-3
RELIEF_ROUNDS = 8
# The least share of each other's ground that two views must truly see
# (the measured overlap, both ways) for a pair to be made.
MIN_SEEN_OVERLAP = 0.1
# Options added after the first sample pairs: left out of the recorded spec
# and the command line at their defaults, so that those pairs stay identical.
_LATER_OPTIONS = {"relief": None, "gcp_noise": GCP_NOISE_PX, "focal": FOCAL_PER_PIXEL}
FOCAL_RANGE = (1.0, 20.0)


@dataclass(frozen=True)
class SynthSpec:
    """Options of ``stereo synth`` (see its help for each)."""

    terrain: str = "hills"
    seed: int = 0
    size: int = 1024
    views: int = 2
    off_nadir: float = 30.0
    roll_diff: float = 40.0
    scale: float = 1.2
    bits: int = 8
    gsd: float = 1.0
    base_height: float = 0.5
    overlap: float = 0.7
    relief: float | None = None
    gcp_noise: float = GCP_NOISE_PX
    focal: float = FOCAL_PER_PIXEL

    def __post_init__(self) -> None:
        def integer(v) -> bool:
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        def number(v) -> bool:
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) \
                and math.isfinite(v)

        checks = (
            ("terrain", lambda v: v in KINDS, f"one of {', '.join(KINDS)}"),
            ("seed", lambda v: integer(v) and v >= 0, "an integer >= 0"),
            ("size", lambda v: integer(v) and 64 <= v <= MAX_SIZE, f"an integer from 64 to {MAX_SIZE}"),
            ("views", lambda v: integer(v) and v in (2, 3), "2 or 3"),
            ("off_nadir", lambda v: number(v) and 10.0 <= v <= 60.0, "10 to 60 degrees"),
            ("roll_diff", lambda v: number(v) and -180.0 <= v <= 180.0, "-180 to 180 degrees"),
            ("scale", lambda v: number(v) and 0.5 <= v <= 2.0, "a ratio from 0.5 to 2"),
            ("bits", lambda v: integer(v) and v in (8, 16), "8 or 16"),
            ("gsd", lambda v: number(v) and 0.05 <= v <= 50.0, "0.05 to 50 metres"),
            ("base_height", lambda v: number(v) and 0.05 <= v <= 1.5, "0.05 to 1.5"),
            ("overlap", lambda v: number(v) and 0.3 <= v <= 1.0, "a fraction from 0.3 to 1"),
            ("relief", lambda v: v is None or (number(v) and v >= MIN_RELIEF_M),
             f"a peak-to-valley height of at least {MIN_RELIEF_M:g} metres"),
            ("gcp_noise", lambda v: number(v) and 0.0 <= v <= MAX_GCP_NOISE_PX,
             f"0 to {MAX_GCP_NOISE_PX:g} px"),
            ("focal", lambda v: number(v) and FOCAL_RANGE[0] <= v <= FOCAL_RANGE[1],
             f"{FOCAL_RANGE[0]:g} to {FOCAL_RANGE[1]:g} focal lengths per pixel of image side"),
        )
        for name, ok, expected in checks:
            if not ok(getattr(self, name)):
                raise ConfigError(f"synth: --{name.replace('_', '-')}: expected {expected}, "
                                  f"got {getattr(self, name)!r}")
        if self.relief is not None:
            highest = MAX_RELIEF_OF_HEIGHT * flying_height(self.size, self.gsd, self.off_nadir, self.focal)
            if self.relief > highest:
                raise ConfigError(
                    f"synth: --relief: expected at most {highest:.0f} m, {MAX_RELIEF_OF_HEIGHT:g} of the flying "
                    f"height at this size, GSD, off-nadir angle and focal length (raise --focal), got {self.relief!r}")

    @property
    def view_names(self) -> tuple[str, ...]:
        return VIEW_NAMES[: self.views]

    def command(self, out: str) -> str:
        """The ``stereo synth`` command line that makes this pair in ``out``
        (the later options only when they are not at their defaults)."""
        later = "".join(f" --{name.replace('_', '-')} {getattr(self, name):g}" for name in self.record()
                        if name in _LATER_OPTIONS)
        return (f"stereo synth --out {out} --terrain {self.terrain} --seed {self.seed} --size {self.size} "
                f"--views {self.views} --off-nadir {self.off_nadir:g} --roll-diff {self.roll_diff:g} "
                f"--scale {self.scale:g} --bits {self.bits} --gsd {self.gsd:g} "
                f"--base-height {self.base_height:g} --overlap {self.overlap:g}{later}")

    def record(self) -> dict:
        """The spec as ``truth/scene.json`` records it: every option, but the
        later ones (:data:`_LATER_OPTIONS`) only when not at their defaults."""
        return {name: value for name, value in asdict(self).items()
                if name not in _LATER_OPTIONS or value != _LATER_OPTIONS[name]}

    def rendered_in(self, folder) -> bool:
        """Whether the pair folder ``folder`` holds this spec's render: its
        ``truth/scene.json`` records this spec (compared as JSON holds it) and
        the truth's coverage :data:`TRUTH_COVERS`, so that a cache of rendered
        scenes renders only what changed."""
        try:
            scene = json.loads((Path(folder) / "truth" / "scene.json").read_text())
            recorded = scene["spec"]
        except (OSError, ValueError, KeyError, TypeError):
            return False
        return recorded == json.loads(json.dumps(self.record())) and scene.get("truth_covers") == TRUTH_COVERS


@dataclass(frozen=True, eq=False)
class SyntheticPair:
    """A rendered pair and its truth.

    Attributes
    ----------
    spec : SynthSpec
    images : {view: (size, size) uint8 or uint16 array}
        0 where a pixel sees no terrain; empty for a pair made by
        :func:`prepare_pair`, whose images are rendered by strips
        (:meth:`view_strips`).
    cameras : {view: (3, 4) array}
        True cameras, world (x, y, z, 1) to pixel (u, v, 1).
    terrain : Terrain
        The rendered heightfield (cells of half the GSD; of a whole number
        of GSDs for a large scene) and its cover.
    caster : RayCaster
        On the rendered heightfield.
    truth_dem : (H, W) float32 array or None
        The heightfield at the truth grid's cell centres, NaN where no view
        sees any of a cell's column (:func:`_truth_rows`); None for a pair
        made by :func:`prepare_pair` (:meth:`truth_strips`).
    truth_grid : GeoGrid
    gcps : GroundControl
    tiepoints : (uv_left, uv_right)
    tiepoints_third : (uv_left, uv_third) or None
    scene : dict
        Parameters and measured figures (``truth/scene.json``).
    timings : dict
        Seconds spent making the scene, rendering, and in all.
    texture : Texture or ProceduralTexture
    radiometry : {view: Radiometry}
    exact : bool
        The exact scene (sizes up to :data:`EXACT_MAX_SIZE`), else the large one.
    """

    spec: SynthSpec
    images: dict
    cameras: dict
    terrain: Terrain
    caster: RayCaster
    truth_dem: np.ndarray
    truth_grid: GeoGrid
    gcps: GroundControl
    tiepoints: tuple
    tiepoints_third: tuple | None
    scene: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    texture: Texture | ProceduralTexture | None = None
    radiometry: dict = field(default_factory=dict)
    exact: bool = True

    def view_strips(self):
        """``(view, strips)`` for each view in order, ``strips`` an iterator
        of the view's image by strips of :data:`IMAGE_STRIP_ROWS` rows. The
        views share one noise generator: consume each before the next."""
        rng_noise = _streams(self.spec)[5]
        for name in self.spec.view_names:
            yield name, self._strips(name, rng_noise)

    def _strips(self, name: str, rng_noise: np.random.Generator):
        size = self.spec.size
        for r0 in range(0, size, IMAGE_STRIP_ROWS):
            r1 = min(size, r0 + IMAGE_STRIP_ROWS)
            a, b = max(0, r0 - PSF_HALO), min(size, r1 + PSF_HALO)
            # Rays by blocks of rows: the ray caster's arrays grow with the rays cast at once.
            step = max(1, RENDER_PIXELS // size)
            radiance = np.concatenate([
                render_radiance(self.caster, self.texture, self.cameras[name], size, rows=(c, min(b, c + step)))
                for c in range(a, b, step)])
            yield expose_rows(radiance, self.radiometry[name], rng_noise, self.spec.bits, r0 - a, b - r1)

    def truth_strips(self):
        """The truth DEM (see ``truth_dem``) by strips of :data:`TRUTH_STRIP_ROWS` rows."""
        lowest = self.terrain.heightfield.z_range()[0]
        for r0 in range(0, self.truth_grid.height, TRUTH_STRIP_ROWS):
            r1 = min(self.truth_grid.height, r0 + TRUTH_STRIP_ROWS)
            yield _truth_rows(self.terrain, self.truth_grid, self.cameras, self.spec.size, self.exact, r0, r1,
                              columns_from=lowest)


def _footprint_bounds(cameras: dict, size: int, z_lo: float, z_hi: float) -> tuple[float, float, float, float]:
    """Bounding box of where the image borders meet the planes ``z_lo`` and
    ``z_hi``: every ray that meets the terrain between them lands inside."""
    edge = np.linspace(-0.5, size - 0.5, 33)
    border = np.concatenate([
        np.column_stack([edge, np.full_like(edge, -0.5)]),
        np.column_stack([edge, np.full_like(edge, size - 0.5)]),
        np.column_stack([np.full_like(edge, -0.5), edge]),
        np.column_stack([np.full_like(edge, size - 0.5), edge]),
    ])
    points = []
    for P in cameras.values():
        for z in (z_lo, z_hi):  # the plane's homography: P's columns x, y and z z + 1
            Hp = np.column_stack([P[:, 0], P[:, 1], P[:, 2] * z + P[:, 3]])
            xy1 = np.column_stack([border, np.ones(len(border))]) @ np.linalg.inv(Hp).T
            points.append(xy1[:, :2] / xy1[:, 2:])
    points = np.concatenate(points)
    return (*points.min(axis=0), *points.max(axis=0))


def _grids(bounds, gsd: float, exact: bool = True) -> tuple[GeoGrid, GeoGrid]:
    """Truth grid (cells of ``gsd``, corners on multiples of it) and the
    heightfield grid: for the exact scene half cells, every other node on a
    truth cell centre; for the large one cells of ``k`` GSDs, each node on a
    truth cell centre, ``k`` the least keeping :data:`LARGE_HEIGHTFIELD_CELLS`."""
    x_lo, y_lo, x_hi, y_hi = bounds
    margin = 0.03 * max(x_hi - x_lo, y_hi - y_lo) + 10 * gsd
    x_min = math.floor((x_lo - margin) / gsd) * gsd
    y_max = math.ceil((y_hi + margin) / gsd) * gsd
    truth = GeoGrid.from_bounds(x_min, y_lo - margin, x_hi + margin, y_max, gsd, EPSG)
    if exact:
        fine = GeoGrid(truth.x_min + gsd / 4, truth.y_max - gsd / 4, gsd / 2, 2 * truth.width - 1,
                       2 * truth.height - 1, EPSG)
        return truth, fine
    k = -(-(max(truth.shape) - 1) // (LARGE_HEIGHTFIELD_CELLS - 1))
    fine = GeoGrid(truth.x_min - gsd * (k - 1) / 2, truth.y_max + gsd * (k - 1) / 2, gsd * k,
                   -(-(truth.width - 1) // k) + 1, -(-(truth.height - 1) // k) + 1, EPSG)
    return truth, fine


def render_radiance(caster: RayCaster, texture: Texture | ProceduralTexture, P, size: int,
                    rows: tuple[int, int] | None = None) -> np.ndarray:
    """Radiance seen by camera ``P`` on rows ``rows[0] .. rows[1] - 1`` (all
    by default) of its ``(size, size)`` image, NaN where no terrain is seen;
    each pixel samples the texture at its ray's first hit, with the pyramid
    level of its ground footprint. Pixels are independent: rows rendered
    apart equal the same rows rendered whole."""
    r0, r1 = rows if rows is not None else (0, size)
    u, v = np.meshgrid(np.arange(size, dtype=float), np.arange(r0, r1, dtype=float))
    hits = caster.cast_pixels(P, np.column_stack([u.ravel(), v.ravel()]))
    radiance = np.full(len(hits), np.nan)
    seen = np.all(np.isfinite(hits), axis=1)
    X = hits[seen]
    radiance[seen] = texture.sample(X[:, 0], X[:, 1], footprint(P, X))
    return radiance.reshape(r1 - r0, size)


def _truth_dem(terrain: Terrain, truth: GeoGrid, cameras: dict, size: int, exact: bool = True,
               stride: int = 1) -> np.ndarray:
    """The heightfield at the truth cell centres (every ``stride``-th), NaN
    outside the stereo coverage: cells whose centre projects inside the left
    image and at least one other (the ground a DEM can be made of, over which
    the relief is measured)."""
    return _truth_rows(terrain, truth, cameras, size, exact, 0, truth.height, stride)


def _truth_rows(terrain: Terrain, truth: GeoGrid, cameras: dict, size: int, exact: bool, r0: int, r1: int,
                stride: int = 1, columns_from: float | None = None) -> np.ndarray:
    """Rows ``r0 .. r1 - 1`` (every ``stride``-th row and column) of the
    heightfield at the truth cell centres: NaN outside the stereo coverage
    (:func:`_truth_dem`), or with ``columns_from`` (the lowest ground, m)
    where no view sees any of the cell's column from there up (below): the
    truth DEM as written, ``truth/dem.tif``.

    The written truth reaches past the stereo coverage because ``stereo eval``
    casts rays on it to tell which cells both cameras see. A wall or slope
    that hides a cell from a camera lies on the ray through the cell's pixel,
    inside that view, but the cell it stands on may project outside it: a
    tall building's roof leaves the image while its wall shows. So a cell is
    kept where its column, from the lowest ground up to its top (sampled at
    :data:`COLUMN_FRACTIONS` of its height), projects inside some view. Cut at
    the stereo coverage, the truth lost those occluders, and the cells they
    hide were scored as seen: up to a tenth of an oblique town's ground."""
    x, _ = truth.colrow_to_xy(np.arange(truth.width), 0.0)
    _, y = truth.colrow_to_xy(0.0, np.arange(truth.height))
    # Relative to the grid centre: UTM-sized products would lose digits.
    x0, y0 = float(x.mean()), float(y.mean())
    x, y = x[::stride], y[r0:r1:stride]
    hf = terrain.heightfield
    if exact:  # every other heightfield node is a truth cell centre
        dem = hf.z[2 * r0: 2 * r1: 2 * stride, :: 2 * stride].astype(np.float32)
    else:
        col, row = hf.grid.xy_to_colrow(x[None, :], y[:, None])
        dem = bilinear(hf.z, col, row).astype(np.float32)
    x, y = (x - x0)[None, :], (y - y0)[:, None]

    def inside(P: np.ndarray, z: np.ndarray) -> np.ndarray:
        p = P[:, 3] + P[:, 0] * x0 + P[:, 1] * y0
        w = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + p[2]
        u = (P[0, 0] * x + P[0, 1] * y + P[0, 2] * z + p[0]) / w
        v = (P[1, 0] * x + P[1, 1] * y + P[1, 2] * z + p[1]) / w
        return (u >= -0.5) & (u <= size - 0.5) & (v >= -0.5) & (v <= size - 0.5)

    if columns_from is None:
        seen = {name: inside(P, dem) for name, P in cameras.items()}
        other = np.logical_or.reduce([m for name, m in seen.items() if name != "left"])
        return np.where(seen["left"] & other, dem, np.float32(np.nan))
    column = [columns_from + f * (dem - columns_from) for f in COLUMN_FRACTIONS]
    covered = np.logical_or.reduce([inside(P, z) for P in cameras.values() for z in column])
    return np.where(covered, dem, np.float32(np.nan))


def _check_texture_size(truth: GeoGrid) -> None:
    """Refuse a scene whose texture grid (four cells per truth cell) would
    exceed OpenCV's limit, before anything is made."""
    side = 4 * max(truth.width, truth.height)
    if side > TEXTURE_MAX_CELLS:
        raise ConfigError(f"synth: the footprints are too wide: the texture would be {side} cells across, over "
                          f"OpenCV's {TEXTURE_MAX_CELLS}; lower --size, --scale, --off-nadir or --relief")


def _relief_stride(truth: GeoGrid) -> int:
    """Every how many truth cells the relief is measured: all of them for
    the sizes of the exact scene, else about the heightfield's nodes."""
    return max(1, -(-max(truth.shape) // LARGE_HEIGHTFIELD_CELLS))


def seen_relief(terrain: Terrain, truth: GeoGrid, cameras: dict, size: int, exact: bool = True) -> float:
    """Peak-to-valley height (m) of the terrain over the truth DEM's cells
    (the ground a DEM can be made of, :func:`_truth_dem`; for a large scene
    over every :func:`_relief_stride`-th); NaN when there are none."""
    dem = _truth_dem(terrain, truth, cameras, size, exact, 1 if exact else _relief_stride(truth))
    valid = dem[np.isfinite(dem)]
    return float(valid.max() - valid.min()) if valid.size else math.nan


def with_relief(terrain: Terrain, relief: float, base: float, truth: GeoGrid, cameras: dict, size: int,
                exact: bool = True) -> Terrain:
    """``terrain`` scaled above ``base`` (:func:`~stereo.synth.terrain.scale_relief`)
    until its peak-to-valley height over the truth DEM's cells is ``relief``
    within :data:`RELIEF_TOLERANCE`; those cells move with the relief, hence
    a few rounds."""
    made, scaled = terrain, terrain
    factor = 1.0
    tried: list[tuple[float, float]] = []  # (factor, relief seen): secant steps on the factor
    for _ in range(RELIEF_ROUNDS):
        span = seen_relief(scaled, truth, cameras, size, exact)
        if not math.isfinite(span):
            raise DegenerateError(f"synth: --relief {relief:g}: no ground is seen by both views; raise --overlap or "
                                  "--base-height")
        if not span > 0 or abs(span - relief) <= RELIEF_TOLERANCE * relief:
            break
        tried.append((factor, span))
        if len(tried) == 1 or tried[-1][1] == tried[-2][1]:
            factor *= relief / span
        else:
            (f0, s0), (f1, s1) = tried[-2:]
            factor = max(f1 + (relief - s1) * (f1 - f0) / (s1 - s0), 0.5 * f1)
        scaled = scale_relief(made, factor, base)
    return scaled


def _check_seen_overlap(measured: dict, spec: SynthSpec) -> None:
    """A pair whose views truly see less than :data:`MIN_SEEN_OVERLAP` of
    each other's ground is refused: the overlap asked for is met on a plane,
    and relief high for the flying height can move the footprints apart
    (a draw of scripts/bench_corpus.py kept almost none of the overlap it
    asked for), which leaves no pair to match."""
    for name, share in measured["overlap"].items():
        seen = min(share, measured["overlap_of_other"][name])
        if seen < MIN_SEEN_OVERLAP:
            raise DegenerateError(f"synth: the {name} view truly sees {100 * seen:.1f} % of the left's ground "
                                  f"(--overlap {spec.overlap:g} is met on a plane), less than "
                                  f"{100 * MIN_SEEN_OVERLAP:g} %; lower --relief or --off-nadir")


def _measure(caster: RayCaster, cameras: dict, size: int, tolerance: float) -> dict:
    """Overlap of each other view with the left (``overlap``: the fraction of
    the left image's terrain pixels that the view truly sees;
    ``overlap_of_other``: the reverse), GSD at each image centre,
    base-to-height ratios over the mean elevation of the left image's ground."""
    centre = np.array([[(size - 1) / 2, (size - 1) / 2]])
    lattice_hits = caster.cast_pixels(cameras["left"], pixel_lattice((size, size), 8))
    z_mean = float(np.nanmean(lattice_hits[:, 2]))
    measured = {"mean_elevation_m": z_mean, "gsd_m": {}, "overlap": {}, "overlap_of_other": {}, "base_to_height": {}}
    # Every 4th pixel up to 2048 px, about 512 x 512 rays above.
    step = max(4, size // 512)
    for name, P in cameras.items():
        hit = caster.cast_pixels(P, centre)
        measured["gsd_m"][name] = float(ground_sample_distance(P, hit)[0])
        if name != "left":
            measured["overlap"][name] = overlap_fraction(caster, cameras["left"], P, (size, size), tolerance, step)
            measured["overlap_of_other"][name] = overlap_fraction(caster, P, cameras["left"], (size, size),
                                                                  tolerance, step)
            measured["base_to_height"][name] = base_to_height(cameras["left"], P, z_mean)
    return measured


def _streams(spec: SynthSpec) -> list[np.random.Generator]:
    """Independent generators for frame, cameras, terrain, texture,
    radiometry, sensor noise and control points."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence(spec.seed).spawn(7)]


def frame_and_rig(spec: SynthSpec) -> tuple[tuple[float, float], float, float, Rig]:
    """The frame (origin easting and northing, base elevation), the
    reference elevation the cameras aim at, and the rig of ``spec``: the
    part of a pair that needs no rendering."""
    rng_frame, rng_cameras = _streams(spec)[:2]
    origin = (round(FRAME_ORIGIN[0] + rng_frame.uniform(-1, 1) * FRAME_SPREAD[0]),
              round(FRAME_ORIGIN[1] + rng_frame.uniform(-1, 1) * FRAME_SPREAD[1]))
    base = round(float(rng_frame.uniform(*BASE_ELEVATION_M)), 1)
    z_ref = base + elevation_span(spec.terrain, spec.size * spec.gsd, spec.relief)[0]
    rig = design_rig(rng_cameras, origin=origin, z_ref=z_ref, size=spec.size, views=spec.views,
                     off_nadir_deg=spec.off_nadir, roll_diff_deg=spec.roll_diff, scale=spec.scale, gsd=spec.gsd,
                     base_height=spec.base_height, overlap=spec.overlap, focal_per_pixel=spec.focal)
    return origin, base, z_ref, rig


def prepare_pair(spec: SynthSpec, exact: bool | None = None) -> SyntheticPair:
    """Everything of the pair that ``spec`` describes but its images and
    truth DEM, which :meth:`SyntheticPair.view_strips` and
    :meth:`SyntheticPair.truth_strips` render by strips (see the module
    docstring). ``exact`` chooses the exact or the large scene (default: by
    the size, :data:`EXACT_MAX_SIZE`; the tests make small large scenes)."""
    started = time.perf_counter()
    _, _, rng_terrain, rng_texture, rng_radiometry, _, rng_control = _streams(spec)
    origin, base, z_ref, rig = frame_and_rig(spec)
    scale_m = spec.size * spec.gsd
    greatest = elevation_span(spec.terrain, scale_m, spec.relief)[1]
    cameras = rig.cameras
    exact = spec.size <= EXACT_MAX_SIZE if exact is None else exact
    truth_grid, fine_grid = _grids(_footprint_bounds(cameras, spec.size, base, base + greatest), spec.gsd, exact)
    if exact:
        _check_texture_size(truth_grid)
    terrain = make_terrain(spec.terrain, rng_terrain, fine_grid, scale_m, base)
    if spec.relief is not None:
        terrain = with_relief(terrain, spec.relief, base, truth_grid, cameras, spec.size, exact)
    caster = RayCaster(terrain.heightfield)
    # The exact scene's texture cells are half its heightfield's, a quarter of the GSD.
    texture = make_texture(rng_texture, terrain) if exact else ProceduralTexture(rng_texture, terrain, spec.gsd / 4)
    radiometry = {name: random_radiometry(rng_radiometry) for name in VIEW_NAMES}
    timings = {"scene_s": time.perf_counter() - started}

    # Terrain points: the heightfield's bilinear surface is within this of a
    # ray hit (the exact scene's tolerance, in cells of the heightfield it renders).
    tolerance = 0.05 * fine_grid.resolution
    size2 = (spec.size, spec.size)
    step = max(2, spec.size // 64)
    # Far enough inside that a tie point's error (and a GCP's noise) keeps it on the image.
    margin = max(0.02 * spec.size, TIEPOINT_ERROR_PX[1] + 1.0)
    uv_all, X_all = seen_by_all(caster, cameras, size2, spec.view_names, step, tolerance, margin, spec.gsd,
                                GCP_COUNT + TIEPOINT_COUNT)
    chosen = spread(uv_all, GCP_COUNT + TIEPOINT_COUNT, rng_control)
    gcps = ground_control(X_all[chosen[:GCP_COUNT]], cameras, spec.view_names, spec.gcp_noise, rng_control)
    tie = chosen[GCP_COUNT:]
    tiepoints = tie_points(uv_all[tie], X_all[tie], cameras["right"], TIEPOINT_ERROR_PX, rng_control)
    tiepoints_third = None
    if spec.views == 3:
        uv3, X3 = seen_by_all(caster, cameras, size2, ("left", "third"), step, tolerance, margin, spec.gsd,
                              TIEPOINT_COUNT)
        pick = spread(uv3, TIEPOINT_COUNT, rng_control)
        tiepoints_third = tie_points(uv3[pick], X3[pick], cameras["third"], TIEPOINT_ERROR_PX, rng_control)

    measured = _measure(caster, cameras, spec.size, tolerance)
    _check_seen_overlap(measured, spec)
    timings["total_s"] = time.perf_counter() - started
    scene = {
        "spec": spec.record(),
        "terrain": spec.terrain,
        "seed": spec.seed,
        "off_nadir_deg": spec.off_nadir,
        "roll_diff_deg": spec.roll_diff,
        "scale_ratio": spec.scale,
        "gsd_m": spec.gsd,
        "base_to_height": spec.base_height,
        "epsg": EPSG,
        "origin_xy": list(origin),
        "base_elevation_m": base,
        "reference_elevation_m": z_ref,
        "relief_m": terrain.relief,
        "flying_height_m": rig.height,
        "base_m": rig.base,
        "target_shift_m": rig.shift,
        "heightfield_cell_m": fine_grid.resolution,
        "texture_cell_m": texture.grid.resolution,
        "radiometry": {name: radiometry[name].as_dict() for name in spec.view_names},
        "gcp_noise_px": spec.gcp_noise,
        "truth_covers": TRUTH_COVERS,
        "tiepoint_error_px": list(TIEPOINT_ERROR_PX),
        "measured": measured,
    }
    if not exact:  # recorded only for the large scene: the exact scene's records stay as they were
        scene["large_scene"] = True
    return SyntheticPair(spec, {}, cameras, terrain, caster, None, truth_grid, gcps, tiepoints, tiepoints_third,
                         scene, timings, texture, radiometry, exact)


def render_pair(spec: SynthSpec, exact: bool | None = None) -> SyntheticPair:
    """Render the pair that ``spec`` describes, its images and truth DEM in
    memory (:func:`prepare_pair`, then every strip)."""
    started = time.perf_counter()
    pair = prepare_pair(spec, exact)
    images = {name: np.concatenate(list(strips)) for name, strips in pair.view_strips()}
    truth_dem = np.concatenate(list(pair.truth_strips()))
    timings = dict(pair.timings, render_s=time.perf_counter() - started - pair.timings["total_s"],
                   total_s=time.perf_counter() - started)
    return dataclasses.replace(pair, images=images, truth_dem=truth_dem, timings=timings)


# What ``stereo synth`` writes: ``--force`` replaces only a folder of these files.
SYNTH_OUTPUT = OutputKind(
    what="a `stereo synth` pair folder", maker="`stereo synth`", marker="truth/scene.json",
    marker_keys=("spec", "terrain", "seed"),
    names=("left.tif", "right.tif", "third.tif", "tiepoints.csv", "tiepoints_third.csv", "gcps.csv", "pair.yaml",
           "truth/dem.tif", "truth/cameras.json", "truth/scene.json"),
)


def _array_strips(array: np.ndarray):
    return (array[r0: r0 + IMAGE_STRIP_ROWS] for r0 in range(0, array.shape[0], IMAGE_STRIP_ROWS))


def write_synthetic_pair(pair: SyntheticPair, folder, force: bool = False, command: str | None = None) -> Path:
    """Write ``pair`` as a pair folder (all or nothing; an existing folder
    only with ``force``): images as tiled TIFFs and the truth DEM as a tiled
    GeoTIFF, both written by strips, rendered now for a pair of
    :func:`prepare_pair`. ``command`` (the command line that made it) is
    recorded in ``truth/scene.json``."""
    spec = pair.spec
    scene = dict(pair.scene, command=command or spec.command(str(folder)))
    views = (((name, _array_strips(pair.images[name])) for name in spec.view_names) if pair.images
             else pair.view_strips())

    def image_writer(view: str):
        def write(path: Path) -> None:
            # write_pair writes the views in order, the order they must be rendered in (one noise stream).
            name, strips = next(views)
            if name != view:
                raise RuntimeError(f"write_synthetic_pair: {view} asked before {name}")
            write_image_strips(path, strips, (spec.size, spec.size), spec.bits)
        return write

    truth = _array_strips(pair.truth_dem) if pair.truth_dem is not None else pair.truth_strips()
    with atomic_output_dir(folder, force, kind=SYNTH_OUTPUT) as tmp:
        write_pair(tmp, image_writer("left"), image_writer("right"), pair.tiepoints, pair.gcps,
                   crs=f"EPSG:{EPSG}", dem_resolution=float(spec.gsd),
                   third=image_writer("third") if spec.views == 3 else None,
                   tiepoints_third=pair.tiepoints_third, bits=spec.bits,
                   truth_dem=lambda path: write_geotiff_strips(path, truth, pair.truth_grid),
                   truth_cameras=pair.cameras)
        (tmp / "truth" / "scene.json").write_text(json.dumps(scene, indent=1), encoding="utf-8")
    return Path(folder)


def synthesize(folder, spec: SynthSpec, force: bool = False, command: str | None = None) -> SyntheticPair:
    """Render ``spec`` and write it to ``folder`` by strips, never holding an
    image or the truth DEM whole; returns the pair (without them). An
    existing ``folder`` without ``force`` is refused before any rendering."""
    check_output_dir(folder, force, kind=SYNTH_OUTPUT)
    pair = prepare_pair(spec)
    started = time.perf_counter()
    write_synthetic_pair(pair, folder, force, command)
    render_s = time.perf_counter() - started
    return dataclasses.replace(pair, timings=dict(pair.timings, render_s=render_s,
                                                  total_s=pair.timings["total_s"] + render_s))
