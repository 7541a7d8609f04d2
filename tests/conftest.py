"""Shared fixtures: synthetic two- and three-view scenes with exact truth."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from stereo.geometry import project

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@dataclass
class Scene:
    """Cameras ``P`` (list of 3x4), world points ``X`` (N, 3) and their exact
    projections ``uv`` (list of (N, 2)), plus ``noisy`` projections."""

    P: list[np.ndarray]
    X: np.ndarray
    uv: list[np.ndarray]
    noisy: list[np.ndarray]


def look_at_camera(rng, centre, target, focal, skew=0.0, aspect=1.0, pp=(0.0, 0.0), roll=0.0):
    """A general finite camera ``K R (I | -C)`` looking from ``centre`` at ``target``."""
    z = target - centre
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
    K = np.array([[focal, skew, pp[0]], [0.0, focal * aspect, pp[1]], [0.0, 0.0, 1.0]])
    return K @ R @ np.hstack([np.eye(3), -centre[:, None]])


def make_scene(n=60, views=2, noise=0.0, seed=0, offset=(0.0, 0.0, 0.0), extent=100.0, relief=30.0):
    """Points in a box ``extent`` wide and ``relief`` deep around ``offset`` (metres),
    seen by general oblique cameras (skew, unequal scales, roll, principal point
    offsets) at about 2.5 ``extent`` distance, images about 1000 px across."""
    rng = np.random.default_rng(seed)
    offset = np.asarray(offset, dtype=float)
    X = offset + rng.uniform([-extent / 2, -extent / 2, 0.0], [extent / 2, extent / 2, relief], size=(n, 3))
    cams = []
    for k in range(views):
        azimuth = 2 * np.pi * k / views + rng.uniform(-0.4, 0.4)
        tilt = np.deg2rad(rng.uniform(25, 45))
        dist = extent * rng.uniform(2.2, 2.8)
        centre = offset + dist * np.array(
            [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)]
        )
        target = offset + rng.uniform(-0.1, 0.1, 3) * extent
        focal = rng.uniform(1800, 2600)
        cams.append(
            look_at_camera(
                rng, centre, target, focal,
                skew=rng.uniform(-30, 30), aspect=rng.uniform(0.85, 1.15),
                pp=rng.uniform(300, 700, 2), roll=rng.uniform(-np.pi, np.pi),
            )
        )
    uv = [project(P, X) for P in cams]
    noisy = [u + rng.normal(0.0, noise, u.shape) if noise > 0 else u.copy() for u in uv]
    return Scene(cams, X, uv, noisy)


@pytest.fixture
def scene_factory():
    return make_scene


@pytest.fixture
def shared_data():
    """``../shared/data`` or a clean skip where it is absent."""
    data = SHARED / "data"
    if not data.is_dir():
        pytest.skip("../shared/data is not present")
    return data


@pytest.fixture(autouse=True)
def _no_unexpected_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield
