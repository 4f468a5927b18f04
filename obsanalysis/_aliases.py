"""Old import paths of modules that moved in 0.7 (the package's subpackages), kept for
one version: ``import obsanalysis.closed_loop`` gives :mod:`obsanalysis.runtime.closed_loop`
itself (the same module object) with a :class:`DeprecationWarning`."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

MOVED = {
    "lie": "symbolic.lie",
    "observability": "symbolic.observability",
    "taylor": "symbolic.taylor",
    "rowspace": "symbolic.rowspace",
    "points": "symbolic.points",
    "symmetries": "symbolic.symmetries",
    "identifiability": "symbolic.identifiability",
    "metrics": "symbolic.metrics",
    "derivation": "symbolic.derivation",
    "derivation_formats": "symbolic.formats",
    "derivation_latex": "symbolic.latex",
    "glider": "models.glider",
    "modelfile": "models.modelfile",
    "claims": "study.claims",
    "sweep": "study.sweep",
    "executor": "study.executor",
    "pipeline": "study.pipeline",
    "watchdog": "nmpc.watchdog",
    "isolated": "nmpc.isolated",
    "dynamics": "runtime.dynamics",
    "sensors": "runtime.sensors",
    "ekf": "runtime.ekf",
    "scenarios": "runtime.scenarios",
    "fastcall": "runtime.fastcall",
    "closed_loop": "runtime.closed_loop",
    "report.math": "report.equations",
    "report.discussion": "report.sections.discussion",
}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path=None, target=None):
        old = fullname.removeprefix("obsanalysis.")
        if fullname.startswith("obsanalysis.") and old in MOVED:
            return importlib.util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        new = "obsanalysis." + MOVED[spec.name.removeprefix("obsanalysis.")]
        warnings.warn(f"{spec.name} moved to {new}; the old path goes in the next version",
                      DeprecationWarning, stacklevel=3)
        return importlib.import_module(new)

    def exec_module(self, module):
        """The module is the moved one, already executed."""


def install() -> None:
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.append(_Alias())
