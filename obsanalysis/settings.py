"""Run settings: nested, frozen, typed and validated, one TOML table per part.

A run is described by :class:`Settings`, made of five parts, each a frozen dataclass and
a table of a ``--config`` file::

    [scenario]    what is simulated: model, target, seed, initial state, sensor noise
    [simulation]  how long and how finely: duration, dt, plant_substeps
    [ekf]         the filter: which states it estimates, process noise, prediction steps
    [estimator]   which estimator runs in the loop (EKF, UKF, MHE) and its own options
    [nmpc]        the controller: metric, alpha, horizon, input bounds, solver, tolerances
    [divergence]  when a run counts as diverged: NEES bound, window, error
    [supervisor]  a plant's own per-step supervisor (the fish's depth band), if it has one

The paper does not give the simulation duration, initial states, noise levels, the
moving-target trajectory, the EKF process noise or the fish's target
(``setup_from_paper.not_given``). Our choices are the defaults below; each is recorded in
every results file (``config``) and listed in :data:`ASSUMPTIONS`. Nothing is tuned per
table.

Field names are unique across the parts, so code may address a field by its bare name
(``settings.replace(alpha=0.3)``); a configuration file may not: a key outside its table
(the flat layout of older files) is refused with a message naming its table.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .errors import ConfigError
from .models.limits import LIMITS
from .models.plants import PlantSpec, plant

METRICS = ("O1", "O2", "O3", "O4")
# NMPC solvers (obsanalysis.nmpc); the first is the default
SOLVERS = ("auto", "sqp", "sqp-stages", "rti", "fatrop", "fatrop-stages", "ipopt",
           "ipopt-stages", "ipopt-gn")
# which states the EKF estimates: "position" (the paper's filter: the planar position,
# other states taken from their measurements), "full" (every state not measured exactly,
# every output fused) or "auto" (the plant's choice: position for the catalogue)
FILTERS = ("auto", "position", "full")
# the observability terms of the cost (obsanalysis.nmpc.information): the paper's O_p of
# the range output, or the position information from every fused output given the other
# unknown states; "auto" is the plant's choice (paper for the catalogue, information for
# model files)
METRIC_FORMS = ("auto", "paper", "information")
# the estimator of the closed loop (obsanalysis.runtime.estimator): the EKF (the paper's),
# an unscented Kalman filter or a moving-horizon estimator; all three use the [ekf]
# layout (which states, Q, R, P0)
ESTIMATORS = ("ekf", "ukf", "mhe")
# how the MHE's least-squares problem is solved (obsanalysis.runtime.mhe)
MHE_SOLVERS = ("newton", "ipopt")
# the cost's scaling: raw (the paper's), or each term divided by its scale on the first
# plan of the run (obsanalysis.nmpc.controller.NMPC.normalisation); "auto": the plant's
NORMALISE = ("auto", "none", "first_plan", "each_plan")
# O4's Gramian: from the filter's current information ("filter", O4 with memory) or from
# zero over the plan ("none")
GRAMIAN_PRIORS = ("filter", "none")

ASSUMPTIONS = {
    "duration": "simulated time per run (paper: not given)",
    "x0": "initial relative state of the tracker (paper: not given)",
    "est_init_std": "std of the initial position-estimate error, drawn once per seed "
                    "(paper: 'a good estimate of initial relative position is given')",
    "range_std": "std of the additive Gaussian range noise (paper: not given)",
    "state_std": "std of the noise on the other measured states (paper: not given)",
    "process_std": "EKF process noise std per step on each position coordinate (not given)",
    "target": "moving-target trajectory: slow circular arc (paper: not given)",
    "x0_spread": "ensembles may offset the initial position per seed, uniform in a square",
    "stage_cost": "sum over k = 1..N of alpha ||tau_e(x_k)||^2 + (1 - alpha) O(x_k, u_k-1)",
}


@dataclass(frozen=True)
class ScenarioSettings:
    """What is simulated. Units: SI (m, s, rad, kg)."""

    model: str = "unicycle"
    model_options: dict = field(default_factory=dict)
    target: str = "static"
    target_speed: float = 0.1
    target_radius: float = 10.0
    seed: int = 0
    x0: tuple | None = None
    u0: tuple | None = None
    initial_range: float | None = None  # m; rescales the position part of x0 (sweeps)
    x0_spread: float = 0.0  # m; per-seed uniform offset of the initial position (ensembles)
    range_std: float = 0.1
    state_std: dict = field(default_factory=dict)
    est_init_std: float = 0.3
    # std of the initial estimate's error of the other states the "full" filter estimates
    # (default: a directly measured state's state_std, else none)
    initial_std: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SimulationSettings:
    """The time grid: run length, control step, RK4 sub-steps of the plant."""

    duration: float = 120.0
    dt: float = 0.2
    plant_substeps: int = 10


@dataclass(frozen=True)
class EKFSettings:
    """The filter (obsanalysis.runtime.ekf)."""

    filter: str = FILTERS[0]
    process_std: float = 0.02
    # process-noise std per step of the estimated states that are not the position
    # ("full" filter); a state not named gets none
    state_process_std: dict = field(default_factory=dict)
    predict_substeps: int = 1
    # the filter's own noise model where it differs from the simulated one
    # (obsanalysis.runtime.sensors.filter_noise_model): output name (or "range") -> std of
    # its measurement in R, state name -> std per step of its process noise in Q (above
    # process_std / state_process_std); a name that is both means the output
    filter_noise: dict = field(default_factory=dict)
    # state name -> std of the filter's initial covariance P0 (default: the std the
    # initial estimate's error is drawn with, est_init_std / initial_std)
    filter_initial_std: dict = field(default_factory=dict)


@dataclass(frozen=True)
class EstimatorSettings:
    """The estimator of the closed loop (obsanalysis.runtime.estimator). Every kind uses
    the ``[ekf]`` layout and noise model (``filter``, ``Q``, ``R``, ``P0``); ``ekf`` is
    the paper's filter, unchanged."""

    kind: str = ESTIMATORS[0]
    # the UKF's scaled sigma points (obsanalysis.runtime.ukf): spread alpha, prior-shape
    # beta (2 for a Gaussian), kappa; lambda = alpha^2 (n + kappa) - n
    ukf_alpha: float = 1.0
    ukf_beta: float = 2.0
    ukf_kappa: float = 0.0
    # the MHE (obsanalysis.runtime.mhe): measurements in its window, solver, and the
    # bounds of every solve (past either the step falls back to the EKF's estimate)
    mhe_window: int = 10
    mhe_solver: str = MHE_SOLVERS[0]
    mhe_max_iter: int = 20
    # Gauss-Newton: stop when the step's d^T J^T J d (its squared length in posterior
    # standard deviations) is at most this; IPOPT: its tol
    mhe_tol: float = 1e-6
    # s; a bound against a solve that runs away, not a real-time budget (a solve takes
    # well under 1 ms on the unicycle): a tight one makes results depend on the machine
    mhe_time_limit: float = 1.0


@dataclass(frozen=True)
class NMPCSettings:
    """The controller: problem (4) and how it is solved (obsanalysis.nmpc)."""

    metric: str = "O1"
    alpha: float = 0.5
    horizon: float = 1.0
    u_min: tuple | None = None
    u_max: tuple | None = None
    du_max: tuple | None = None
    solver: str = SOLVERS[0]
    # IPOPT's and FATROP's iteration limit; when not set, max(100, 5 N) for N stages
    # (default_max_iter): a long horizon's cold first solve needs more than 100
    max_iter: int = 100
    tol: float = 1e-6
    solver_timeout: float | None = None  # s; "fatrop-stages" in a child process (isolated.py)
    # s; every NMPC solve is bounded by it (watchdog.py): past it the step goes to IPOPT
    solve_time_limit: float = 20.0
    metric_form: str = METRIC_FORMS[0]
    normalise: str = NORMALISE[0]
    gramian_prior: str = GRAMIAN_PRIORS[0]
    # soft box on states: {state: [lower, upper]}, an infinite bound (TOML inf) or null is
    # none (obsanalysis.nmpc.problem.StageCosts); the keep-out distance to the target (m)
    state_limits: dict = field(default_factory=dict)
    min_range: float = 0.0
    effort_weight: float = 0.0     # weight of ||u_k||^2 in every stage
    terminal_weight: float = 0.0   # weight of the last stage's ||tau_e||^2 (ipopt)
    constraint_penalty: float = 1e4  # exact-penalty weight of a unit violation


@dataclass(frozen=True)
class DivergenceSettings:
    """When a run's filter counts as inconsistent and as diverged."""

    nees_bound: float = 13.816   # chi-square, 2 dof, 99.9 %
    window: int = 10             # consecutive filter steps above the bound
    error: float = 1.0           # m; "diverged" also needs an error this large


SECTIONS = {"scenario": ScenarioSettings, "simulation": SimulationSettings,
            "ekf": EKFSettings, "estimator": EstimatorSettings, "nmpc": NMPCSettings,
            "divergence": DivergenceSettings}
TABLES = (*SECTIONS, "supervisor")
"""The tables of a configuration file, in the order of :class:`Settings`."""

SECTION_OF = {f.name: s for s, cls in SECTIONS.items() for f in dataclasses.fields(cls)}
"""Bare field name -> its part (names are unique across the parts)."""

RENAMED = {"divergence_window": ("divergence", "window"),
           "divergence_error": ("divergence", "error")}
"""Flat keys of older configuration files whose name changed with their move into a table."""

_TUPLES = ("x0", "u0", "u_min", "u_max", "du_max")
_TABLE_FIELDS = ("model_options", "state_std", "state_process_std", "initial_std",
                 "state_limits", "filter_noise", "filter_initial_std")

KEYLESS_DEFAULTS = {("ekf", "filter_noise"): {}, ("ekf", "filter_initial_std"): {}}
"""Fields added after the first run files: at these values they are left out of
:meth:`Settings.key`, so that the cache key of every earlier configuration stays."""

KEYLESS_PARTS = ("estimator",)
"""Parts added after the first run files: at their defaults they are left out of
:meth:`Settings.key` (the EKF's runs keep their keys)."""


@dataclass(frozen=True)
class Settings:
    """One closed-loop run: the five parts and the plant supervisor's table."""

    scenario: ScenarioSettings = field(default_factory=ScenarioSettings)
    simulation: SimulationSettings = field(default_factory=SimulationSettings)
    ekf: EKFSettings = field(default_factory=EKFSettings)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    nmpc: NMPCSettings = field(default_factory=NMPCSettings)
    divergence: DivergenceSettings = field(default_factory=DivergenceSettings)
    supervisor: dict = field(default_factory=dict)  # a plant's supervisor (models.glider)

    def __post_init__(self):
        _check(self)

    @property
    def N(self) -> int:
        """Horizon in control steps."""
        return int(round(self.nmpc.horizon / self.simulation.dt))

    @property
    def steps(self) -> int:
        """Number of control steps in the run."""
        return int(math.floor(self.simulation.duration / self.simulation.dt + 1e-9))

    @property
    def label(self) -> str:
        """``model target metric alpha=.. seed=..``: the run in messages and progress
        (with ``r0=..`` when it sets its initial range: one cell of a sweep's grid)."""
        s, n = self.scenario, self.nmpc
        r0 = "" if s.initial_range is None else f" r0={s.initial_range:g}"
        return f"{s.model} {s.target} {n.metric} alpha={n.alpha:g}{r0} seed={s.seed}"

    def replace(self, **changes) -> Settings:
        """A copy with fields changed, by bare name (``alpha=0.3``) or a whole part
        (``nmpc=NMPCSettings(...)``, ``supervisor={...}``)."""
        return dataclasses.replace(self, **self._parts(changes))

    def filled(self, spec: PlantSpec, **changes) -> Settings:
        """:meth:`replace` for a model whose plant spec ``spec`` is already looked up:
        the copy is validated against ``spec`` instead of looking the plant up again
        (``closed_loop.resolve`` fills the model's blanks this way). The model itself
        may not change."""
        parts = self._parts(changes)
        if "scenario" in parts and parts["scenario"].model != self.scenario.model:
            raise ValueError("filled() keeps the model: make new settings for another one")
        return _new({**{t: getattr(self, t) for t in TABLES}, **parts}, spec)

    def _parts(self, changes: dict) -> dict:
        """``changes`` by bare name or part -> ``{part: new part}``."""
        parts = {}
        for k, v in changes.items():
            if k in TABLES:
                parts[k] = v
                continue
            if k not in SECTION_OF:
                raise ConfigError(f"unknown setting {k!r}")
            parts.setdefault(SECTION_OF[k], {})[k] = v
        out = {}
        for s, v in parts.items():
            if isinstance(v, dict) and s in SECTIONS:
                out[s] = dataclasses.replace(getattr(self, s), **v)
            else:
                out[s] = v
        return out

    def to_dict(self) -> dict:
        """Plain nested values (tuples as lists), as written to results files: what
        ``dataclasses.asdict`` gives, with each part's tuples made lists (:func:`_plain`;
        ``asdict`` deep-copies every value, a tenth of a sweep's bookkeeping)."""
        d = {t: _plain(getattr(self, t)) for t in TABLES}
        for part in d.values():
            if isinstance(part, dict):
                for k, v in part.items():
                    if isinstance(v, tuple):
                        part[k] = list(v)
        return d

    def key(self, version: str, spec: PlantSpec | None = None) -> str:
        """Cache key: hash of the settings, the package version and the model file's
        source (if any; from ``spec``, the model's plant spec, looked up if not given).
        Computed once per settings object, version and source (the settings are frozen)."""
        source = (plant(self.scenario.model) if spec is None else spec).source
        memo = self.__dict__.setdefault("_keys", {})
        if (version, source) not in memo:
            config = self.to_dict()
            for (part, name), default in KEYLESS_DEFAULTS.items():
                if config[part].get(name) == default:
                    del config[part][name]
            for part in KEYLESS_PARTS:
                if config.get(part) == _plain(SECTIONS[part]()):
                    del config[part]
            text = json.dumps({"config": config, "version": version,
                               "model_source": source}, sort_keys=True)
            memo[version, source] = hashlib.sha256(text.encode()).hexdigest()[:20]
        return memo[version, source]


_SCALARS = (str, int, float, bool, type(None))


def _plain(v):
    """``dataclasses.asdict``'s copy of ``v`` (dataclasses as dicts, containers copied,
    other objects deep-copied) without its per-value ``deepcopy`` of immutable scalars."""
    if isinstance(v, _SCALARS):
        return v
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return type(v)((_plain(k), _plain(x)) for k, x in v.items())
    if isinstance(v, (list, tuple)) and not hasattr(v, "_fields"):
        return type(v)(_plain(x) for x in v)
    return copy.deepcopy(v)


def _new(parts: dict, spec: PlantSpec | None = None) -> Settings:
    """Settings of ``parts`` (every table), validated against ``spec`` (the model's plant
    spec, looked up if None) without a second look-up."""
    if spec is None:
        return Settings(**parts)
    c = object.__new__(Settings)  # frozen: set the fields as dataclasses' __init__ does
    for t in TABLES:
        object.__setattr__(c, t, parts[t])
    _check(c, spec)
    return c


# Documented limits (README, "Limits"): past them a value is refused with exit 2, so that
# no configuration can make a run exhaust memory or time before its first step. One table
# with the model files': LIMITS, imported above from models/limits.py.


def _number(name: str, v, *, lo=None, hi=None, lo_open=False) -> float:
    """A finite real (not bool) in [lo, hi] (``lo_open``: > lo); ConfigError otherwise."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{name} must be a finite number, not {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        want = ({True: "a positive number", False: "a non-negative number"}[lo_open]
                if lo == 0 else f"{'above' if lo_open else 'at least'} {lo:g}")
        raise ConfigError(f"{name} must be {want}, not {v!r}")
    if hi is not None and v > hi:
        raise ConfigError(f"{name} must be at most {hi:g}, not {v!r}")
    return float(v)


def _integer(name: str, v, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(f"{name} must be an integer in [{lo}, {hi}], not {v!r}")
    return v


def _check(c: Settings, spec: PlantSpec | None = None):
    """Validate ``c``; ``spec``: its model's plant spec if already looked up."""
    s, sim, e, n, d = c.scenario, c.simulation, c.ekf, c.nmpc, c.divergence
    for part, cls in SECTIONS.items():
        if not isinstance(getattr(c, part), cls):
            raise ConfigError(f"[{part}] must be {cls.__name__}")
    if spec is None:  # a catalogue entry or a model file with the closed-loop keys
        spec = plant(s.model)
    if n.metric not in METRICS:
        raise ConfigError(f"unknown metric {n.metric!r}: choose O1, O2, O3 or O4")
    if s.target not in ("static", "moving"):
        raise ConfigError(f"unknown target {s.target!r}: choose static or moving")
    if isinstance(n.alpha, bool) or not isinstance(n.alpha, (int, float)) \
            or not 0.0 <= n.alpha <= 1.0:
        raise ConfigError(f"alpha must be in [0, 1], not {n.alpha!r}")
    if isinstance(s.seed, bool) or not isinstance(s.seed, int) or s.seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, not {s.seed!r}")
    _integer("seed", s.seed, 0, LIMITS["seed"])
    for name, v in (("duration", sim.duration), ("dt", sim.dt), ("horizon", n.horizon)):
        _number(name, v, lo=0, lo_open=True)
    _number("tol", n.tol, lo=1e-14, hi=1.0)
    if sim.duration < sim.dt:
        raise ConfigError(f"duration {sim.duration} is shorter than one step {sim.dt}")
    if sim.duration / sim.dt > LIMITS["steps"]:
        raise ConfigError(f"duration {sim.duration:g} s is {sim.duration / sim.dt:.3g} steps "
                          f"of {sim.dt:g} s: at most {LIMITS['steps']} steps a run")
    if abs(n.horizon / sim.dt - round(n.horizon / sim.dt)) > 1e-9:
        raise ConfigError(f"horizon {n.horizon} s is not a multiple of the step {sim.dt} s")
    if not 1 <= n.horizon / sim.dt <= LIMITS["N"] + 1e-9:
        raise ConfigError(f"horizon {n.horizon:g} s is {n.horizon / sim.dt:.3g} steps: "
                          f"between 1 and {LIMITS['N']}")
    for name, v, hi in (("plant_substeps", sim.plant_substeps, LIMITS["plant_substeps"]),
                        ("predict_substeps", e.predict_substeps, LIMITS["predict_substeps"]),
                        ("max_iter", n.max_iter, LIMITS["max_iter"]),
                        ("divergence.window", d.window, LIMITS["steps"])):
        _integer(name, v, 1, hi)
    for name, v in (("est_init_std", s.est_init_std), ("range_std", s.range_std),
                    ("process_std", e.process_std)):
        _number(name, v, lo=0, hi=LIMITS["std"])
    if s.range_std <= 0:
        raise ConfigError("range_std must be positive (the EKF divides by it)")
    if e.filter not in FILTERS:
        raise ConfigError(f"unknown filter {e.filter!r}: choose {', '.join(FILTERS)}")
    _check_estimator(c.estimator)
    _number("target_speed", s.target_speed, lo=0, hi=LIMITS["speed"])
    _number("target_radius", s.target_radius, lo=0, lo_open=True, hi=LIMITS["length"])
    _number("nees_bound", d.nees_bound, lo=0, lo_open=True, hi=1e9)
    _number("divergence.error", d.error, lo=0, hi=LIMITS["length"])
    if n.solver not in SOLVERS:
        raise ConfigError(f"unknown solver {n.solver!r}: choose {', '.join(SOLVERS)}")
    for name, value, allowed in (("metric_form", n.metric_form, METRIC_FORMS),
                                 ("normalise", n.normalise, NORMALISE),
                                 ("gramian_prior", n.gramian_prior, GRAMIAN_PRIORS)):
        if value not in allowed:
            raise ConfigError(f"unknown {name} {value!r}: choose {', '.join(allowed)}")
    if n.solver_timeout is not None:
        _number("solver_timeout", n.solver_timeout, lo=0, lo_open=True,
                hi=LIMITS["solver_timeout"])
    _number("solve_time_limit", n.solve_time_limit, lo=0, lo_open=True,
            hi=LIMITS["solver_timeout"])
    for name, v in (("x0", s.x0), ("u0", s.u0), ("u_min", n.u_min), ("u_max", n.u_max),
                    ("du_max", n.du_max)):
        for i, a in enumerate(v or ()):
            # bounds may be infinite (no limit); states and initial inputs may not
            if name in ("u_min", "u_max", "du_max") and isinstance(a, float) \
                    and math.isinf(a):
                continue
            _number(f"{name}[{i}]", a, lo=-LIMITS["length"], hi=LIMITS["length"])
    for name, table in (("state_std", s.state_std), ("initial_std", s.initial_std),
                        ("state_process_std", e.state_process_std),
                        ("filter_noise", e.filter_noise),
                        ("filter_initial_std", e.filter_initial_std)):
        if not isinstance(table, dict):
            raise ConfigError(f"{name} must be a table")
        for k, v in table.items():
            _number(f"{name}.{k}", v, lo=0, hi=LIMITS["std"])
    if not isinstance(n.state_limits, dict):
        raise ConfigError("state_limits must be a table")
    for k, v in n.state_limits.items():
        if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(
                b is None or (isinstance(b, (int, float)) and not isinstance(b, bool))
                for b in v)):
            raise ConfigError(f"state_limits.{k}: expected [lower, upper] numbers (inf "
                              f"for none), got {v!r}")
        lo, hi = (None if b is None or math.isinf(b) and (b < 0) == (i == 0) else b
                  for i, b in enumerate(v))
        for side, b in (("lower", lo), ("upper", hi)):
            if b is not None:
                _number(f"state_limits.{k} {side}", b, lo=-LIMITS["length"],
                        hi=LIMITS["length"])
        if lo is not None and hi is not None and lo > hi:
            raise ConfigError(f"state_limits.{k}: lower limit {lo} is above upper limit {hi}")
    _number("min_range", n.min_range, lo=0, hi=LIMITS["length"])
    for name in ("effort_weight", "terminal_weight"):
        _number(name, getattr(n, name), lo=0, hi=1e9)
    _number("constraint_penalty", n.constraint_penalty, lo=0, lo_open=True, hi=1e12)
    if s.initial_range is not None:
        _number("initial_range", s.initial_range, lo=0, lo_open=True, hi=LIMITS["length"])
    _number("x0_spread", s.x0_spread, lo=0, hi=LIMITS["length"])
    if not isinstance(c.supervisor, dict):
        raise ConfigError("supervisor must be a table")
    if not isinstance(s.model_options, dict):
        raise ConfigError("model_options must be a table")
    if c.supervisor and spec.supervisor is None:
        raise ConfigError(f"supervisor: model {s.model!r} has no supervisor (keys given: "
                          f"{', '.join(sorted(c.supervisor))})")


def _check_estimator(est: EstimatorSettings) -> None:
    """Validate ``[estimator]`` (one-line :class:`ConfigError` naming the key)."""
    if est.kind not in ESTIMATORS:
        raise ConfigError(f"estimator.kind: unknown estimator {est.kind!r}: choose "
                          f"{', '.join(ESTIMATORS)}")
    if est.mhe_solver not in MHE_SOLVERS:
        raise ConfigError(f"estimator.mhe_solver: unknown solver {est.mhe_solver!r}: "
                          f"choose {', '.join(MHE_SOLVERS)}")
    _number("estimator.ukf_alpha", est.ukf_alpha, lo=0, lo_open=True, hi=10.0)
    _number("estimator.ukf_beta", est.ukf_beta, lo=0, hi=100.0)
    _number("estimator.ukf_kappa", est.ukf_kappa, lo=-LIMITS["N"], hi=LIMITS["N"])
    _integer("estimator.mhe_window", est.mhe_window, 1, LIMITS["N"])
    _integer("estimator.mhe_max_iter", est.mhe_max_iter, 1, LIMITS["max_iter"])
    _number("estimator.mhe_tol", est.mhe_tol, lo=0, lo_open=True, hi=1.0)
    _number("estimator.mhe_time_limit", est.mhe_time_limit, lo=0, lo_open=True,
            hi=LIMITS["solver_timeout"])


def _clean(name: str, v):
    """A field's value from plain data (lists to tuples, ints to floats), type-checked."""
    if name in _TUPLES:
        if v is None:
            return None
        if not isinstance(v, (list, tuple)) or not all(
                isinstance(a, (int, float)) and not isinstance(a, bool) for a in v):
            raise ConfigError(f"{name} must be a list of numbers")
        return tuple(float(a) for a in v)
    if name in _TABLE_FIELDS:
        if not isinstance(v, dict):
            raise ConfigError(f"{name} must be a table")
        return dict(v)
    ftype = _FIELD_TYPES[name]
    if ftype in ("float", "float | None") and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    return v


_FIELD_TYPES = {f.name: f.type for cls in SECTIONS.values() for f in dataclasses.fields(cls)}


def _flat_error(key: str) -> ConfigError:
    """The message for a key outside its table: where it lives now."""
    if key in RENAMED:
        part, name = RENAMED[key]
        return ConfigError(f"configuration key {key!r} moved: write it as {name} = ... "
                           f"under [{part}]")
    if key in SECTION_OF:
        return ConfigError(f"configuration key {key!r} belongs in a table: write it "
                           f"under [{SECTION_OF[key]}]")
    return ConfigError(f"unknown configuration key {key!r}: the tables are "
                       f"{', '.join(f'[{t}]' for t in TABLES)}")


def flat_values(tables: dict) -> dict:
    """A configuration file's tables -> ``{bare field name: value}`` (validated names).

    ``tables`` is what TOML gives: ``{"scenario": {"seed": 3}, "nmpc": {...}, ...}``.
    A key outside its table, a key in the wrong table or an unknown key is refused with
    :class:`ConfigError` naming where it belongs.
    """
    if not isinstance(tables, dict):
        raise ConfigError("a configuration must be a table of tables")
    flat = {}
    for t, body in tables.items():
        if t not in TABLES:
            raise _flat_error(t)
        if t == "supervisor":
            if not isinstance(body, dict):
                raise ConfigError("[supervisor] must be a table")
            flat["supervisor"] = dict(body)
            continue
        if not isinstance(body, dict):
            raise ConfigError(f"[{t}] must be a table, not {type(body).__name__}")
        for k, v in body.items():
            if SECTION_OF.get(k) != t:
                if k in RENAMED:
                    raise _flat_error(k)
                if k in SECTION_OF:
                    raise ConfigError(f"[{t}] has no key {k!r}: it belongs under "
                                      f"[{SECTION_OF[k]}]")
                raise ConfigError(f"[{t}] has no key {k!r}: its keys are "
                                  f"{', '.join(f.name for f in dataclasses.fields(SECTIONS[t]))}")
            flat[k] = v
    return flat


def make_settings(tables: dict | None = None, **overrides) -> Settings:
    """Defaults, then the model's (its plant spec's ``defaults``), then a configuration
    file's ``tables``, then ``overrides`` by bare field name (command-line flags, the
    study's grid); validated.

    >>> make_settings({"nmpc": {"horizon": 2.0}}, model="unicycle", alpha=0.3).nmpc.alpha
    0.3
    """
    values = flat_values(tables or {})
    for k in overrides:
        if k not in SECTION_OF and k != "supervisor":
            raise ConfigError(f"unknown setting {k!r}")
    shadowed = {k: values[k] for k in overrides if k in values and values[k] != overrides[k]}
    values.update(overrides)
    model = values.get("model", ScenarioSettings.model)
    if not isinstance(model, str):
        raise ConfigError(f"model must be a name or a .toml path, not {model!r}")
    spec = plant(model)
    built = _build({**spec.defaults(), **values, "model": model}, spec)
    _check_shadowed(shadowed)
    return built


def _check_shadowed(shadowed: dict) -> None:
    """A configuration value the command line overrides (``alpha`` under ``--alpha``) must
    still be valid: a file that says ``alpha = 1979-05-27`` is wrong whatever runs."""
    for k, v in shadowed.items():
        try:
            if k == "model":
                if not isinstance(v, str):
                    raise ConfigError(f"model must be a name or a .toml path, not {v!r}")
                plant(v)
            elif k != "supervisor":
                spec = plant("unicycle")
                _build({**spec.defaults(), "model": "unicycle", k: v}, spec)
        except ConfigError as e:
            raise ConfigError(f"{e} (in the configuration: the command line overrides "
                              "it, but it must be valid)") from None


ITERATIONS_PER_STAGE = 5
"""The default iteration limit's growth with the horizon (:func:`default_max_iter`)."""


def default_max_iter(horizon, dt) -> int:
    """The iteration limit of IPOPT and FATROP when ``max_iter`` is not set:
    ``max(100, 5 N)`` for ``N = horizon / dt`` stages (100 up to 20 stages).

    Measured on the unicycle (O1, alpha 0.5, 2026-12-24): at 200 stages every one of the
    first 50 solves stopped at 100 iterations and applied the shifted plan, with 1000 none
    did; at 50 stages 11 of 100 steps failed at 100 iterations and none at 250.
    """
    try:
        n = round(float(horizon) / float(dt))
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return NMPCSettings.max_iter  # a bad horizon or step is refused by validation
    return max(NMPCSettings.max_iter, ITERATIONS_PER_STAGE * n)


def _build(values: dict, spec: PlantSpec | None = None) -> Settings:
    """Settings from ``{bare field name: value}`` (unnamed fields keep their defaults;
    an unset ``max_iter`` grows with the horizon, :func:`default_max_iter`);
    ``spec``: the model's plant spec if already looked up."""
    if "max_iter" not in values:
        values = {**values, "max_iter": default_max_iter(
            values.get("horizon", NMPCSettings.horizon), values.get("dt", SimulationSettings.dt))}
    parts: dict = {s: {} for s in SECTIONS}
    for k, v in values.items():
        if k != "supervisor":
            parts[SECTION_OF[k]][k] = _clean(k, v)
    try:
        built = {s: cls(**parts[s]) for s, cls in SECTIONS.items()}
    except TypeError as e:
        raise ConfigError(f"bad configuration: {e}") from None
    sup = values.get("supervisor", {})
    if not isinstance(sup, dict):
        raise ConfigError("supervisor must be a table")
    return _new({**built, "supervisor": dict(sup)}, spec)


RECORDED = ("target_trajectory", "state_names", "input_names", "assumptions")
"""Keys a results file's ``config`` holds beside the tables (closed_loop.simulate)."""


def tables_of(d: dict) -> dict:
    """The tables of a configuration or of a results file's ``config`` (its
    :data:`RECORDED` extras dropped); anything else is left for :func:`flat_values` to
    refuse."""
    if not isinstance(d, dict):
        raise ConfigError("settings must be a table of tables")
    return {k: v for k, v in d.items() if k not in RECORDED}


def flatten(d: dict) -> dict:
    """A recorded configuration (:meth:`Settings.to_dict` plus :data:`RECORDED`) as one
    level ``{bare field name: value}``, for readers of results files; a flat record (an
    older results file) is returned as it is."""
    if not isinstance(d, dict):
        return {}
    out = {}
    for k, v in d.items():
        if k in SECTIONS and isinstance(v, dict):
            out.update(v)
        else:
            out[k] = v
    return out


def from_dict(d: dict) -> Settings:
    """Settings from their :meth:`Settings.to_dict` form (e.g. a results file's
    ``config``), without the model's defaults."""
    return _build(flat_values(tables_of(d)))


def load_config_file(path) -> dict:
    """Read a TOML configuration file into its tables (no code is evaluated); the names
    are checked by :func:`flat_values` here, before anything runs.

    Only a regular file of at most :data:`~obsanalysis.results.MAX_INPUT_BYTES` is read
    (a FIFO or device would block or never end), as UTF-8.
    """
    from .results import read_input_file

    p = Path(path)
    text = read_input_file(p, "config file", error=ConfigError)
    try:
        tables = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {p} is not valid TOML: {e}") from None
    except RecursionError:  # tomllib parses nested arrays recursively
        raise ConfigError(f"config file {p} nests arrays or tables too deeply") from None
    try:
        flat_values(tables)
    except ConfigError as e:
        raise ConfigError(f"config file {p}: {e}") from None
    return tables
