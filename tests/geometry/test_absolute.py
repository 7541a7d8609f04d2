"""absolute_transform_from_gcps: from a projective reconstruction to world coordinates (002 section 2.5)."""

from __future__ import annotations

import numpy as np
import pytest

from stereo.errors import DegenerateError, InputError, NotEnoughMatchesError
from stereo.geometry.absolute import absolute_residuals, absolute_transform_from_gcps
from stereo.geometry.cameras import cameras_from_fundamental
from stereo.geometry.normalize import (
    apply_transform,
    from_homogeneous,
    normalizing_transform,
    to_homogeneous,
)
from stereo.geometry.triangulation import triangulate
from tests.truth import true_fundamental

UTM = (4e5, 7e6, 300.0)
EXTENT = 100.0  # metres, make_scene's default

# Twelve ground control points: 6 seen in both images, 3 only in the first, 3 only in the second.
BOTH, ONLY_FIRST, ONLY_SECOND = range(0, 6), range(6, 9), range(9, 12)



def observations(X, uvs, both=BOTH, only_first=ONLY_FIRST, only_second=ONLY_SECOND):
    """``(world_xyz, image_index, uv)`` of ground control points seen as listed."""
    rows = [(j, k) for j in both for k in (0, 1)] + [(j, 0) for j in only_first] + [(j, 1) for j in only_second]
    j, k = np.array(rows).T
    return X[j], k, np.array([uvs[kk][jj] for jj, kk in rows])


def unit(A):
    A = A / np.linalg.norm(A)
    return A * np.sign(A.flat[np.argmax(np.abs(A))])


def to_world(H, x):
    """World points ``H^-1 x`` of homogeneous reconstructed points ``x`` (N, 4)."""
    return from_homogeneous(np.linalg.solve(H, x.T).T)


def realised(scene):
    """The cameras of 000 Proposition 4.9 and the exact matches triangulated with them."""
    P1, P2 = cameras_from_fundamental(true_fundamental(*scene.P))
    return [P1, P2], triangulate(P1, P2, *scene.uv)


@pytest.mark.parametrize("seed", [0, 1])
def test_exact_utm(scene_factory, seed):
    scene = scene_factory(n=150, seed=seed, offset=UTM)
    cams, x = realised(scene)
    world, index, uv = observations(scene.X, scene.uv)
    H = absolute_transform_from_gcps(cams, world, index, uv)
    err = np.linalg.norm(to_world(H, x) - scene.X, axis=1)
    assert err.max() < 1e-6  # metres (measured ~1e-8)
    assert (err / np.linalg.norm(scene.X, axis=1)).max() < 1e-12
    assert absolute_residuals(cams, H, world, index, uv).max() < 1e-6  # pixels
    # The absolute cameras P_i H are the true cameras, up to scale.
    for P, P_true in zip(cams, scene.P):
        assert np.abs(unit(P @ H) - unit(P_true)).max() < 1e-8


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), UTM])
def test_three_cameras_recover_known_transform(scene_factory, offset):
    """Generalised Sutherland over three cameras: cameras P_i G^-1 need H = G.

    ``G = G0 Tw``, ``Tw`` normalising the world points, so that the
    reconstruction frame is a reasonable one (a generic ``G0`` applied to raw
    UTM coordinates makes all reconstructed points nearly equal).
    """
    scene = scene_factory(n=30, views=3, seed=2, offset=offset)
    rng = np.random.default_rng(2)
    G0 = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    Tw = normalizing_transform(scene.X)
    cams = [P @ np.linalg.inv(Tw) @ np.linalg.inv(G0) for P in scene.P]
    j = np.arange(15)
    index = j % 3  # every point in one image only
    uv = np.array([scene.uv[k][jj] for jj, k in zip(j, index)])
    H = absolute_transform_from_gcps(cams, scene.X[j], index, uv)
    assert np.abs(unit(H @ np.linalg.inv(Tw)) - unit(G0)).max() < 1e-8
    x = to_homogeneous(apply_transform(G0, apply_transform(Tw, scene.X)))
    assert np.abs(to_world(H, x) - scene.X).max() < 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noisy_gcps(scene_factory, seed):
    scene = scene_factory(n=150, seed=seed, noise=0.3, offset=UTM)
    cams, x = realised(scene)
    world, index, uv = observations(scene.X, scene.noisy)
    H = absolute_transform_from_gcps(cams, world, index, uv)
    err = np.linalg.norm(to_world(H, x) - scene.X, axis=1)
    # 0.3 px on 12 points over 100 m: measured max 0.13 to 0.16 m, RMS 0.06 to 0.08 m.
    assert err.max() < 0.3
    assert np.sqrt(np.mean(err**2)) < 0.12
    res = absolute_residuals(cams, H, world, index, uv)
    # 36 coordinates, 15 unknowns: expected RMS 0.3 sqrt(21 / 36) = 0.23 px.
    assert 0.1 < np.sqrt(np.mean(res**2)) < 0.4
    linear = absolute_transform_from_gcps(cams, world, index, uv, refine=False)
    assert np.sum(res**2) <= np.sum(absolute_residuals(cams, linear, world, index, uv) ** 2) + 1e-12


def test_minimal_distinct_points(scene_factory):
    """5 points seen in both images (15 independent equations) suffice noise-free."""
    scene = scene_factory(n=40, seed=3, offset=UTM)
    cams, x = realised(scene)
    H = absolute_transform_from_gcps(cams, *observations(scene.X, scene.uv, range(5), [], []))
    assert np.abs(to_world(H, x) - scene.X).max() < 1e-5


def test_single_observation_in_an_image(scene_factory):
    """5 points in images 0 and 1, 1 point in image 2 only (its own normalisation falls back)."""
    scene = scene_factory(n=40, views=3, seed=8, offset=UTM)
    rows = [(j, k) for j in range(5) for k in (0, 1)] + [(5, 2)]
    j, index = np.array(rows).T
    uv = np.array([scene.uv[k][jj] for jj, k in rows])
    H = absolute_transform_from_gcps(scene.P, scene.X[j], index, uv)  # the true cameras: H = I up to scale
    assert np.abs(to_world(H, to_homogeneous(scene.X)) - scene.X).max() < 1e-6


@pytest.mark.parametrize("noise, relief", [(0.0, 0.0), (0.3, 0.0), (0.3, 0.02)])
def test_coplanar_gcps_are_degenerate(scene_factory, noise, relief):
    scene = scene_factory(n=20, seed=4, noise=noise, offset=UTM, relief=relief)
    cams, _ = realised(scene)
    with pytest.raises(DegenerateError, match="coplanar.*relief"):
        absolute_transform_from_gcps(cams, *observations(scene.X, scene.noisy))


def test_gcps_with_relief_that_fit_no_h_blame_q(scene_factory):
    """Ground control with clear relief under cameras of a wrong Q: the
    message says Q (or GCPs) are wrong, not that the points are coplanar."""
    scene = scene_factory(n=20, seed=4, noise=0.3, offset=UTM)
    cams, _ = realised(scene)
    rng = np.random.default_rng(1)
    wrong = [cams[0], cams[1] + 0.05 * np.linalg.norm(cams[1]) * rng.normal(size=(3, 4))]
    with pytest.raises(DegenerateError) as caught:
        absolute_transform_from_gcps(wrong, *observations(scene.X, scene.noisy))
    message = str(caught.value)
    assert "do not determine H" in message and "although they have relief" in message
    assert "Q is wrong" in message and "coplanar" not in message


@pytest.mark.parametrize("slab, accepted", [(0.1, False), (5.0, True)])
def test_gcps_in_a_thin_slab_over_hilly_terrain(scene_factory, slab, accepted):
    """Ground control within ``slab`` metres of a plane, terrain 30 m high, 0.3 px noise.

    Measured: a 0.1 m slab would give errors of 20 to 180 m off the slab (rejected),
    a 5 m slab 0.4 to 1 m.
    """
    scene = scene_factory(n=150, seed=0, offset=UTM, relief=30.0)
    rng = np.random.default_rng(10)
    gcp = np.asarray(UTM) + rng.uniform([-50.0, -50.0, 0.0], [50.0, 50.0, slab], size=(12, 3))
    gcp_uv = [from_homogeneous(to_homogeneous(gcp) @ P.T) + rng.normal(0.0, 0.3, (12, 2)) for P in scene.P]
    cams, x = realised(scene)
    world, index, uv = observations(gcp, gcp_uv)
    if not accepted:
        with pytest.raises(DegenerateError, match="coplanar"):
            absolute_transform_from_gcps(cams, world, index, uv)
        return
    H = absolute_transform_from_gcps(cams, world, index, uv)
    assert np.linalg.norm(to_world(H, x) - scene.X, axis=1).max() < 2.0


def test_too_few_observations(scene_factory):
    scene = scene_factory(n=20, seed=5)
    cams, _ = realised(scene)
    with pytest.raises(NotEnoughMatchesError, match="at least 8 observations"):
        absolute_transform_from_gcps(cams, *observations(scene.X, scene.uv, range(3), [3], []))
    # 8 observations of only 4 distinct points give 12 equations for 15 unknowns.
    with pytest.raises(NotEnoughMatchesError, match="4 distinct world points .* at most 12"):
        absolute_transform_from_gcps(cams, *observations(scene.X, scene.uv, range(4), [], []))
    # 7 points in one image fix only its camera (11), 1 in the other adds 2.
    with pytest.raises(NotEnoughMatchesError, match="at most 13"):
        absolute_transform_from_gcps(cams, *observations(scene.X, scene.uv, [], range(7), [7]))


def test_one_image_is_degenerate(scene_factory):
    scene = scene_factory(n=20, seed=6)
    cams, _ = realised(scene)
    with pytest.raises(DegenerateError, match="all 10 observations are in image 0"):
        absolute_transform_from_gcps(cams, *observations(scene.X, scene.uv, [], range(10), []))


def test_bad_inputs(scene_factory):
    scene = scene_factory(n=20, seed=7)
    cams, _ = realised(scene)
    world, index, uv = observations(scene.X, scene.uv)
    with pytest.raises(InputError, match="outside 0..1"):
        absolute_transform_from_gcps(cams, world, np.where(index == 1, 2, 0), uv)
    with pytest.raises(InputError, match="outside 0..1"):
        absolute_transform_from_gcps(cams, world, index - 1, uv)
    with pytest.raises(InputError, match="integer"):
        absolute_transform_from_gcps(cams, world, index + 0.5, uv)
    with pytest.raises(InputError, match="shape"):
        absolute_transform_from_gcps(cams, world, index[:-1], uv)
    with pytest.raises(InputError, match="one row per observation"):
        absolute_transform_from_gcps(cams, world, index, uv[:-1])
    bad = world.copy()
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        absolute_transform_from_gcps(cams, bad, index, uv)
    with pytest.raises(InputError, match="NaN"):
        absolute_transform_from_gcps(cams, world, index, np.where(uv > 500, np.inf, uv))
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        absolute_transform_from_gcps(cams, world[:, :2], index, uv)
    with pytest.raises(InputError, match="3x4"):
        absolute_transform_from_gcps([cams[0], cams[1][:, :3]], world, index, uv)
    with pytest.raises(InputError, match="4x4"):
        absolute_residuals(cams, np.eye(3), world, index, uv)
    with pytest.raises(InputError, match="outside"):
        absolute_residuals(cams, np.eye(4), world, index + 5, uv)
