"""The run report: a self-contained HTML page with the run's figures.

:mod:`stereo.report.figures` draws the figures (matplotlib, imported only
when a figure is drawn); :mod:`stereo.report.html` assembles the page.
"""

from stereo.report.html import write_report

__all__ = ["write_report"]
