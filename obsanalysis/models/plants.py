"""What the closed loop knows about a catalogue entry beyond its :class:`~obsanalysis.model.Model`.

A :class:`PlantSpec` is plain data with a few lazily imported hooks: run defaults (the
choices the paper leaves open), the short duration of a ``--quick`` run, a correction
of the plant state after each step (the fish re-orthonormalises its rotation matrix), a
per-step supervisor of the input bounds (the fish's depth band) and notes for the study
(parameter provenance). Generic code reads these fields; no module outside
``obsanalysis/models`` compares a model name with a string.

This module imports neither SymPy nor CasADi (the report and the configuration read it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError


@dataclass(frozen=True)
class PlantSpec:
    """A catalogue entry's closed-loop facts.

    Attributes
    ----------
    name : str
        The catalogue name (``load_model(name)``).
    defaults : callable
        ``defaults() -> dict`` of run-configuration values applied before the user's.
    quick_duration : float
        Seconds of a ``--quick`` run.
    post_step : callable or None
        ``post_step(x) -> x`` applied to the plant state after every step.
    supervisor : callable or None
        ``supervisor(config)`` -> an object with ``bounds(t, x_hat, u_prev) -> (lo, hi)``
        tightening the input bounds per step; also validates model-specific settings.
        A plant without one refuses a ``supervisor`` table.
    notes : callable or None
        ``notes() -> dict`` recorded in ``study.json`` (e.g. assumed parameters).
    front_metrics : tuple of str
        Metrics whose trade-off fronts ``report --fronts`` sweeps.
    """

    name: str
    defaults: Callable[[], dict]
    quick_duration: float
    post_step: Callable[[np.ndarray], np.ndarray] | None = None
    supervisor: Callable | None = None
    notes: Callable[[], dict] | None = None
    front_metrics: tuple = ("O1", "O2", "O3")


def _unicycle_defaults() -> dict:
    return {"x0": (-5.0, -5.0, 0.0), "u0": (0.0, 0.0), "state_std": {"psi": 0.01},
            "duration": 120.0}


def _fish_defaults() -> dict:
    from ..glider import FISH_RUN_DEFAULTS  # plain data, kept beside the depth supervisor

    return dict(FISH_RUN_DEFAULTS)


def _fish_post_step(x: np.ndarray) -> np.ndarray:
    from .fish import reorthonormalise_state

    return reorthonormalise_state(x)


def _fish_supervisor(config):
    from ..glider import DepthSupervisor

    return DepthSupervisor.from_config(config)


def _fish_notes() -> dict:
    from . import fish

    return {"assumed_parameters": list(fish.ASSUMED_PARAMETERS),
            "provenance": {k: [v.tag, v.reason] for k, v in
                           fish.PARAMETER_PROVENANCE.items()}}


PLANTS: dict[str, PlantSpec] = {
    "unicycle": PlantSpec("unicycle", _unicycle_defaults, quick_duration=30.0),
    "fish": PlantSpec("fish", _fish_defaults, quick_duration=60.0,
                      post_step=_fish_post_step, supervisor=_fish_supervisor,
                      notes=_fish_notes, front_metrics=("O1", "O2")),  # O3: not in the study
}
"""The catalogue entries that run in a closed loop (``simulate``, ``study``, ``sweep``)."""


def plant(name: str) -> PlantSpec:
    """The :class:`PlantSpec` of a closed-loop model; :class:`ConfigError` otherwise."""
    try:
        return PLANTS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown model {name!r}: choose {' or '.join(PLANTS)}") from None


__all__ = ["PLANTS", "PlantSpec", "plant"]
