"""Checking ground control points without matching (``stereo check-gcps``).

:mod:`stereo.gcpcheck.invariant_opinion` compares six-point invariants of the
GCPs from the images with those from their surveyed coordinates (000
sections 4.4, 5, eq. (34)); :mod:`stereo.gcpcheck.residual_opinion` gives
their reprojection residuals under the absolute transform (002 section 2.5);
:mod:`stereo.gcpcheck.resection_opinion` judges each GCP by the cameras
resected from the others (the camera counterpart of 002 eq. (8));
:mod:`stereo.gcpcheck.check` combines them into per-GCP verdicts.
"""

from stereo.gcpcheck.check import GcpCheck, check_gcps
from stereo.gcpcheck.invariant_opinion import (
    INVARIANT_THRESHOLD,
    InvariantOpinion,
    invariant_opinion,
)
from stereo.gcpcheck.resection_opinion import (
    HEIGHT_THRESHOLD,
    RESECTION_THRESHOLD,
    ResectionOpinion,
    resection_opinion,
)
from stereo.gcpcheck.residual_opinion import (
    RESIDUAL_THRESHOLD,
    ResidualOpinion,
    residual_opinion,
)
from stereo.io.run_geometry import read_run_fundamental

__all__ = [
    "HEIGHT_THRESHOLD",
    "INVARIANT_THRESHOLD",
    "RESECTION_THRESHOLD",
    "RESIDUAL_THRESHOLD",
    "GcpCheck",
    "InvariantOpinion",
    "ResectionOpinion",
    "ResidualOpinion",
    "check_gcps",
    "invariant_opinion",
    "read_run_fundamental",
    "resection_opinion",
    "residual_opinion",
]
