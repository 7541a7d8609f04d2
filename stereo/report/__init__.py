"""The run report: a self-contained HTML page with the run's figures.

:mod:`stereo.report.figures` draws the figures (matplotlib, imported only
when a figure is drawn); :mod:`stereo.report.html` assembles the page.
"""

from stereo.report.html import ReportContent, write_report

__all__ = ["ReportContent", "write_report"]
