"""obsanalysis: observability-aware control of range-only tracking robots.

The package root is the public face only: the API's names are loaded on first use
(PEP 562), so importing any module of the package (``obsanalysis.results``, say) loads
neither the API nor what it imports.

Stages: ``models`` -> ``symbolic`` (Lie derivatives, observability, metrics) ->
``codegen`` -> ``runtime`` (filter, plant, closed loop) and ``nmpc`` -> ``results`` ->
``study`` -> ``report``.
"""

from ._aliases import install as _install_aliases
from ._version import SCHEMA_VERSION, __version__

_install_aliases()

__all__ = ["ReportResult", "SimulationResult", "StudyResult", "SweepResult", "derive",
           "load_model", "render_report", "report", "run_study", "run_sweep", "simulate",
           "__version__", "SCHEMA_VERSION"]


def __getattr__(name: str):
    if name in __all__:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'obsanalysis' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
