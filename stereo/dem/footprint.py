"""Where the images see the ground: the band along their edges that area correlation cannot match.

An area-correlation match needs its whole window in both images, so the
ground within half a window of an image's edge is seen but never matched
(the search's windows may reach a few pixels past the second image's edge,
:data:`stereo.match.epipolar.SEARCH_CORE`, not the first's). This module owns
the test the DEM stage extends its fill by (:func:`stereo.dem.layers.fill_holes`'
``reach``): which cells, at a given height, project into at least two of the
run's images and lie within :data:`EDGE_BAND_PX` of the edge of one of them
(:class:`ViewFootprint`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo.geometry.projection import inside_image, project
from stereo.io.crs import reproject_xy

# The band (px) along an image's edge where the correlation windows of the
# dense search do not fit: half the default window (9 px; 11 when the band
# was measured), and the pixels more whose windows, mirrored past the edge,
# score too low.
# On scripts/bench_corpus.py's easy scenes the DEM missed 30-75 % of the
# ground seen within 6 px of an edge, and almost none further in.
EDGE_BAND_PX = 8.0


@dataclass(frozen=True)
class ViewFootprint:
    """The run's absolute ``cameras`` (V (3, 4) arrays, world to pixels) and
    image ``sizes`` (V (width, height)); the DEM's cells are in EPSG
    ``grid_epsg``, the cameras' world in ``world_epsg`` (None: the same)."""

    cameras: tuple
    sizes: tuple
    grid_epsg: int | None = None
    world_epsg: int | None = None

    def edge_band(self, xyz: np.ndarray) -> np.ndarray:
        """(N,) bool: the points ``xyz`` (N, 3) of the DEM's CRS that fall
        inside at least two of the images, within :data:`EDGE_BAND_PX` of
        the edge of one of those."""
        xyz = np.asarray(xyz, dtype=float)
        if self.grid_epsg is not None and self.world_epsg is not None and self.grid_epsg != self.world_epsg:
            xyz = reproject_xy(xyz, self.grid_epsg, self.world_epsg)
        seen = np.zeros(len(xyz), int)
        near_edge = np.zeros(len(xyz), bool)
        for P, size in zip(self.cameras, self.sizes, strict=True):
            uv = project(np.asarray(P, dtype=float), xyz)
            inside = inside_image(uv, size)
            seen += inside
            near_edge |= inside & ~inside_image(uv, size, EDGE_BAND_PX)
        return (seen >= 2) & near_edge
