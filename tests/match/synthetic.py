"""A synthetic pair with exact truth for the matcher's tests.

A rectified pair (epipolar lines horizontal, disparity a smooth hill field
plus a step) whose second image is then warped by a homography ``H``
(rotation, scale, perspective), so the true ``Q`` is ``H^-T Q0`` and the true
match of every point is known in closed form.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from skimage import data

Q0 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # v' = v


@dataclass
class WarpedPair:
    image1: np.ndarray
    image2: np.ndarray
    H: np.ndarray  # rectified second image -> second image
    disparity: np.ndarray  # on the rectified second image's grid: its pixel x matches u1 = x + d(x)
    Q: np.ndarray
    tie1: np.ndarray
    tie2: np.ndarray

    def true_match_error(self, uv1: np.ndarray, uv2: np.ndarray) -> np.ndarray:
        """Distance (px, in the first image) between ``uv1`` and the true
        match of ``uv2``."""
        x = cv2.perspectiveTransform(uv2[None].astype(np.float64), np.linalg.inv(self.H))[0]
        d = cv2.remap(self.disparity, x[:, 0].astype(np.float32)[None], x[:, 1].astype(np.float32)[None],
                      cv2.INTER_LINEAR)[0]
        return np.hypot(x[:, 0] + d - uv1[:, 0], x[:, 1] - uv1[:, 1])


def texture(size: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = 0.5 * data.grass().astype(np.float32) / 255 + 0.5 * data.gravel().astype(np.float32) / 255
    reps = -(-size // base.shape[0]) + 1
    tiled = np.tile(base, (reps, reps))[:size, :size]
    noise = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 6)
    return np.clip(0.7 * tiled + 0.3 * (0.5 + 0.25 * noise), 0, 1)


def make_pair(size=256, rotation_deg=0.0, scale=1.0, perspective=0.0, seed=0, max_disp=6.0, bits=8,
              gain=1.2, offset=0.05) -> WarpedPair:
    rng = np.random.default_rng(seed)
    tex = texture(size + 64, seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    disp = (max_disp * np.exp(-(((xx - size * 0.45) / (size * 0.25)) ** 2 + ((yy - size * 0.55) / (size * 0.3)) ** 2))
            + 0.5 * max_disp * np.sin(xx / size * 3.0) + 8.0).astype(np.float32)
    image1 = tex[:size, :size]
    rect2 = cv2.remap(tex, xx + disp, yy, cv2.INTER_CUBIC)
    c = size / 2
    a = np.deg2rad(rotation_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    S = np.diag([scale, scale, 1.0])
    P = np.array([[1, 0, 0], [0, 1, 0], [perspective / size, 0.3 * perspective / size, 1]])
    Tc = np.array([[1, 0, -c], [0, 1, -c], [0, 0, 1]])
    out = int(np.ceil(size * scale * 1.5))
    To = np.array([[1, 0, out / 2], [0, 1, out / 2], [0, 0, 1]])
    H = To @ R @ S @ P @ Tc
    image2 = cv2.warpPerspective(rect2, H, (out, out), flags=cv2.INTER_CUBIC, borderValue=0)
    image2 = np.clip(gain * image2 + offset, 0, None)
    image2 += rng.normal(0, 0.005, image2.shape).astype(np.float32)
    mask2 = cv2.warpPerspective(np.ones_like(rect2), H, (out, out), flags=cv2.INTER_NEAREST) > 0
    levels = 2**bits - 1
    img1 = np.round(np.clip(image1, 0, 1) * levels * 0.8 + 1)
    img2 = np.where(mask2, np.round(np.clip(image2 / (gain + offset), 0, 1) * levels * 0.8 + 1), 0)
    # Five rough tie points, as a person clicks them (2-3 px off).
    tie_x = np.array([[0.2, 0.2], [0.8, 0.25], [0.25, 0.8], [0.75, 0.75], [0.5, 0.5]]) * size
    d_tie = disp[tie_x[:, 1].astype(int), tie_x[:, 0].astype(int)]
    tie1 = tie_x + d_tie[:, None] * [1, 0]
    tie2 = cv2.perspectiveTransform(tie_x[None], H)[0] + rng.normal(0, 2.0, (5, 2))
    Q = np.linalg.inv(H).T @ Q0
    return WarpedPair(img1.astype(np.float32), img2.astype(np.float32), H, disp, Q / np.linalg.norm(Q), tie1, tie2)


def skew(e: np.ndarray) -> np.ndarray:
    """The cross-product matrix ``[e]_x`` (3, 3)."""
    return np.array([[0.0, -e[2], e[1]], [e[2], 0.0, -e[0]], [-e[1], e[0], 0.0]])


def translated_pair(size: int, angle: float, seed: int):
    """A second image whose pixels move by ``t(u) (cos angle, sin angle)``, ``t``
    a smooth field of 20 to 60 px: the lines are parallel to that direction and
    ``Q = [e]_x`` with ``e`` at infinity along it. Returns both images, ``Q``,
    the true match of first-image points and the true local map there (functions)."""
    image1 = texture(size, seed)
    e = np.array([np.cos(angle), np.sin(angle), 0.0])
    v, u = np.mgrid[0:size, 0:size].astype(np.float32)

    def parallax(u, v):
        return 40.0 + 20.0 * np.sin(u / 70.0) * np.cos(v / 90.0)

    # image2(y) = image1(x) with y = x + t(x) e: x found by a fixed-point iteration from y.
    xu, xv = u.copy(), v.copy()
    for _ in range(6):
        t = parallax(xu, xv)
        xu, xv = u - t * e[0], v - t * e[1]
    image2 = cv2.remap(image1, xu.astype(np.float32), xv.astype(np.float32), cv2.INTER_CUBIC,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def match(uv):
        return uv + parallax(uv[:, 0], uv[:, 1])[:, None] * e[:2]

    def affine(uv):
        u, v = uv[:, 0], uv[:, 1]
        gradient = np.column_stack([20.0 / 70.0 * np.cos(u / 70.0) * np.cos(v / 90.0),
                                    -20.0 / 90.0 * np.sin(u / 70.0) * np.sin(v / 90.0)])
        return np.eye(2)[None] + e[None, :2, None] * gradient[:, None, :]

    return image1, image2, skew(e), match, affine
