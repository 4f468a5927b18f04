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

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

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
        ``notes(config) -> dict`` recorded in ``study.json`` (e.g. the assumed
        parameters with the values a run used; ``config`` is a run's ``to_dict()``).
    front_metrics : tuple of str
        Metrics whose trade-off fronts ``report --fronts`` sweeps.
    target_velocity : tuple of str
        Parameters the closed loop sets from the target's path at every stage.
    measurement : dict
        Model options of the model the filter measures with: the range itself,
        ``range_output = "range"`` (the catalogue's, and a file's as written, also when
        its ``range_form`` is ``"half_squared"``).
    source : str
        SHA-256 of a model file (part of every run's cache key), or "".
    slow_build : bool
        Its NMPC libraries take minutes to compile (said before a first run).
    filter : {"position", "full"}
        The EKF that ``[ekf] filter = "auto"`` means for this plant (obsanalysis.runtime.ekf).
    unmeasured : tuple of str
        States that no output measures directly (the "position" filter cannot run).
    output_std : dict
        ``{output index: std}`` of the outputs that are neither the range nor a state
        (fused by the "full" filter with this Gaussian noise).
    input_labels : tuple of str
        Axis labels of the inputs, with units (the report's input figures); empty: the
        input names with the model's units.
    departures : callable or None
        ``departures(config, paper_setup) -> [{"what", "paper", "ours"}]``: how its runs
        (``config``, a run's flattened settings) depart from the paper's setting
        (``setup_from_paper``), recorded in ``study.json`` and listed beside its tables;
        None: its runs follow the paper's setting.
    not_given : tuple of str
        The paper's open items (``setup_from_paper.not_given``) that concern this plant
        alone: the report shows them with the values of this plant's runs.
    paper_setting : dict
        Settings (by bare name) of the paper's own setting where this plant's defaults
        depart from it (the fish: the paper's 0.2 s step and 1 s horizon): the study runs
        one cell in that setting beside ours, as the evidence for the departure.
    metric_form : {"paper", "information"}
        What ``[nmpc] metric_form = "auto"`` means: the catalogue keeps the paper's O_p
        (its tables do not move), a model file's planner sees every fused output (a file
        with ``range_form = "half_squared"``: the paper's).
    normalise : {"none", "first_plan", "each_plan"}
        What ``[nmpc] normalise = "auto"`` means: the paper's raw cost for the catalogue
        (and a half-squared file), each step's scales for a model file (alpha means the
        same on any model).
    """

    name: str
    defaults: Callable[[], dict]
    quick_duration: float
    post_step: Callable[[np.ndarray], np.ndarray] | None = None
    supervisor: Callable | None = None
    notes: Callable[[dict], dict] | None = None
    front_metrics: tuple = ("O1", "O2", "O3")
    target_velocity: tuple = ("v_xta", "v_yta")
    measurement: dict = field(default_factory=lambda: {"range_output": "range"})
    source: str = ""
    slow_build: bool = False
    filter: str = "full"
    unmeasured: tuple = ()
    output_std: dict = field(default_factory=dict)
    input_labels: tuple = ()
    departures: Callable[[dict, dict], list] | None = None
    not_given: tuple = ()
    paper_setting: dict = field(default_factory=dict)
    metric_form: str = "information"
    normalise: str = "each_plan"


def _unicycle_defaults() -> dict:
    return {"x0": (-5.0, -5.0, 0.0), "u0": (0.0, 0.0), "state_std": {"psi": 0.01},
            "duration": 120.0}


def _fish_defaults() -> dict:
    from .glider import FISH_RUN_DEFAULTS  # plain data, kept beside the depth supervisor

    return dict(FISH_RUN_DEFAULTS)


def _fish_post_step(x: np.ndarray) -> np.ndarray:
    from .fish import reorthonormalise_state

    return reorthonormalise_state(x)


def _fish_supervisor(config):
    from .glider import DepthSupervisor

    return DepthSupervisor.from_config(config)


_LIMIT_UNITS = {"input_limits": ("kg", "m", "rad"), "input_rate_limits": ("kg/s", "m/s", "rad/s")}


def _fish_parameter_table(config: dict) -> list[dict]:
    """Every fish parameter and input (rate) limit a run used: name, value, unit, provenance.

    Values are the model's defaults overridden by the run's ``model_options.parameters``;
    the input limits are the run's ``u_min``/``u_max`` (the tail bound of the closed loop
    is tighter than the model's mechanical limit; both are listed).
    """
    from . import fish as fish_mod

    params = {**fish_mod.DEFAULT_PARAMETERS,
              **((config.get("model_options") or {}).get("parameters") or {})}
    units = fish_mod._units()
    rows = []
    for name, prov in fish_mod.PARAMETER_PROVENANCE.items():
        row = {"name": name, "tag": prov.tag, "reason": prov.reason}
        if name in params:
            row.update(value=float(params[name]), unit=units.get(name, ""))
        else:  # input_limits.u1 ... input_rate_limits.u3
            kind, inp = name.split(".")
            i = int(inp[1:]) - 1
            table = (fish_mod.DEFAULT_INPUT_LIMITS if kind == "input_limits"
                     else fish_mod.DEFAULT_INPUT_RATE_LIMITS)
            row.update(value=list(table[inp]), unit=_LIMIT_UNITS[kind][i])
            if kind == "input_limits" and config.get("u_min") and config.get("u_max"):
                used = [float(config["u_min"][i]), float(config["u_max"][i])]
                if used != row["value"]:
                    row["closed_loop_value"] = used
        rows.append(row)
    return rows


def _fish_notes(config: dict) -> dict:
    from . import fish

    return {"title": "Fish parameters are assumptions",
            "note": "The gliding robotic fish's physical parameters (masses, added masses, "
                    "hydrodynamic coefficients) are not in the paper and Zhang & Tan's own "
                    "tables could not be read; the values below are a self-consistent, "
                    "physically reasoned set. The fish tables (VII, VIII) are therefore a "
                    "qualitative comparison only.",
            "assumed_parameters": list(fish.ASSUMED_PARAMETERS),
            "provenance": {k: [v.tag, v.reason] for k, v in
                           fish.PARAMETER_PROVENANCE.items()},
            "parameters": _fish_parameter_table(config)}


def _fish_departures(config: dict, setup: dict) -> list[dict]:
    from .glider import departures

    params = {p["name"]: p.get("value") for p in _fish_parameter_table(config)}
    return departures(config, setup, params)


PLANTS: dict[str, PlantSpec] = {
    # the paper's position filter: its Tables are judged with it (the full filter against
    # it on Tables I-VI: benchmarks/bench_filters.py, README "The filter")
    "unicycle": PlantSpec("unicycle", _unicycle_defaults, quick_duration=30.0,
                          filter="position", metric_form="paper", normalise="none",
                          input_labels=("u₁ speed (m/s)", "u₂ turn rate (rad/s)")),
    # the fish's rotation matrix is re-orthonormalised after each step, which an EKF on
    # its 18 states would not see: its filter stays on the position
    "fish": PlantSpec("fish", _fish_defaults, quick_duration=60.0,
                      post_step=_fish_post_step, supervisor=_fish_supervisor,
                      notes=_fish_notes, slow_build=True, filter="position",
                      metric_form="paper", normalise="none",
                      front_metrics=("O1", "O2"),  # O3: not in the study
                      input_labels=("u₁ = m₀ (kg)", "u₂ = r_p1 (m)", "u₃ = δ (rad)"),
                      departures=_fish_departures,
                      not_given=("target trajectory in fish runs",),
                      paper_setting={"dt": 0.2, "horizon": 1.0}),
}
"""The catalogue entries that run in a closed loop (``simulate``, ``study``, ``sweep``)."""


def plant(name: str) -> PlantSpec:
    """The :class:`PlantSpec` of a closed-loop model: a catalogue entry, or a model file
    (``*.toml``) with the closed-loop keys; :class:`ConfigError` otherwise."""
    if isinstance(name, str) and name in PLANTS:
        return PLANTS[name]
    if isinstance(name, str) and name.endswith(".toml"):
        p = Path(name)
        try:
            st = p.stat()
        except OSError:
            st = None
        return _file_plant(str(p.resolve()), st and st.st_mtime_ns, st and st.st_size)
    raise ConfigError(f"unknown model {name!r}: choose {' or '.join(PLANTS)} or a .toml "
                      "model file")


_IN_DOMAIN: dict = {}
"""``(id(model), x0, u0) -> model`` for the points :func:`check_domain` passed (the model
kept, so that its id is not reused): the runs of a batch share their model and start."""


def check_domain(model, x0, u0) -> None:
    """Refuse an initial state (and input) where the model's dynamics or outputs are not
    finite and real (``sqrt(psi - 5)`` at ``psi = 0``): the run would fail at its first
    step. Parameters at their values. A point that passed is not evaluated again for
    the same model object (30-digit evaluation: 2 ms a run)."""
    import sympy as sp

    key = (id(model), tuple(float(v) for v in x0), tuple(float(v) for v in u0))
    if _IN_DOMAIN.get(key) is model:
        return
    sub = {s: sp.Float(float(v), 30) for s, v in zip(model.states, x0)}
    sub.update({s: sp.Float(float(v), 30) for s, v in zip(model.inputs, u0)})
    sub.update({s: sp.Float(float(v), 30) for s, v in model.parameters.items()})
    named = [*(("dynamics", s.name, e) for s, e in zip(model.states, model.f)),
             *(("outputs", o, e) for o, e in zip(model.output_names, model.h))]
    for table, name, e in named:
        try:
            v = complex(e.xreplace(sub).evalf(30))
            ok = np.isfinite(v.real) and abs(v.imag) <= 1e-12 * (1 + abs(v.real))
        except (TypeError, ValueError, ZeroDivisionError, OverflowError):
            ok = False
        if not ok:
            at = ", ".join(f"{s.name} = {float(x):g}" for s, x in zip(model.states, x0))
            raise ConfigError(f"the initial state ({at}) is outside the model's domain: "
                              f"{table}.{name} is not a finite real number there (set "
                              "[initial_state] in the model file or [scenario] x0)")
    if len(_IN_DOMAIN) >= 1024:
        _IN_DOMAIN.clear()
    _IN_DOMAIN[key] = model


FILE_DEFAULTS = {"duration": 60.0, "quick_duration": 20.0, "initial_std": 0.3}
"""A model file's run defaults where the file is silent (documented in examples/README)."""


@functools.lru_cache(maxsize=32)
def _file_plant(path: str, mtime_ns, size) -> PlantSpec:
    """The plant spec of a model file (cached while the file is unchanged)."""
    import hashlib

    import sympy as sp

    from ..results import read_input_file
    from . import load_model

    text = read_input_file(path, "model file")
    m = load_model(path)  # the model the runs build (parsed once per process and bytes)
    cl = dict(getattr(m, "closed_loop", {}) or {})
    where = f"{Path(path).name}"

    def need(ok, key, why):
        if not ok:
            raise ConfigError(f"{where}: simulate needs {key} ({why})")

    need(m.position is not None, "position", "the states of the relative position")
    need(m.range_output is not None, "range_output", "the range-type output")
    unknown = tuple(getattr(m, "unknown_inputs", ()))
    if unknown:
        raise ConfigError(f"{where}: simulate cannot run a model with unknown_inputs "
                          f"({', '.join(unknown)}): the closed loop has no values for them "
                          "(derive analyses it)")
    if not m.inputs:
        raise ConfigError(f"{where}: simulate needs inputs: the model has no inputs (an "
                          "autonomous model cannot be controlled; derive analyses it)")
    need("target_velocity" in cl, "target_velocity",
         "the parameters that hold the target's velocity")
    states, outs = [s.name for s in m.states], list(m.output_names)
    noise, x0 = cl.get("noise", {}), cl.get("initial_state", {})
    rng_out = outs[m.range_output]
    need(rng_out in noise, f"[noise] {rng_out}", "the std of the range measurement")
    missing = [s for s in states if s not in x0]
    need(not missing, "[initial_state] " + ", ".join(missing), "the true initial state")
    for u in m.inputs:
        need(u.name in m.input_limits, f"[input_limits] {u.name}", "bounds of every input")
        need(u.name in m.input_rate_limits, f"[input_rate_limits] {u.name}",
             "rate bounds of every input")
    # every output is measured with its [noise]: an output equal to a state measures that
    # state directly (its std becomes the state's state_std), any other output is fused
    # by the full filter; a state no output equals is "unmeasured"
    pos = [states[i] for i in m.position]
    for o in outs:
        need(o in noise, f"[noise] {o}", "the std of every output's measurement")
    direct = {str(e): j for j, e in enumerate(m.h) if isinstance(e, sp.Symbol)}
    state_std = {s: noise[outs[direct[s]]] for s in states if s not in pos and s in direct}
    unmeasured = tuple(s for s in states if s not in pos and s not in direct)
    # every other output: a function of the states, or a direct measurement of a position
    # state (which the position filter does not use but the full filter fuses)
    output_std = {j: noise[o] for j, o in enumerate(outs)
                  if j != m.range_output and (str(m.h[j]) not in direct or str(m.h[j]) in pos)}
    init_std = cl.get("initial_std", {})
    est = max([init_std.get(s, FILE_DEFAULTS["initial_std"]) for s in pos])
    u0 = tuple(float(np.clip(0.0, *m.input_limits[u.name])) for u in m.inputs)
    defaults = {"x0": tuple(x0[s] for s in states), "u0": u0, "state_std": state_std,
                "range_std": noise[rng_out], "est_init_std": est,
                "initial_std": {s: v for s, v in init_std.items() if s not in pos},
                "duration": FILE_DEFAULTS["duration"]}
    if cl.get("state_limits"):
        defaults["state_limits"] = {k: list(v) for k, v in cl["state_limits"].items()}
    for key in ("min_range", "effort_weight", "terminal_weight"):
        if key in cl:
            defaults[key] = cl[key]
    defaults.update(_file_filter_defaults(cl))
    # a range output declared half-squared (range_form) is the paper's r^2/2 for derive
    # and the planner, and the paper's defaults come with it (its alphas then mean what
    # they mean on the catalogue); the sensor and the filter measure r as written either
    # way (also under model_options range_output = "half_squared")
    paper = cl.get("range_form") == "half_squared"
    return PlantSpec(path, lambda: dict(defaults), FILE_DEFAULTS["quick_duration"],
                     target_velocity=tuple(cl["target_velocity"]),
                     measurement={"range_output": "range"},
                     source=hashlib.sha256(text.encode()).hexdigest(),
                     unmeasured=unmeasured, output_std=output_std,
                     metric_form="paper" if paper else "information",
                     normalise="none" if paper else "each_plan")


def _file_filter_defaults(cl) -> dict:
    """A model file's ``[filter_noise]`` and ``[filter_initial_std]`` as run defaults
    (``[ekf] filter_noise``, ``filter_initial_std``); none where the file is silent, so
    that the settings (and the cache key) of a file without them stay as they were."""
    out = {}
    for key in ("filter_noise", "filter_initial_std"):
        if cl.get(key):
            out[key] = dict(cl[key])
    return out


__all__ = ["PLANTS", "PlantSpec", "check_domain", "plant"]
