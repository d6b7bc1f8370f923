"""The session report: one self-contained ``report.html`` of a result directory (opens offline).

:func:`gather_report` reads the result files into a plain dict (no rendering); :func:`render_html`
turns that dict into the HTML text (plotly, its JavaScript embedded once); :func:`build_report` does
both and writes the file.
"""

from .gather import gather_report
from .html import build_report, render_html

__all__ = ["gather_report", "render_html", "build_report"]
