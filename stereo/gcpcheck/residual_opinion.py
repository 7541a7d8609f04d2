"""The residual opinion on ground control points: reprojection residuals of the absolute transform (002 section 2.5).

Owns the second opinion of ``stereo check-gcps``: ``H`` fitted by
:func:`~stereo.geometry.absolute.absolute_transform_from_gcps` to every GCP
observation (both images, GCPs seen in one image included) with the
projective cameras of :func:`~stereo.geometry.cameras.cameras_from_fundamental`,
and each GCP's largest reprojection residual in pixels, judged against the
median of all GCPs. It is the least-squares view the pipeline itself takes:
a blunder pulls ``H`` (and, with ``Q`` from the GCPs, ``Q``) towards itself,
so part of its error shows up in the residuals of the other GCPs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stereo.geometry.absolute import absolute_residuals, absolute_transform_from_gcps
from stereo.geometry.cameras import cameras_from_fundamental

# A GCP is flagged when its residual exceeds this many times the median
# residual of all GCPs ...
RESIDUAL_THRESHOLD = 4.0
# ... and this many pixels: sub-pixel residuals are not blunders.
RESIDUAL_FLOOR_PX = 1.0


@dataclass(frozen=True, eq=False)
class ResidualOpinion:
    """Per-GCP residual figures, in the order of the points given.

    Attributes
    ----------
    residual_px : (K,) array
        Largest reprojection residual of the GCP's observations, pixels.
    score : (K,) array
        ``residual_px`` over the median of ``residual_px``.
    flagged : (K,) bool array
        ``score > threshold`` and ``residual_px > RESIDUAL_FLOOR_PX``.
    H : (4, 4) array
        The absolute transform of the projective cameras of ``Q``.
    """

    residual_px: np.ndarray
    score: np.ndarray
    flagged: np.ndarray
    H: np.ndarray


def residual_opinion(Q, world_xyz, image_index, uv, point_index, n_points: int,
                     threshold: float = RESIDUAL_THRESHOLD, fit=None) -> ResidualOpinion:
    """Residual of each GCP under ``H`` fitted to all observations (002 section 2.5), or to those of ``fit``.

    Parameters
    ----------
    Q : (3, 3) array
        ``u_right^T Q u_left = 0``; realised by ``(P_left, P_right)`` of 000
        Proposition 4.9.
    world_xyz : (M, 3) array
        World point of each observation.
    image_index : (M,) int array
        0 for the left image, 1 for the right.
    uv : (M, 2) array
    point_index : (M,) int array
        The GCP (0..n_points-1) of each observation.
    n_points : int
    threshold : float
        Flag above this many times the median residual.
    fit : (M,) bool array, optional
        The observations that fit ``H`` (by default all); every observation
        gets its residual.

    Returns
    -------
    ResidualOpinion

    Raises
    ------
    NotEnoughMatchesError, DegenerateError
        The observations do not determine ``H`` (see ``absolute_transform_from_gcps``).
    """
    cameras = cameras_from_fundamental(Q)
    world_xyz, image_index, uv = np.asarray(world_xyz), np.asarray(image_index), np.asarray(uv)
    fit = np.ones(len(uv), dtype=bool) if fit is None else np.asarray(fit, dtype=bool)
    H = absolute_transform_from_gcps(cameras, world_xyz[fit], image_index[fit], uv[fit])
    err = absolute_residuals(cameras, H, world_xyz, image_index, uv)
    residual = np.zeros(n_points)
    np.maximum.at(residual, point_index, err)
    median = float(np.median(residual))
    score = residual / median if median > 0 else np.where(residual > 0, np.inf, 1.0)
    flagged = (score > threshold) & (residual > RESIDUAL_FLOOR_PX)
    return ResidualOpinion(residual_px=residual, score=score, flagged=flagged, H=H)
