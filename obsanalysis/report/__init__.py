"""The report stage: study directory (JSON + NPZ) in, HTML and PDF out.

``figures`` (data in, Figure out), ``math`` (LaTeX to SVG), ``load`` (study files),
``compare`` (ours vs the paper), ``sections`` (one builder per report section) and
``render`` (jinja2 -> HTML, WeasyPrint -> PDF, the ``obsanalysis report`` command).
"""

from .render import render_report

__all__ = ["render_report"]
