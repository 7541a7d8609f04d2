"""Two- and three-view projective geometry of the papers (002, 000, 001).

One concept a module; the public functions are re-exported here under the
names the issues and the benchmark use.

``homography``    M_I: 002 eq. (8), and compatible with Q, 002 eq. (11)
``fundamental``   Q: linear (002 eq. (9)), 7-point (000 sec. 3), robust; epipoles
``cameras``       a realisation (P1, P2) of Q (000 Prop. 4.9)
``triangulation`` points from two or more views (000 sec. 4.3, 002 sec. 2.4)
``absolute``      H from ground control (002 sec. 2.5)
``transfer``      epipolar transfer to a third view (000 sec. 3)
``residuals``     epipolar distances and reprojection errors in pixels
"""

from stereo.geometry.absolute import absolute_residuals, absolute_transform
from stereo.geometry.cameras import cameras_from_fundamental
from stereo.geometry.fundamental import epipoles, fundamental_7pt, fundamental_linear, fundamental_robust
from stereo.geometry.homography import homography_compatible, homography_dlt
from stereo.geometry.residuals import epipolar_distance, reprojection_error
from stereo.geometry.transfer import transfer_epipolar
from stereo.geometry.triangulation import ray_distance, triangulate, triangulate_many

__all__ = [
    "absolute_residuals",
    "absolute_transform",
    "cameras_from_fundamental",
    "epipolar_distance",
    "epipoles",
    "fundamental_7pt",
    "fundamental_linear",
    "fundamental_robust",
    "homography_compatible",
    "homography_dlt",
    "ray_distance",
    "reprojection_error",
    "transfer_epipolar",
    "triangulate",
    "triangulate_many",
]
