"""Ground control points and tie points of a synthetic pair, as a person
would measure them.

Owns :func:`seen_by_all` (ground points that every view truly sees,
preferably on well-defined, smooth ground), :func:`spread` (farthest-point sampling, so that the
points cover the overlap), :func:`ground_control` (about twelve GCPs with
0.3 px image noise, one observation per view) and :func:`tie_points` (a few
rough clicks, 2-4 px off).
"""

from __future__ import annotations

import numpy as np

from stereo.errors import DegenerateError
from stereo.io.pairfolder import GroundControl
from stereo.geometry.projection import project
from stereo.synth.raycast import RayCaster
from stereo.synth.terrain import Heightfield
from stereo.synth.visibility import pixel_lattice, visible

# A control point's ground is preferably planar over +-PROBE_PX pixels of
# ground (its second difference there within MAX_BEND of the probe distance:
# no building edge, cliff or ridge under it) and less steep than MAX_SLOPE.
PROBE_PX = 2.0
MAX_BEND = 0.08
MAX_SLOPE = 1.0


def smooth_ground(heightfield: Heightfield, X: np.ndarray, probe: float) -> np.ndarray:
    """``(N,)`` bool: the ground around each point is nearly a plane over
    ``+-probe`` metres, of slope below ``MAX_SLOPE``."""
    x, y, z = X[:, 0], X[:, 1], heightfield.sample(X[:, 0], X[:, 1])
    ok = np.isfinite(z)
    for dx, dy in ((probe, 0.0), (0.0, probe)):
        a = heightfield.sample(x + dx, y + dy)
        b = heightfield.sample(x - dx, y - dy)
        with np.errstate(invalid="ignore"):
            ok &= (np.abs(a + b - 2 * z) <= MAX_BEND * probe) & (np.abs(a - b) <= 2 * probe * MAX_SLOPE)
    return ok


def seen_by_all(caster: RayCaster, cameras: dict, size: tuple[int, int], views, step: int, tolerance: float,
                margin: float, gsd: float, needed: int) -> tuple[np.ndarray, np.ndarray]:
    """Left pixels on a lattice of ``step`` and their ground points that all
    ``views`` see (at least ``margin`` px inside each image), on smooth
    ground (see :func:`smooth_ground`, probing ``PROBE_PX * gsd`` metres)
    when at least ``needed`` of them are.

    Returns ``uv_left (N, 2)``, ``X (N, 3)``.
    """
    uv = pixel_lattice(size, step)
    X = caster.cast_pixels(cameras["left"], uv)
    keep = np.all(np.isfinite(X), axis=1)
    uv, X = uv[keep], X[keep]
    keep = np.ones(len(X), dtype=bool)
    for name in views:
        keep &= visible(caster, cameras[name], size, X, tolerance, margin)
    uv, X = uv[keep], X[keep]
    smooth = smooth_ground(caster.heightfield, X, PROBE_PX * gsd)
    return (uv[smooth], X[smooth]) if smooth.sum() >= needed else (uv, X)


def spread(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``count`` of ``points`` ``(N, 2)`` chosen by farthest-point
    sampling from a random start."""
    if len(points) < count:
        raise DegenerateError(f"control points: only {len(points)} candidate points are seen by every view, "
                              f"{count} are needed; increase the overlap or the image size")
    chosen = [int(rng.integers(len(points)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


def ground_control(X: np.ndarray, cameras: dict, views, noise_px: float, rng: np.random.Generator) -> GroundControl:
    """One observation per point and view: the projection plus Gaussian
    noise of ``noise_px`` per coordinate. Ids are ``G01``, ``G02``, ..."""
    ids = np.array([f"G{k + 1:02d}" for k in range(len(X))])
    rows = [(ids, X, np.full(len(X), name), project(cameras[name], X) + rng.normal(0.0, noise_px, (len(X), 2)))
            for name in views]
    return GroundControl(
        ids=np.concatenate([r[0] for r in rows]),
        world_xyz=np.concatenate([r[1] for r in rows]),
        image=np.concatenate([r[2] for r in rows]),
        uv=np.concatenate([r[3] for r in rows]),
    )


def tie_points(uv_left: np.ndarray, X: np.ndarray, P_other, error_px: tuple[float, float],
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Rough tie points: the left click is the (integer) pixel, the other
    lands ``error_px[0]``-``error_px[1]`` px from the true match in a random
    direction."""
    n = len(uv_left)
    length = rng.uniform(*error_px, n)
    angle = rng.uniform(0.0, 2 * np.pi, n)
    other = project(P_other, X) + length[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    return uv_left.copy(), other
