"""The ray caster against brute-force marching on known surfaces."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError
from stereo.io.geotiff import GeoGrid
from stereo.synth.cameras import look_camera
from stereo.synth.raycast import RayCaster, camera_rays
from stereo.synth.terrain import Heightfield, bilinear, make_terrain

X0, Y0 = 500_000.0, 4_200_000.0


def brute_first_hit(hf: Heightfield, origin, direction, t_max, dt=0.01):
    """First sample of ``origin + t direction`` (steps ``dt``) at or below the surface."""
    t = np.arange(0.0, t_max, dt)
    pts = origin + t[:, None] * direction
    below = np.nonzero(pts[:, 2] <= hf.sample(pts[:, 0], pts[:, 1]))[0]
    return pts[below[0]] if below.size else None


@pytest.fixture(scope="module")
def mountain():
    grid = GeoGrid(X0, Y0, 0.5, 400, 400, 32633)
    return make_terrain("mountain", np.random.default_rng(3), grid, 200.0, 300.0).heightfield


def test_bilinear_is_exact_on_planes_and_nan_outside():
    a = np.add.outer(np.arange(5.0) * 2.0, np.arange(6.0) * 3.0)  # z = 2 row + 3 col
    col = np.array([0.0, 2.25, 5.0, 5.01, -0.01])
    row = np.array([0.0, 3.5, 4.0, 1.0, 1.0])
    z = bilinear(a, col, row)
    np.testing.assert_allclose(z[:3], 2 * row[:3] + 3 * col[:3], atol=1e-12)
    assert np.isnan(z[3:]).all()


def test_hits_match_brute_force_marching(mountain):
    rng = np.random.default_rng(0)
    caster = RayCaster(mountain)
    x_lo, y_lo, x_hi, y_hi = mountain.node_bounds()
    # Oblique rays from far above, aimed at random ground points (steep slopes, ridges and the
    # cliff), entering the surface's box through its top.
    targets = np.column_stack([rng.uniform(x_lo + 65, x_hi - 65, 60), rng.uniform(y_lo + 65, y_hi - 65, 60),
                               np.full(60, 300.0)])
    tilt = np.deg2rad(rng.uniform(10, 45, 60))
    az = rng.uniform(0, 2 * np.pi, 60)
    d = np.column_stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
    origins = targets - 400.0 * d
    hits = caster.cast(origins, d)
    for o, di, h in zip(origins, d, hits, strict=True):
        ref = brute_first_hit(mountain, o, di, 900.0)
        assert ref is not None and np.all(np.isfinite(h))
        # The brute force stops within one 1 cm step past the crossing.
        assert np.linalg.norm(h - ref) < 0.011
    # Hits lie on the surface.
    np.testing.assert_allclose(hits[:, 2], mountain.sample(hits[:, 0], hits[:, 1]), atol=0.01)


def test_occluded_point_is_not_the_first_hit():
    # A wall 20 m high at x = X0 + 50 hides the ground behind it from a low ray.
    grid = GeoGrid(X0, Y0, 0.5, 200, 40)
    z = np.zeros(grid.shape, dtype=np.float32)
    cols = np.arange(grid.width)
    z[:, (cols >= 100) & (cols < 104)] = 20.0
    hf = Heightfield(z, grid)
    behind = np.array([X0 + 80.0, Y0 - 10.0, 0.0])
    d = np.array([1.0, 0.0, -0.2])
    d /= np.linalg.norm(d)
    hit = RayCaster(hf).cast((behind - 300 * d)[None], d[None])[0]
    # The ray meets the wall's near face (between the nodes at x = 49.75 and 50.25 m)
    # 6 m up, instead of the ground 30 m further.
    assert X0 + 49.75 < hit[0] < X0 + 50.25
    assert abs(hit[2] - 0.2 * (behind[0] - hit[0])) < 1e-6 and hit[2] > 5.0


def test_misses_vertical_rays_and_holes():
    grid = GeoGrid(X0, Y0, 1.0, 50, 50)
    z = np.full(grid.shape, 100.0, dtype=np.float32)
    z[20:30, 20:30] = np.nan  # a hole
    caster = RayCaster(Heightfield(z, grid))
    x_hole, y_hole = (float(v) for v in grid.colrow_to_xy(25.0, 25.0))
    x_in, y_in = (float(v) for v in grid.colrow_to_xy(10.0, 10.0))
    origins = np.array([
        [x_in, y_in, 500.0],  # straight down on the surface
        [x_hole, y_hole, 500.0],  # straight down into the hole
        [X0 - 100.0, Y0 + 100.0, 500.0],  # beside the grid
        [x_in, y_in, 50.0],  # below the surface, looking down
    ])
    d = np.tile([0.0, 0.0, -1.0], (4, 1))
    hits = caster.cast(origins, d)
    np.testing.assert_allclose(hits[0], [x_in, y_in, 100.0], atol=1e-6)
    assert np.isnan(hits[1:]).all()


def test_camera_rays_point_to_the_front_and_through_the_pixels():
    C = np.array([X0, Y0 - 1000.0, 2000.0])
    T = np.array([X0, Y0, 300.0])
    P = look_camera(C, T, 1500.0, (640, 480), x_ref=[1.0, 0.0, 0.0], roll=0.3, aspect=1.03, skew=0.01,
                    pp_offset=(12.0, -9.0))
    uv = np.array([[319.5, 239.5], [0.0, 0.0], [639.0, 479.0]])
    for Ps in (P, -2.5 * P):  # the sign and scale of P must not matter
        centre, d = camera_rays(Ps, uv)
        np.testing.assert_allclose(centre, C, atol=1e-6)
        assert np.all(d[:, 2] < 0)
        X = centre + 1000.0 * d
        x = np.column_stack([X, np.ones(3)]) @ Ps.T
        np.testing.assert_allclose(x[:, :2] / x[:, 2:], uv, atol=1e-6)
    with pytest.raises(DegenerateError):
        camera_rays(np.hstack([np.eye(3)[:, [0, 1, 1]], np.ones((3, 1))]), uv)
