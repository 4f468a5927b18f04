"""The report stage: study directory (JSON + NPZ) in, HTML and PDF out.

``figures`` (data in, Figure out), ``equations`` (LaTeX to SVG), ``load`` (study files),
``compare`` (ours vs the paper), ``sections`` (one builder per report section),
``cache`` (rendered figures, equations and derivations kept in ``<study>/report-cache``)
and ``render`` (jinja2 -> HTML, WeasyPrint -> PDF, the ``obsanalysis report`` command,
with ``--fronts`` the alpha sweeps under ``<study>/sweeps/``).
"""

from .render import render_report

__all__ = ["render_report"]
