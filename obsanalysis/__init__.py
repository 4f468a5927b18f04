"""obsanalysis: observability-aware control of range-only tracking robots.

The package root is the public face only: the API's names are loaded on first use
(PEP 562), so importing any module of the package (``obsanalysis.results``, say) loads
neither the API nor what it imports.

Stages: ``models`` -> ``symbolic`` (Lie derivatives, observability, metrics) ->
``codegen`` -> ``runtime`` (filter, plant, closed loop) and ``nmpc`` -> ``results`` ->
``study`` -> ``report``.
"""

import sys as _sys
from types import ModuleType as _ModuleType

from ._aliases import install as _install_aliases
from ._version import SCHEMA_VERSION, __version__

_install_aliases()


class _CallableReport(_ModuleType):
    """The ``obsanalysis.report`` subpackage, callable as :func:`obsanalysis.api.report`.

    The root names both ``report``: once the subpackage is imported the import system
    binds that name to it, so the subpackage itself answers the call (``oa.report(...)``)
    while ``obsanalysis.report.render`` and the like import as ever."""

    def __call__(self, *args, **kwargs):
        from .api import report

        return report(*args, **kwargs)


class _Root(_ModuleType):
    """The package root: makes the ``report`` subpackage callable when it is bound here."""

    def __setattr__(self, name, value):
        if name == "report" and type(value) is _ModuleType:
            value.__class__ = _CallableReport
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Root

__all__ = ["ReportResult", "SimulationResult", "Stats", "StudyResult", "SweepResult",
           "derive", "load_model", "model_argument", "render_report", "report", "run_settings",
           "run_study", "run_sweep", "simulate", "__version__", "SCHEMA_VERSION"]


def __getattr__(name: str):
    if name == "report":  # the subpackage, callable as api.report (_CallableReport)
        import importlib

        return importlib.import_module(".report", __name__)
    if name in __all__:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'obsanalysis' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
