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
``trifocal*``     the trifocal tensor from points and lines, its cameras,
                  transfers and reconstruction (001)
``lines``         image lines and the appendix's reduction of many points
``invariants``    six-point and four-line invariants, eq. (34) (000 secs. 5, 6)
``lines3d``       lines in space from two views, transversals (000 sec. 6)
``locus``         the locus of a match from seven points (000 sec. 3)
``lines_fundamental``  Q from 13 lines in three views (000 sec. 8)
``six_points``    six points in three views (000 sec. 7)
``projection``    points through a camera (002 eq. (2)) and a homography (002 eq. (1))

Estimators are named ``<target>_from_<source>``, with a suffix for the
method where one source has several (``fundamental_from_matches`` is the
linear 8-point fit, ``fundamental_from_matches_7pt`` and
``fundamental_from_matches_robust`` the others).

Deprecated names, kept as aliases for one release: ``homography_dlt``
(:func:`homography_from_matches`), ``homography_compatible``
(:func:`homography_from_matches_compatible`), ``fundamental_linear``
(:func:`fundamental_from_matches`), ``fundamental_7pt``
(:func:`fundamental_from_matches_7pt`), ``fundamental_robust``
(:func:`fundamental_from_matches_robust`), ``absolute_transform``
(:func:`absolute_transform_from_gcps`).
"""

from stereo.geometry.absolute import absolute_residuals, absolute_transform_from_gcps
from stereo.geometry.cameras import cameras_from_fundamental, fundamental_from_cameras
from stereo.geometry.fundamental import (
    epipoles,
    fundamental_from_matches,
    fundamental_from_matches_7pt,
    fundamental_from_matches_robust,
)
from stereo.geometry.homography import homography_from_matches, homography_from_matches_compatible
from stereo.geometry.invariants import (
    four_line_invariant,
    invariant_distance,
    points_from_two_views,
    six_point_invariant,
    six_point_invariants,
)
from stereo.geometry.lines import line_from_points
from stereo.geometry.lines3d import lines_from_two_views
from stereo.geometry.lines_fundamental import fundamental_from_lines
from stereo.geometry.locus import match_locus
from stereo.geometry.projection import apply_homography, project
from stereo.geometry.residuals import epipolar_distance, onto_epipolar_lines, reprojection_error
from stereo.geometry.transfer import transfer_epipolar
from stereo.geometry.six_points import six_points_three_views
from stereo.geometry.triangulation import ray_distance, triangulate, triangulate_many
from stereo.geometry.trifocal import (
    transfer_line,
    transfer_point,
    trifocal_epipoles,
    trifocal_estimate_from_matches,
    trifocal_from_cameras,
    trifocal_from_matches,
)
from stereo.geometry.trifocal_cameras import cameras_from_trifocal, fundamental_from_trifocal, refine_cameras
from stereo.geometry.trifocal_reconstruction import reconstruct_lines, reconstruct_points

# The names of the previous release (deprecated; see the module docstring).
homography_dlt = homography_from_matches
homography_compatible = homography_from_matches_compatible
fundamental_linear = fundamental_from_matches
fundamental_7pt = fundamental_from_matches_7pt
fundamental_robust = fundamental_from_matches_robust
absolute_transform = absolute_transform_from_gcps

__all__ = [
    "absolute_residuals",
    "absolute_transform_from_gcps",
    "apply_homography",
    "cameras_from_fundamental",
    "cameras_from_trifocal",
    "epipolar_distance",
    "epipoles",
    "four_line_invariant",
    "fundamental_from_cameras",
    "fundamental_from_lines",
    "fundamental_from_matches",
    "fundamental_from_matches_7pt",
    "fundamental_from_matches_robust",
    "fundamental_from_trifocal",
    "homography_from_matches",
    "homography_from_matches_compatible",
    "invariant_distance",
    "line_from_points",
    "lines_from_two_views",
    "match_locus",
    "onto_epipolar_lines",
    "points_from_two_views",
    "project",
    "ray_distance",
    "reconstruct_lines",
    "reconstruct_points",
    "refine_cameras",
    "reprojection_error",
    "six_point_invariant",
    "six_point_invariants",
    "six_points_three_views",
    "transfer_epipolar",
    "transfer_line",
    "transfer_point",
    "triangulate",
    "triangulate_many",
    "trifocal_epipoles",
    "trifocal_estimate_from_matches",
    "trifocal_from_cameras",
    "trifocal_from_matches",
    # deprecated aliases
    "absolute_transform",
    "fundamental_7pt",
    "fundamental_linear",
    "fundamental_robust",
    "homography_compatible",
    "homography_dlt",
]
