"""Piecewise-linear interpolation of scattered points at a grid's cell centres.

Owns :func:`tin_at_centres`: the elevation of the Delaunay triangulation of
the points (a TIN) at the centres of a window's cells. Used by the DEM stage
(:func:`stereo.dem.layers.make_dem_window`) where a cell holds too few
points for their median to stand for its centre: a point lies anywhere in
its cell, up to the slope times half a cell off the centre's elevation,
and the harmonic fill between sparse points bends the surface into a dimple
around each of them; the plane through the three points around the centre
has neither error on a slope.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay, QhullError

from stereo.dem.grid import Window, cell_index
from stereo.io.geotiff import GeoGrid

# Triangles are rasterised in groups by the side of their bounding box in
# cells, each group's candidate centres one array of at most this many.
_CANDIDATES = 1_000_000


def tin_at_centres(xyz: np.ndarray, grid: GeoGrid, window: Window, max_edge_cells: float,
                   max_slope: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Elevation at the centre of every cell of ``window`` (of ``grid``) of
    the Delaunay triangulation of the points ``xyz`` (N, 3) in the window
    (in plan), NaN where no triangle with every edge at most
    ``max_edge_cells`` cells long and a slope of at most ``max_slope``
    (elevation units per unit of plan) covers the centre: the long triangles
    of the hull bridge wide holes and the footprint's bays, which the data do
    not support, and the steepest bridge steps. Returns a ``window.shape``
    float64 array, and the bool array of the centres that such steep
    triangles (of short edges) cover.

    Coordinates are taken in cells from the window's first centre, so the
    triangulation is well conditioned whatever the CRS's offsets.
    """
    out = np.full(window.shape, np.nan)
    steep = np.zeros(window.shape, bool)
    _, inside = cell_index(xyz, grid, window)
    col = (xyz[inside, 0] - grid.x_min) / grid.resolution - window.col0 - 0.5
    row = (grid.y_max - xyz[inside, 1]) / grid.resolution - window.row0 - 0.5
    z = xyz[inside, 2].astype(float)
    if len(z) < 3:
        return out, steep
    ref = float(np.median(z))
    try:
        simplices = Delaunay(np.column_stack([col, row])).simplices
    except QhullError:  # all the points on a line: no triangle
        return out, steep
    tc, tr = col[simplices], row[simplices]
    edges = np.hypot(tc - np.roll(tc, 1, axis=1), tr - np.roll(tr, 1, axis=1)).max(axis=1)
    c0, c1 = np.ceil(tc.min(axis=1)), np.floor(tc.max(axis=1))
    r0, r1 = np.ceil(tr.min(axis=1)), np.floor(tr.max(axis=1))
    tz = z[simplices] - ref
    # The plane's gradient (elevation units per cell): a - c and b - c span it.
    du, dv, dz = tc[:, :2] - tc[:, 2:], tr[:, :2] - tr[:, 2:], tz[:, :2] - tz[:, 2:]
    det = du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]
    safe = np.where(det != 0, det, 1.0)
    gx = (dz[:, 0] * dv[:, 1] - dz[:, 1] * dv[:, 0]) / safe
    gy = (du[:, 0] * dz[:, 1] - du[:, 1] * dz[:, 0]) / safe
    slope = np.where(det != 0, np.hypot(gx, gy) / grid.resolution, np.inf)
    short = (edges <= max_edge_cells) & (c1 >= c0) & (r1 >= r0)
    side = np.maximum(c1 - c0, r1 - r0) + 1
    boxes = (side, c0, r0, tc, tr, window.shape)
    for rows, cols, tri, weights in _covers(short & (slope <= max_slope), *boxes):
        out[rows, cols] = np.sum(weights * tz[tri], axis=1)  # on a shared edge, either side's equal value
    for rows, cols, _, _ in _covers(short & (slope > max_slope), *boxes):
        steep[rows, cols] = True
    return out + ref, steep


def _covers(chosen: np.ndarray, side, c0, r0, tc, tr, shape: tuple[int, int]):
    """:func:`_covered` of the ``chosen`` triangles, in groups by the side of
    their bounding boxes (``side`` cells), each at most :data:`_CANDIDATES`
    candidate centres."""
    for k in np.unique(side[chosen]).astype(int):
        group = np.flatnonzero(chosen & (side == k))
        dr, dc = (a.ravel() for a in np.mgrid[0:k, 0:k])
        for part in np.array_split(group, max(1, len(group) * k * k // _CANDIDATES)):
            yield _covered(part, c0, r0, dc, dr, tc, tr, shape)


def _covered(part: np.ndarray, c0, r0, dc, dr, tc, tr, shape: tuple[int, int]):
    """The cell centres (rows, cols) of a grid of ``shape`` that the
    triangles ``part`` (vertices ``tc``, ``tr``) cover, among those of their
    bounding boxes (first centre ``c0``, ``r0``, offsets ``dc``, ``dr``):
    with the triangle covering each (index into ``tc``) and its barycentric
    weights there (n, 3)."""
    cc = c0[part, None] + dc[None, :]
    rr = r0[part, None] + dr[None, :]
    (xa, xb, xc), (ya, yb, yc) = tc[part].T, tr[part].T
    det = (yb - yc) * (xa - xc) + (xc - xb) * (ya - yc)
    ok = det != 0
    det = np.where(ok, det, 1.0)
    la = ((yb - yc)[:, None] * (cc - xc[:, None]) + (xc - xb)[:, None] * (rr - yc[:, None])) / det[:, None]
    lb = ((yc - ya)[:, None] * (cc - xc[:, None]) + (xa - xc)[:, None] * (rr - yc[:, None])) / det[:, None]
    lc = 1.0 - la - lb
    eps = -1e-9
    hit = ok[:, None] & (la >= eps) & (lb >= eps) & (lc >= eps)
    hit &= (cc >= 0) & (cc < shape[1]) & (rr >= 0) & (rr < shape[0])
    tri = np.broadcast_to(part[:, None], hit.shape)[hit]
    return (rr[hit].astype(np.intp), cc[hit].astype(np.intp), tri,
            np.column_stack([la[hit], lb[hit], lc[hit]]))
