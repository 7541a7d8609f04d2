"""The memory ceiling of a run, and whether and how it tiles under it (issue 18).

Owns :func:`plan_tiling`: from the first image's size, the ``tiling``
config section and the ceiling (``stereo run --max-memory``, by default half
the machine's memory), whether the run matches the whole image at once
(:func:`stereo.match.pipeline.match_pair`) or by tiles read by window
(:mod:`stereo.match.tiled`), the tiles' side and how many worker processes
match them at once, so that the peak resident memory of the run's process
tree stays under the ceiling; and :func:`parse_memory`, the flag's value.

The bytes per pixel are peaks of whole runs measured by
``scripts/bench_scale.py`` (its figures are in BENCHMARKS.md), rounded up:
a model with a margin, not a guarantee of the last megabyte.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass

from stereo.config import TilingConfig
from stereo.errors import ConfigError

# The whole-image run's peak per pixel of the first image, and its fixed part.
WHOLE_BYTES_PER_PIXEL = 350
WHOLE_BYTES_FIXED = 300_000_000
# A tiled run's parent process: the interpreter, the coarse level the
# geometry is found on (stereo.match.tiled.GEOMETRY_MAX_PIXELS), the sample
# of matches and points, a tile's triangulation and the DEM's tiles.
TILED_BYTES_FIXED = 600_000_000
# A tile's dense stage per pixel of its first window (the second window's
# share, the pyramids, the cost planes included).
TILE_BYTES_PER_PIXEL = 700
# A worker process's interpreter and imports.
WORKER_BYTES = 150_000_000
# Tiles are multiples of this side (the first image's TIFF tiles, or a
# multiple of them), and at most TILE_PX_MAX: larger tiles are no faster.
TILE_PX_STEP = 256
TILE_PX_MAX = 2048
# The tile side a run chooses when the ceiling allows it, and the images
# matched whole: up to two such tiles. The dense stage's cost per pixel
# grows with the image (its coarsest level has more candidates to visit),
# so a large image matches faster by tiles; scripts/bench_scale.py decides it.
AUTO_TILE_PX = 1024
WHOLE_MAX_PIXELS = 2 * AUTO_TILE_PX**2

_UNITS = {"": 1e9, "g": 1e9, "gb": 1e9, "m": 1e6, "mb": 1e6, "t": 1e12, "tb": 1e12, "gib": 2**30, "mib": 2**20}


def parse_memory(text: str, flag: str = "--max-memory") -> float:
    """Gigabytes of a memory size such as ``2GB``, ``1500MB``, ``2`` (GB) or ``1.5GiB``."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([a-zA-Z]*)\s*", str(text))
    unit = match and match.group(2).lower()
    if not match or unit not in _UNITS or float(match.group(1)) <= 0:
        raise ConfigError(f"{flag}: expected a memory size such as 2GB, 1500MB or 1.5GiB, got {text!r}")
    return float(match.group(1)) * _UNITS[unit] / 1e9


def machine_memory() -> int | None:
    """Bytes of physical memory, or None when unknown."""
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def default_ceiling() -> float:
    """Half the machine's memory (bytes); 4 GB when it is unknown."""
    total = machine_memory()
    return total / 2 if total else 4e9


@dataclass(frozen=True)
class TilingPlan:
    """How a run matches: ``tile_px`` None for the whole image at once, else
    the tiles' side; ``workers`` processes matching tiles at once;
    ``ceiling`` and the model's ``estimate`` of the peak (bytes)."""

    tile_px: int | None
    workers: int
    ceiling: float
    estimate: float

    @property
    def tiled(self) -> bool:
        return self.tile_px is not None


def tile_bytes(tile_px: int) -> float:
    """The model's peak of one tile's dense stage (bytes): its first window
    is the tile and a margin of about the coarsest level's kernel."""
    levels = max(1, int(math.log2(max(tile_px, 64) / 64)) + 1)
    side = tile_px + 2 * (11 + 2 * 2**levels)
    return TILE_BYTES_PER_PIXEL * side**2


def tiled_estimate(tile_px: int, workers: int) -> float:
    """The model's peak of a tiled run (bytes): the parent, and each worker's
    interpreter and tile (one worker matches in the parent itself)."""
    extra = 0 if workers == 1 else workers * WORKER_BYTES
    return TILED_BYTES_FIXED + extra + workers * tile_bytes(tile_px)


def plan_tiling(shape: tuple[int, int], tiling: TilingConfig, workers: int = 1, ceiling: float | None = None,
                source: str = "--max-memory", can_tile: bool = True) -> TilingPlan:
    """The plan (:class:`TilingPlan`) for a first image of ``shape`` (rows,
    cols) with ``workers`` processes under ``ceiling`` bytes (None:
    ``tiling.max_memory_gb``, else :func:`default_ceiling`).

    ``tiling.tile_px`` 0 matches the image whole when it has at most
    :data:`WHOLE_MAX_PIXELS` pixels and the whole run's model fits, else by
    tiles of :data:`AUTO_TILE_PX` or the largest multiple of
    :data:`TILE_PX_STEP` that fits (fewer workers first when none would);
    a positive ``tile_px`` tiles with that side, and one at least the
    image's side matches it whole when the whole run's model fits. A ceiling too small for one
    tile of the smallest side is refused before any work, with the ceiling
    that would do; ``source`` names where the ceiling came from. With
    ``can_tile`` False (three views, which are matched whole) the plan is
    the whole image, refused when its model passes the ceiling."""
    if ceiling is None:
        ceiling = tiling.max_memory_gb * 1e9 if tiling.max_memory_gb is not None else default_ceiling()
        if tiling.max_memory_gb is not None and source == "--max-memory":
            source = "tiling.max_memory_gb"
    pixels = shape[0] * shape[1]
    whole = WHOLE_BYTES_FIXED + WHOLE_BYTES_PER_PIXEL * pixels
    if not can_tile:
        if whole > ceiling:
            raise ConfigError(f"{source}: three views are matched whole, which needs about {whole / 1e9:.3g} GB, "
                              f"over the ceiling of {ceiling / 1e9:.3g} GB; raise it, or run two views "
                              "(stereo run --views left right), which are matched by tiles")
        return TilingPlan(None, 1, ceiling, whole)
    one_tile = tiling.tile_px >= max(shape) or (tiling.tile_px == 0 and pixels <= WHOLE_MAX_PIXELS)
    if one_tile and whole <= ceiling:
        return TilingPlan(None, 1, ceiling, whole)
    if tiling.tile_px:
        sizes = [tiling.tile_px]
    else:
        longest = max(shape)
        sizes = [s for s in range(min(AUTO_TILE_PX, TILE_PX_STEP * math.ceil(longest / TILE_PX_STEP)),
                                  TILE_PX_STEP - 1, -TILE_PX_STEP)]
    for n in range(workers, 0, -1):
        for size in sizes:
            if tiled_estimate(size, n) <= ceiling:
                return TilingPlan(size, n, ceiling, tiled_estimate(size, n))
    smallest = tiled_estimate(sizes[-1], 1)
    raise ConfigError(f"{source}: {ceiling / 1e9:.3g} GB is too small for one tile of "
                      f"{sizes[-1]} px and the run around it; the smallest ceiling that would do is "
                      f"{math.ceil(smallest / 1e8) / 10:.1f} GB")
