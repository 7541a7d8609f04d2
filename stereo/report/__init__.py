"""The run report: a self-contained HTML page with the run's figures.

:mod:`stereo.report.figures` draws the figures as inline SVG with
:mod:`stereo.report.svg` over rasters of :mod:`stereo.report.raster` (numpy
and OpenCV; no plotting library); :mod:`stereo.report.html` assembles the
page.
"""

from stereo.report.html import ReportContent, write_report

__all__ = ["ReportContent", "write_report"]
