"""First intersection of camera rays with a heightfield (occlusion included).

Owns :class:`RayCaster`. A pixel ``u`` of a finite camera ``P = (M | p4)``
is the ray from the centre ``C = -M^-1 p4`` along ``M^-1 u`` (oriented to the
front of the camera, the sign of ``det M``). Each ray is clipped to the box of
the surface (the outermost cell centres, the elevation range) and marched
from its entry in horizontal steps of half a cell; the first step that ends
below the surface brackets the hit, which bisection and a last secant step
refine to well below a millimetre. (A ray that enters the box through a side
below the surface hits that side: the terrain is a solid block.)

Marching every ray in half-cell steps over hundreds of metres of relief would
cost thousands of steps; a pyramid of conservative maxima lets rays skip
space instead. Level ``l`` of it holds, on a grid ``k_l`` times coarser, the
greatest elevation within a radius that covers any segment of horizontal
length ``STEPS[l]`` around a query point (plus the bilinear supports), so a
segment whose lower end is above the level's bilinear value at its midpoint
cannot touch the surface. A ray climbs a level after ``RUN_UP`` free steps and
descends one when a step is not provably free; at level 0 the step is tested
against the surface itself. Everything is vectorised over the rays of a chunk.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage

from stereo.errors import DegenerateError, InputError
from stereo.geometry.checks import as_matrix, as_points
from stereo.synth.terrain import Heightfield

# Horizontal step (fine cells) and pooling factor of each level; level 0 is the surface.
STEPS = (0.5, 2.0, 8.0, 32.0, 128.0)
POOL = (1, 2, 4, 16, 64)
# A ray climbs a level after as many free steps as fill a step of the level above.
RUN_UP = 4
BISECTIONS = 7
# Rays per chunk: small enough that the working arrays of a chunk stay in cache.
CHUNK = 1 << 15
# Conservative maxima stand in for missing terrain with this much below the lowest ground.
_LOW_MARGIN_M = 1000.0


def _remap(field: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear samples of a float32 ``field`` at ``(col, row)`` by OpenCV, the
    border replicated. OpenCV rounds the weights to 1/32, but the result is
    still a convex combination of the four neighbours, which is all that the
    conservative test needs."""
    n = col.size
    width = min(n, 1024)
    rows = -(-n // width)
    maps = np.zeros((2, rows * width), dtype=np.float32)
    maps[0, :n] = col
    maps[1, :n] = row
    out = cv2.remap(field, maps[0].reshape(rows, width), maps[1].reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[:n].astype(float)


def _bilinear_inside(array: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """:func:`~stereo.synth.terrain.bilinear` for points known to lie on the
    grid (the ray marcher's, clipped to it): the same exact arithmetic without
    the range test, the hot loop of the caster."""
    h, w = array.shape
    c0 = np.clip(col, 0, w - 2).astype(np.intp)
    r0 = np.clip(row, 0, h - 2).astype(np.intp)
    fc = col - c0
    fr = row - r0
    flat = array.ravel()
    i = r0 * w + c0
    a = flat[i]
    b = flat[i + 1]
    c = flat[i + w]
    d = flat[i + w + 1]
    top = a + (b - a) * fc
    return top + (c + (d - c) * fc - top) * fr


def _block_max(a: np.ndarray, ratio: int, low: float) -> np.ndarray:
    """Maxima over ``ratio x ratio`` blocks (the array padded with ``low``)."""
    h, w = a.shape
    hp, wp = -(-h // ratio) * ratio, -(-w // ratio) * ratio
    if (hp, wp) != (h, w):
        padded = np.full((hp, wp), low, dtype=np.float32)
        padded[:h, :w] = a
        a = padded
    return a.reshape(hp // ratio, ratio, wp // ratio, ratio).max(axis=(1, 3))


def _max_levels(z_filled: np.ndarray) -> list[np.ndarray]:
    """The levels of the maximum pyramid (level 1 on).

    Level ``l`` holds block maxima over ``POOL[l]`` fine cells (each block
    made from the previous level's), then the maximum over ``2 m + 1``
    blocks, ``m`` chosen so that a coarse node covers every fine node within
    ``STEPS[l] / 2 + 1 + POOL[l]`` cells of it (half a segment, the fine
    bilinear support, the coarse one)."""
    low = float(z_filled.min())
    blocks, pooled, levels = z_filled, 1, []
    for step, pool in zip(STEPS[1:], POOL[1:], strict=True):
        blocks = _block_max(blocks, pool // pooled, low)
        pooled = pool
        if min(blocks.shape) < 2:
            break
        reach = step / 2 + 1 + pool - (pool - 1) / 2
        m = max(1, math.ceil(reach / pool))
        levels.append(ndimage.maximum_filter(blocks, size=2 * m + 1, mode="nearest"))
    return levels


def camera_rays(P, uv) -> tuple[np.ndarray, np.ndarray]:
    """Centre and unit ray directions of pixels of a finite camera.

    Parameters
    ----------
    P : (3, 4) array
    uv : (N, 2) array

    Returns
    -------
    centre : (3,) array
    directions : (N, 3) array
        Unit vectors towards the scene (the front of the camera).
    """
    P = as_matrix(P, (3, 4), "P")
    uv = as_points(uv, "uv")
    M = P[:, :3]
    det = np.linalg.det(M)
    if abs(det) <= 1e-12 * np.linalg.norm(M) ** 3:
        raise DegenerateError("ray casting needs a finite projective camera; this one has its centre at infinity")
    Minv = np.linalg.inv(M)
    centre = -Minv @ P[:, 3]
    u, v = uv[:, 0], uv[:, 1]
    d = np.column_stack([Minv[i, 0] * u + Minv[i, 1] * v + Minv[i, 2] for i in range(3)])  # Minv (u, v, 1)
    d *= np.sign(det) / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]
    return centre, d


class RayCaster:
    """First hits of rays on a :class:`Heightfield`.

    Parameters
    ----------
    heightfield : Heightfield
        NaN cells are holes: rays pass through them.
    """

    def __init__(self, heightfield: Heightfield):
        self.heightfield = heightfield
        grid = heightfield.grid
        self._z = np.ascontiguousarray(heightfield.z, dtype=np.float32)
        self._cell = grid.resolution
        self._x0, self._y0 = (float(v) for v in grid.colrow_to_xy(0.0, 0.0))
        self.z_min, self.z_max = heightfield.z_range()
        filled = np.where(np.isfinite(self._z), self._z, np.float32(self.z_min - _LOW_MARGIN_M))
        fields = _max_levels(filled)
        self._steps = np.array(STEPS[: len(fields) + 1])
        # The levels stacked in one image (level l from row _row_offset[l]); queries are
        # clamped to their level's nodes, so the bilinear weights never reach a neighbour.
        pools = np.array(POOL[: len(fields) + 1], dtype=float)
        self._inv_pool = 1.0 / pools
        self._shift = (pools - 1) / 2
        heights = [0] + [f.shape[0] for f in fields]
        self._row_offset = np.cumsum([0] + heights[:-1]).astype(float)
        self._last_row = np.array([0.0] + [f.shape[0] - 1.0 for f in fields])
        self._last_col = np.array([0.0] + [f.shape[1] - 1.0 for f in fields])
        self._atlas = np.full((max(sum(heights), 1), max([f.shape[1] for f in fields] + [1])), self.z_max,
                              dtype=np.float32)
        for lev, f in enumerate(fields, start=1):
            r = int(self._row_offset[lev])
            self._atlas[r: r + f.shape[0], : f.shape[1]] = f

    def cast_pixels(self, P, uv, chunk: int = CHUNK) -> np.ndarray:
        """World points ``(N, 3)`` first hit by the rays of pixels ``uv`` of
        camera ``P``; NaN rows for rays that see no terrain."""
        centre, d = camera_rays(P, uv)
        return self.cast(np.broadcast_to(centre, d.shape), d, chunk)

    def cast(self, origins, directions, chunk: int = CHUNK) -> np.ndarray:
        """World points ``(N, 3)`` first hit by rays ``origins + t directions``,
        ``t >= 0`` (directions of any length); NaN rows for misses."""
        origins = np.asarray(origins, dtype=float)
        directions = np.asarray(directions, dtype=float)
        if origins.shape != directions.shape or origins.ndim != 2 or origins.shape[1] != 3:
            raise InputError(f"cast: expected origins and directions of shape (N, 3), got {origins.shape} and "
                             f"{directions.shape}")
        hits = np.full(origins.shape, np.nan)
        for start in range(0, len(origins), chunk):
            sl = slice(start, start + chunk)
            hits[sl] = self._cast_chunk(origins[sl], directions[sl])
        return hits

    # ------------------------------------------------------------------ internals

    def _clip(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Entry and exit ``t`` of the rays in the box of the surface (slab method)."""
        x_lo, y_lo, x_hi, y_hi = self.heightfield.node_bounds()
        eps = 1e-6 * max(1.0, abs(self.z_max))
        lo = np.array([x_lo, y_lo, self.z_min - eps])
        hi = np.array([x_hi, y_hi, self.z_max + eps])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            a = (lo - o) * inv
            b = (hi - o) * inv
        near = np.where(np.isnan(a), -np.inf, np.minimum(a, b))
        far = np.where(np.isnan(b), np.inf, np.maximum(a, b))
        # A ray parallel to a slab and outside it never enters.
        outside = (d == 0) & ((o < lo) | (o > hi))
        t0 = np.maximum(near.max(axis=1), 0.0)
        t1 = far.min(axis=1)
        t1[outside.any(axis=1)] = -np.inf
        return t0, t1

    def _surface_gap(self, oc, orow, oz, dc, dr, dz, t) -> np.ndarray:
        """Ray height above the surface at ``t`` (NaN over a hole)."""
        return oz + t * dz - _bilinear_inside(self._z, oc + t * dc, orow + t * dr)

    def _cast_chunk(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        t0, t1 = self._clip(o, d)
        hits = np.full(o.shape, np.nan)
        todo = np.nonzero((t1 > t0) & (d[:, 2] < 0))[0]
        if todo.size == 0:
            return hits
        # Rays in fine-cell coordinates (col, row) and metres of z, starting at their entry.
        start = o[todo] + t0[todo, None] * d[todo]
        oc = (start[:, 0] - self._x0) / self._cell
        orow = (self._y0 - start[:, 1]) / self._cell
        oz = start[:, 2]
        dc = d[todo, 0] / self._cell
        dr = -d[todo, 1] / self._cell
        dz = d[todo, 2]
        length = t1[todo] - t0[todo]
        ta, tb = self._march(oc, orow, oz, dc, dr, dz, length)
        hit = np.isfinite(tb)
        args = (oc[hit], orow[hit], oz[hit], dc[hit], dr[hit], dz[hit])
        t = self._refine(args, ta[hit], tb[hit])
        hits[todo[hit]] = start[hit] + t[:, None] * d[todo[hit]]
        return hits

    def _march(self, oc, orow, oz, dc, dr, dz, length) -> tuple[np.ndarray, np.ndarray]:
        """Brackets ``(ta, tb)`` of the first surface crossing (NaN: none).

        The state of the rays still marching is kept compacted; each pass
        tests the rays at level 0 against the surface and all others, in one
        OpenCV call, against the atlas of the maximum pyramid."""
        n = len(oc)
        top = len(self._steps) - 1
        ta = np.full(n, np.nan)
        tb = np.full(n, np.nan)
        state = [np.arange(n), oc, orow, oz, dc, dr, dz, 1.0 / np.maximum(np.hypot(dc, dr), 1e-12), length]
        t = np.zeros(n)
        level = np.full(n, top, dtype=np.intp)
        run = np.zeros(n, dtype=np.intp)
        while state[0].size:
            idx, c0, r0, z0, cd, rd, zd, inv_speed, span = state
            dt = np.minimum(self._steps[level] * inv_speed, span - t)
            end = t + dt
            free = np.empty(idx.size, dtype=bool)
            fine = np.nonzero(level == 0)[0]
            coarse = np.nonzero(level > 0)[0]
            if fine.size:
                e = end[fine]
                gap = self._surface_gap(c0[fine], r0[fine], z0[fine], cd[fine], rd[fine], zd[fine], e)
                free[fine] = ~(gap <= 0)  # off the surface (NaN) is free
            if coarse.size:
                lev = level[coarse]
                mid = t[coarse] + 0.5 * dt[coarse]
                col = np.clip((c0[coarse] + mid * cd[coarse] - self._shift[lev]) * self._inv_pool[lev],
                              0.0, self._last_col[lev])
                row = np.clip((r0[coarse] + mid * rd[coarse] - self._shift[lev]) * self._inv_pool[lev],
                              0.0, self._last_row[lev])
                bound = _remap(self._atlas, col, row + self._row_offset[lev])
                free[coarse] = z0[coarse] + end[coarse] * zd[coarse] > bound
            crossed = ~free & (level == 0)
            ta[idx[crossed]] = t[crossed]
            tb[idx[crossed]] = end[crossed]
            t = np.where(free, end, t)
            run = np.where(free, run + 1, 0)
            climb = free & (run >= RUN_UP) & (level < top)
            level = np.where(free, level, level - 1) + climb
            run[climb] = 0
            keep = ~crossed & ~(free & (end >= span))
            if not keep.all():
                state = [a[keep] for a in state]
                t, level, run = t[keep], level[keep], run[keep]
        return ta, tb

    def _refine(self, args, ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
        """The crossing inside ``[ta, tb]`` (gap > 0 at ``ta``, <= 0 at ``tb``):
        bisection, then one secant step."""
        for _ in range(BISECTIONS):
            mid = 0.5 * (ta + tb)
            below = self._surface_gap(*args, mid) <= 0
            ta = np.where(below, ta, mid)
            tb = np.where(below, mid, tb)
        ga = self._surface_gap(*args, ta)
        gb = self._surface_gap(*args, tb)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ta + (tb - ta) * ga / (ga - gb)
        good = np.isfinite(t) & (t >= ta) & (t <= tb)
        return np.where(good, t, tb)
