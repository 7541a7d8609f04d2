"""Synthetic cameras and the rig: what the options ask for is what is built."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stereo.errors import ConfigError
from stereo.geometry import project
from stereo.synth.cameras import (
    base_to_height,
    camera_centre,
    design_rig,
    footprint,
    ground_sample_distance,
    look_camera,
    planar_overlap,
    plane_jacobian,
)

ORIGIN = (512_345.0, 4_187_654.0)
Z_REF = 320.0


def rig(**kw):
    args = dict(origin=ORIGIN, z_ref=Z_REF, size=256, views=2, off_nadir_deg=30.0, roll_diff_deg=40.0, scale=1.2,
                gsd=2.0, base_height=0.5, overlap=0.7)
    args.update(kw)
    return design_rig(np.random.default_rng(5), **args)


def plane_homography(P, z):
    return np.column_stack([P[:, 0], P[:, 1], P[:, 2] * z + P[:, 3]])


def test_look_camera_sees_the_target_at_the_image_centre():
    C = np.array([ORIGIN[0] - 800.0, ORIGIN[1] + 300.0, 1500.0])
    T = np.array([ORIGIN[0], ORIGIN[1], Z_REF])
    P = look_camera(C, T, 2000.0, (300, 200), x_ref=[0.0, 1.0, 0.0], roll=1.1, aspect=0.97, skew=0.012,
                    pp_offset=(-7.0, 5.0))
    np.testing.assert_allclose(project(P, T[None])[0], [149.5, 99.5], atol=1e-6)
    np.testing.assert_allclose(camera_centre(P), C, atol=1e-6)
    assert np.linalg.det(P[:, :3]) > 0


def test_plane_measures_against_finite_differences():
    r = rig()
    P = r.cameras["right"]
    X = np.array([[ORIGIN[0] + 30.0, ORIGIN[1] - 40.0, Z_REF + 12.0]])
    J = plane_jacobian(P, X)[0]
    h = 1e-3
    num = np.column_stack([(project(P, X + [h, 0, 0]) - project(P, X - [h, 0, 0]))[0] / (2 * h),
                           (project(P, X + [0, h, 0]) - project(P, X - [0, h, 0]))[0] / (2 * h)])
    np.testing.assert_allclose(J, num, rtol=1e-6)
    s = np.linalg.svd(np.linalg.inv(J), compute_uv=False)
    np.testing.assert_allclose(footprint(P, X)[0], s[0], rtol=1e-9)
    np.testing.assert_allclose(ground_sample_distance(P, X)[0], math.sqrt(s[0] * s[1]), rtol=1e-9)


@pytest.mark.parametrize("off_nadir, base_height", [(20.0, 0.5), (30.0, 0.5), (45.0, 0.8), (30.0, 0.3)])
def test_rig_has_the_asked_angles_base_and_gsd(off_nadir, base_height):
    r = rig(off_nadir_deg=off_nadir, base_height=base_height)
    centre = np.array([[127.5, 127.5]])
    for name, gsd in (("left", 2.0), ("right", 2.4)):
        P = r.cameras[name]
        T = r.targets[name]
        np.testing.assert_allclose(project(P, T[None]), centre, atol=1e-6)
        np.testing.assert_allclose(ground_sample_distance(P, T[None])[0], gsd, rtol=1e-6)
        C = camera_centre(P)
        ray = T - C
        assert math.degrees(math.acos(-ray[2] / np.linalg.norm(ray))) == pytest.approx(off_nadir, abs=1e-6)
        assert C[2] - Z_REF == pytest.approx(r.height, rel=1e-9)
    assert base_to_height(r.cameras["left"], r.cameras["right"], Z_REF) == pytest.approx(base_height, rel=1e-9)
    assert planar_overlap(r.cameras["left"], r.cameras["right"], (256, 256), Z_REF) == pytest.approx(0.7, abs=0.01)
    # The two targets straddle the scene origin.
    mid = 0.5 * (r.targets["left"] + r.targets["right"])
    np.testing.assert_allclose(mid[:2], ORIGIN, atol=1e-6)


@pytest.mark.parametrize("roll_diff", [0.0, 40.0, 90.0])
def test_relative_image_rotation_follows_the_roll_difference(roll_diff):
    r = rig(roll_diff_deg=roll_diff)
    H = plane_homography(r.cameras["right"], Z_REF) @ np.linalg.inv(plane_homography(r.cameras["left"], Z_REF))
    x = H @ [127.5, 127.5, 1.0]
    J = (H[:2, :2] * x[2] - np.outer(x[:2], H[2, :2])) / x[2] ** 2
    U, _, Vt = np.linalg.svd(J)
    R = U @ Vt
    angle = math.degrees(math.atan2(R[1, 0], R[0, 0]))
    # The views look from azimuths some 60 degrees apart, whose foreshortening adds a few degrees.
    assert angle == pytest.approx(roll_diff, abs=10.0)


def test_third_view_mirrors_the_right_one():
    r = rig(views=3)
    L, R3 = r.cameras["left"], r.cameras["third"]
    assert base_to_height(L, R3, Z_REF) == pytest.approx(0.5, rel=1e-9)
    assert np.linalg.norm(camera_centre(R3) - camera_centre(r.cameras["right"])) > 0.3 * r.base
    assert ground_sample_distance(R3, r.targets["third"][None])[0] == pytest.approx(2.0 * math.sqrt(1.2), rel=1e-6)
    assert 0.5 < planar_overlap(L, R3, (256, 256), Z_REF) < 0.85


def test_impossible_rigs_are_refused():
    with pytest.raises(ConfigError, match="off-nadir"):
        rig(off_nadir_deg=10.0, base_height=1.0)
    with pytest.raises(ConfigError, match="overlap"):
        rig(overlap=0.1)
