"""The report stage: study directory (JSON + NPZ) in, HTML and PDF out.

``figures`` (data in, Figure out), ``equations`` (LaTeX to SVG), ``load`` (study files),
``compare`` (ours vs the paper), ``format`` (how numbers are read and printed),
``context`` (what the sections share: figure numbering and drawing, caches, common
words), ``sections/`` (one module per group of sections, beside their partial
templates), ``cache`` (rendered figures, equations and derivations kept in
``<study>/report-cache``), ``export`` (tables and figures as files) and ``render``
(jinja2 -> HTML, WeasyPrint -> PDF, with sweeps the fronts and divergence maps).
"""

__all__ = ["render_report"]


def __getattr__(name):
    # render_report on first use: importing obsanalysis.report.format (the command line's
    # number printing) must not load jinja2, WeasyPrint or matplotlib
    if name == "render_report":
        from .render import render_report

        return render_report
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
