"""Two- and three-view projective geometry of the papers (002, 000, 001).

One concept a module; the public functions are re-exported here under the
names the issues and the benchmark use.
"""

from stereo.geometry.residuals import epipolar_distance, reprojection_error

__all__ = ["epipolar_distance", "reprojection_error"]
