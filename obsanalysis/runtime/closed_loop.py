"""The one time loop: plant, measurement noise, estimator, NMPC -> results.

Per control step k (``t_k = k dt``):

1. measure the range to the target and the other states, with noise drawn up front
   from the seeded generator (same seed, same noise, whatever alpha or metric);
2. estimator update with that measurement (the EKF, a UKF or an MHE: ``[estimator]
   kind``, obsanalysis.runtime.estimator);
3. NMPC from the estimate (the estimated states, other states as measured);
4. apply the input for one step to the plant, integrated in absolute coordinates with
   finer RK4 sub-steps (relative state = absolute - target, exact for any target);
5. estimator prediction with the applied input and the target's mean velocity over the step.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from .._version import SCHEMA_VERSION, __version__
from ..codegen import ModelFunctions, model_functions
from ..errors import ConfigError, SolverError
from ..models import load_model
from ..models.limits import rate_limits_ok
from ..models.plants import PlantSpec, check_domain, plant
from ..nmpc import NMPC
from ..nmpc import cache as nmpc_cache
from ..nmpc.information import information_metrics, information_order
from ..nmpc.problem import StageCosts
from ..nmpc.watchdog import drive
from ..settings import ASSUMPTIONS, Settings
from . import compiled_step
from .dynamics import rk4_step, rk4_step_dt
from .ekf import ekf_functions
from .estimator import describe, estimator_functions, make_estimator
from .fastcall import FastFunction
from .scenarios import Target
from .sensors import Sensors, check_filter_tables, sensors, wrap_angle
from .trace import Trace

if TYPE_CHECKING:
    from ..model import Model


@dataclass(frozen=True)
class Run:
    """One run, resolved once (:func:`resolve`) and carried by the build and the loop.

    Attributes
    ----------
    settings : Settings
        The run's settings with the model's blanks filled (bounds, ``u0``, ``x0`` scaled
        to ``initial_range``, the filter ``auto`` means), checked against the model.
    model : Model
        The model the plant and the NMPC run.
    plant : PlantSpec
        Its closed-loop facts (:mod:`obsanalysis.models.plants`).
    measurement : Model
        The model the filter measures with (the model with the plant spec's
        ``measurement`` options).
    requested : Settings
        The settings as asked for: their :attr:`key` names the run in the cache.
    """

    settings: Settings
    model: Model
    plant: PlantSpec
    measurement: Model
    requested: Settings

    @property
    def key(self) -> str:
        """The cache key of the requested settings (:meth:`Settings.key`)."""
        return self.requested.key(__version__, self.plant)

    def replace(self, **changes) -> Run:
        """This run with settings changed by bare name (as :meth:`Settings.replace`, in
        both the requested and the resolved settings); the model and its plant stay, and
        the changed settings are checked against them again."""
        c = self.settings.filled(self.plant, **changes)
        _check_against_model(c, self.model, self.plant)
        return dataclasses.replace(self, settings=c,
                                   requested=self.requested.filled(self.plant, **changes))


@dataclass
class Built:
    """Everything built once per (model, metric, step, horizon, bounds) and reused."""

    mf: ModelFunctions
    F_pred: ca.Function
    F_plant: ca.Function
    sensors: Sensors
    ekf: object
    nmpc: NMPC
    model: object
    vel_idx: tuple
    estimator: object = None  # the functions of [estimator] kind (the EKF's for "ekf")
    step: object = None  # the compiled step and its buffers (compiled_step.compiled)


_BUILT: dict = {}
"""Built runs by :func:`_build_key` (build once, call many): used under :data:`_RUNNING`
only, so no two runs share a built NMPC or filter at the same time."""

_RUNNING = threading.RLock()
"""Held while a run builds and drives its loop: runs started from several threads of one
process (``obsanalysis.simulate`` in a thread pool) take their turns, each exactly as a
serial run (IPOPT's MUMPS and a built NMPC's warm start are not to be shared between
threads); parallel runs belong in processes (:mod:`obsanalysis.study.executor`)."""

COMPILED_STEP = True
"""Run the runs :func:`compiled_step.supports` takes with the compiled step (tests turn it
off to compare with the Python loop, which gives the same numbers)."""

_WRAP_INNOVATIONS = True
"""Wrap the innovations of angle outputs in the filter's update (tests turn it off to
show what a bearing across +-pi does to a filter that does not; clear ``_BUILT`` then)."""


def _supervisor(c: Settings, spec: PlantSpec):
    """Extra per-step input bounds from the plant's supervisor (e.g. a depth band), or
    None; building it validates the plant's own settings."""
    return None if spec.supervisor is None else spec.supervisor(c)


def resolve(config: Settings) -> Run:
    """The run of ``config``: its model and plant spec looked up once, the model-dependent
    blanks (bounds, x0, u0, the filter) filled and everything checked against the model."""
    model = load_model(config.scenario.model, **config.scenario.model_options)
    spec = plant(config.scenario.model)
    names = model.input_names
    lo = [model.input_limits.get(n, (-np.inf, np.inf))[0] for n in names]
    hi = [model.input_limits.get(n, (-np.inf, np.inf))[1] for n in names]
    # du_max caps |du/dt|; asymmetric rate limits are applied as they are (rate_bounds)
    du = [max(-lo_, hi_) for lo_, hi_ in
          (model.input_rate_limits.get(n, (-np.inf, np.inf)) for n in names)]
    changes = {}
    for key, val in (("u_min", lo), ("u_max", hi), ("du_max", du)):
        if getattr(config.nmpc, key) is None:
            changes[key] = tuple(float(v) for v in val)
    if config.scenario.u0 is None:
        changes["u0"] = tuple(0.0 for _ in names)
    if config.scenario.x0 is None:
        raise ConfigError(f"no initial state x0 given for model {config.scenario.model!r}")
    if config.scenario.initial_range is not None and model.position is not None:
        x0 = np.asarray(config.scenario.x0, float)
        p = x0[list(model.position)]
        if not np.linalg.norm(p) > 0:
            raise ConfigError("initial_range needs a non-zero initial position direction")
        x0[list(model.position)] = p / np.linalg.norm(p) * config.scenario.initial_range
        changes["x0"], changes["initial_range"] = tuple(float(v) for v in x0), None
    if config.ekf.filter == "auto":  # recorded as the filter that ran
        changes["filter"] = spec.filter
    if config.nmpc.metric_form == "auto":  # likewise the planner's form and scaling
        changes["metric_form"] = spec.metric_form
    if config.nmpc.normalise == "auto":
        changes["normalise"] = spec.normalise
    c = config.filled(spec, **changes)
    from ..nmpc.cache import cache_cap

    cache_cap()  # OBSANALYSIS_CACHE_CAP checked before anything runs or is written
    _check_against_model(c, model, spec)
    _supervisor(c, spec)  # validates model-specific settings (fish: rotation in x0, depth band)
    measurement = model if not spec.measurement else load_model(  # a file: as written
        config.scenario.model, **{**config.scenario.model_options, **spec.measurement})
    return Run(c, model, spec, measurement, config)


def _check_against_model(c: Settings, model, spec: PlantSpec):
    m, n = model.m, model.n
    for key, v in (("u_min", c.nmpc.u_min), ("u_max", c.nmpc.u_max),
                   ("du_max", c.nmpc.du_max), ("u0", c.scenario.u0)):
        if len(v) != m:
            raise ConfigError(f"{key} needs {m} entries ({', '.join(model.input_names)})")
    if len(c.scenario.x0) != n:
        raise ConfigError(f"x0 needs {n} entries ({', '.join(model.state_names)})")
    lo, hi, du = c.nmpc.u_min, c.nmpc.u_max, c.nmpc.du_max
    for k, name in enumerate(model.input_names):
        lim = model.input_limits.get(name)
        if lim and (lo[k] < lim[0] - 1e-12 or hi[k] > lim[1] + 1e-12):
            raise ConfigError(f"bounds of {name} [{lo[k]}, {hi[k]}] exceed its "
                              f"physical limits [{lim[0]}, {lim[1]}]")
        if lo[k] > hi[k]:
            raise ConfigError(f"u_min of {name} is above u_max")
        if not du[k] > 0:
            raise ConfigError(f"du_max of {name} must be positive")
        rl = model.input_rate_limits.get(name)
        if rl and not rate_limits_ok(*rl):
            raise ConfigError(f"input_rate_limits.{name}: [{rl[0]:g}, {rl[1]:g}] must "
                              "contain 0 and not be [0, 0] (the input must be able to stay "
                              "constant, and to move)")
        if rl and du[k] > max(-rl[0], rl[1]) + 1e-12:
            raise ConfigError(f"rate bound of {name} {du[k]} exceeds its limit "
                              f"{max(-rl[0], rl[1])}")
        if not lo[k] - 1e-12 <= c.scenario.u0[k] <= hi[k] + 1e-12:
            raise ConfigError(f"initial input u0 of {name} is outside its bounds")
    for name, table in (("state_std", c.scenario.state_std),
                        ("initial_std", c.scenario.initial_std),
                        ("state_process_std", c.ekf.state_process_std),
                        ("state_limits", c.nmpc.state_limits)):
        unknown = set(table) - set(model.state_names)
        if unknown:
            raise ConfigError(f"{name} names unknown state(s): {', '.join(sorted(unknown))}")
    check_domain(model, c.scenario.x0, c.scenario.u0)
    check_filter_tables(c.ekf.filter_noise, c.ekf.filter_initial_std, model)
    if c.ekf.filter == "position" and spec.unmeasured:
        raise ConfigError(f"[ekf] filter = 'position' needs every state but the position "
                          f"measured directly; no output measures "
                          f"{', '.join(spec.unmeasured)} (use filter = 'full')")
    velocity = spec.target_velocity
    missing = [v for v in velocity if v not in model.parameter_names]
    if missing or model.position is None:
        raise ConfigError(f"model {model.name!r} is not a relative-position tracker "
                          f"(needs position states and parameters {', '.join(velocity)})")


def _build_key(c: Settings, spec: PlantSpec | None = None) -> str:
    """What the built functions and the filter's layout (obsanalysis.runtime.sensors: noise, P0)
    depend on: everything but the run's own values (alpha, seed, initial state, target,
    duration)."""
    s, d = c.to_dict(), c.scenario
    nmpc = {k: v for k, v in s["nmpc"].items() if k != "alpha"}
    return json.dumps([d.model, d.model_options, d.range_std, d.state_std, d.est_init_std,
                       d.initial_std, nmpc, s["ekf"], s["estimator"], c.simulation.dt,
                       c.simulation.plant_substeps,
                       (plant(d.model) if spec is None else spec).source], sort_keys=True)


def rate_bounds(c: Settings, model) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` rate bounds per second: the model's ``input_rate_limits`` (which
    may be asymmetric) within ``[-du_max, du_max]``."""
    du = np.asarray(c.nmpc.du_max, float)
    rl = [model.input_rate_limits.get(n, (-np.inf, np.inf)) for n in model.input_names]
    lo = np.maximum(np.array([r[0] for r in rl], float), -du)
    hi = np.minimum(np.array([r[1] for r in rl], float), du)
    return lo, hi


def build(run: Run) -> Built:
    """Build (or reuse) the CasADi functions, filter and NLP for this run."""
    c, model, spec = run.settings, run.model, run.plant
    key = _build_key(c, spec)
    if key in _BUILT:
        b = _BUILT[key]
        b.nmpc.reset()
        return b
    used = len(nmpc_cache.USED)
    mf = model_functions(model)
    mfm = model_functions(run.measurement)
    x, p = ca.SX.sym("x", mf.nx), ca.SX.sym("p", mf.np)
    h_range = ca.Function("h_range", [x, p], [mfm.h(x, p)[model.range_output]], ["x", "p"],
                          ["range"])
    F_pred = rk4_step(mf.f, c.simulation.dt, c.ekf.predict_substeps, "F_pred")
    F_plant = rk4_step(mf.f, c.simulation.dt, c.simulation.plant_substeps, "F_plant")
    sens = sensors(c.ekf.filter, model, mf, h_range, c, spec)
    ekf = ekf_functions(F_pred, sens.h, sens.est, model.position,
                        angles=sens.angles if _WRAP_INNOVATIONS else ())
    Q, R = sens.Q, sens.R
    estimator = estimator_functions(c.estimator, ekf, F_pred, sens.h, sens.est, Q,
                                    model.position, ekf.angles)
    vel_idx = tuple(mf.parameter_names.index(v) for v in spec.target_velocity)
    fixed_p = np.asarray(mf.p_default, float).copy()
    fixed_p[list(vel_idx)] = np.nan  # the target velocity is set per stage
    n = c.nmpc
    info = None
    if n.metric_form == "information" and n.metric != "O3":  # O3 already sees the filter
        std = np.sqrt(np.diag(R))
        order, _ = information_order(mf.f, sens.h, mf.nx, mf.nu, mf.np, std,
                                     model.position, sens.est, mf.p_default)
        info = information_metrics(mf.f, sens.h, mf.nx, mf.nu, mf.np, std, model.position,
                                   sens.est, order)
    costs = stage_costs(c, model)
    du_lo, du_hi = rate_bounds(c, model)
    nmpc = NMPC(F_pred, mf, n.metric, c.N, c.simulation.dt, n.u_min, n.u_max, du_hi,
                ekf=ekf, Q=Q, R=R, max_iter=n.max_iter, tol=n.tol, solver=n.solver,
                fixed_p=fixed_p, timeout=n.solver_timeout, time_limit=n.solve_time_limit,
                h=sens.h, info=info, normalise=n.normalise,
                prior=n.gramian_prior, costs=costs if costs.active else None,
                du_min=du_lo, F_dt=rk4_step_dt(mf.f, c.ekf.predict_substeps))
    if nmpc.note:  # auto left its usual pick (a long horizon): said once per build
        print(f"note: {nmpc.note}", file=sys.stderr, flush=True)
    b = Built(mf, F_pred, F_plant, sens, ekf, nmpc, model, vel_idx, estimator)
    _BUILT[key] = b
    nmpc_cache.record_build(key + __version__, nmpc_cache.USED[used:])
    return b


def build_ready(config: Settings) -> bool:
    """Whether building ``config``'s run compiles nothing: a build of the same key was
    recorded and its libraries are cached (:func:`obsanalysis.nmpc.cache.build_ready`)."""
    run = resolve(config)
    return nmpc_cache.build_ready(_build_key(run.settings, run.plant) + __version__)


def run_task(task: tuple) -> object:
    """The worker of a study: ``("build", config)`` is :func:`prebuild`, ``("run",
    config)`` :func:`simulate` and ``("batch", configs)`` :func:`simulate_batch`, whose
    failed runs come back as the line ``"ErrorType: message"`` in their place (the
    executor's own form of a run's error)."""
    kind, config = task
    if kind == "build":
        return prebuild(config)
    if kind == "batch":
        return [r if isinstance(r, tuple) else f"{type(r).__name__}: {r}"
                for r in simulate_batch(config)]
    return simulate(config)


def prebuild(config: Settings) -> dict:
    """Build ``config``'s functions, filter and NMPC (compiling its solver libraries into
    the cache) without running it: the worker of a study's build phase
    (:mod:`obsanalysis.study.builds`). Returns ``{"solver", "compiled", "seconds"}``:
    the primary solver and the libraries this call compiled."""
    t0 = time.perf_counter()
    mark = len(nmpc_cache.BUILDS)
    b = build(resolve(config))
    return {"solver": b.nmpc.solver_name, "compiled": nmpc_cache.BUILDS[mark:],
            "seconds": time.perf_counter() - t0}


def stage_costs(c: Settings, model) -> StageCosts:
    """The run's :class:`~obsanalysis.nmpc.problem.StageCosts` from ``[nmpc]``: state
    limits by state index (an infinite bound is none), keep-out distance, weights."""
    n, names = c.nmpc, model.state_names
    limits = []
    for k, (lo, hi) in n.state_limits.items():
        lo = None if lo is None or lo == -np.inf else float(lo)
        hi = None if hi is None or hi == np.inf else float(hi)
        limits.append((names.index(k), lo, hi))
    return StageCosts(tuple(limits), n.min_range, n.effort_weight, n.terminal_weight,
                      n.constraint_penalty)


def _constraint_record(costs: StageCosts, X: np.ndarray, names, position) -> dict:
    """The largest violation of each state limit and of the keep-out distance over the
    true states of a run (0 where it held), and the largest of all."""
    per = {}
    for i, lo, hi in costs.limits:
        v = np.zeros(len(X))
        if lo is not None:
            v = np.maximum(v, lo - X[:, i])
        if hi is not None:
            v = np.maximum(v, X[:, i] - hi)
        per[names[i]] = float(v.max())
    if costs.min_range > 0:
        r = np.linalg.norm(X[:, list(position[:2])], axis=1)
        per["min_range"] = float(np.maximum(costs.min_range - r, 0).max())
    return {"max_violation": max(per.values(), default=0.0), "violations": per,
            "penalty": costs.rho if per else None}


def _stats(values) -> dict:
    v = np.asarray(values, float)
    return {"max": float(v.max()), "mean": float(v.mean()), "min": float(v.min()),
            "final": float(v[-1])}


def simulate(config: Settings | Run) -> tuple[dict, dict]:
    """Run one closed loop; returns ``(summary, arrays)`` (docs/CONTRACTS.md).

    ``config``: the settings, or their :class:`Run` if already resolved
    (:func:`resolve`). Runs that :func:`compiled_step.supports` takes run the compiled
    step (:mod:`.compiled_step`); the others the Python loop (:func:`_loop`), which yields
    its NMPC solves to :func:`watchdog.drive`: it bounds each by
    ``nmpc.solve_time_limit`` (a step past it is solved again by IPOPT and counted in
    ``killed``).

    ``compile_time_s`` is what building this run compiled (the C libraries the compile
    cache lacked; 0 when the build was cached or reused) and ``wall_time_s`` the run's
    time without it.
    """
    wall0 = time.perf_counter()
    run = config if isinstance(config, Run) else resolve(config)
    waited = time.perf_counter()
    with _RUNNING:  # one run at a time per process, whichever thread asks (_RUNNING)
        wall0 += time.perf_counter() - waited  # its wall time leaves out the wait for a turn
        b, compile_s = _build_timed(run)
        if COMPILED_STEP and compiled_step.supports(run, b):
            (summary, arrays), = _lockstep([run], b)
        else:
            try:
                summary, arrays = drive(_loop(run, b), lambda req: b.nmpc.solve(**req),
                                        b.nmpc.rescue, run.settings.nmpc.solve_time_limit)
            finally:
                if b.nmpc.abandoned:  # its solver may still be held by an abandoned thread
                    _BUILT.pop(_build_key(run.settings, run.plant), None)
            summary["solver"]["abandoned_threads"] = int(b.nmpc.abandoned)
            # after a time limit too
            summary["solver"]["auto_decision"] = b.nmpc.auto_decision()
    summary["compile_time_s"] = compile_s
    summary["wall_time_s"] = max(0.0, time.perf_counter() - wall0 - compile_s)
    return summary, arrays


def _build_timed(run: Run) -> tuple[Built, float]:
    """:func:`build` of ``run`` and the seconds it compiled (0 when the build was
    reused: the process built it before)."""
    fresh = _build_key(run.settings, run.plant) not in _BUILT
    b = build(run)
    return b, float(b.nmpc.compile_time_s) if fresh else 0.0


def _lockstep(runs: list, b: Built) -> list:
    """``(summary, arrays)`` of each of ``runs`` (one build, the same steps) driven
    together by the compiled step; a run whose summary cannot be made (the plant or the
    filter left the finite numbers) has the exception in its place."""
    setups = [_Setup(r, b) for r in runs]
    m, sens = runs[0].model, b.sensors
    traces = [Trace(su.K, m.n, m.m, len(sens.est), len(sens.other), len(sens.names))
              for su in setups]
    nmpcs = compiled_step.run(runs, b, setups, traces)
    out = []
    for r, su, tr, nm in zip(runs, setups, traces, nmpcs):
        try:
            summary, arrays = summarise(r, b, su, tr, describe(r.settings.estimator, None), nm)
        except SolverError as e:
            out.append(e)
            continue
        summary["solver"]["abandoned_threads"] = 0  # no watchdog: nothing to abandon
        out.append((summary, arrays))
    if len(runs) == 1 and isinstance(out[0], Exception):
        raise out[0]
    return out


def simulate_batch(configs: list) -> list:
    """Run ``configs`` in lockstep where they share a build and a number of steps and the
    compiled step takes them (a batch of a study or sweep, :mod:`obsanalysis.study`);
    any other run of them alone. Returns, per config, ``(summary, arrays)`` exactly as
    :func:`simulate` returns it (but for the timings: ``wall_time_s`` is the batch's wall
    time shared equally), or the exception that :func:`simulate` raises for it."""
    out: list = [None] * len(configs)
    groups: dict = {}
    for i, c in enumerate(configs):
        try:
            run = c if isinstance(c, Run) else resolve(c)
        except Exception as e:  # noqa: BLE001 - recorded per run, the batch goes on
            out[i] = e
            continue
        groups.setdefault((_build_key(run.settings, run.plant), run.settings.steps),
                          []).append((i, run))
    for members in groups.values():
        t0 = time.perf_counter()
        with _RUNNING:
            b, compile_s = _build_timed(members[0][1])
            batch = len(members) > 1 and COMPILED_STEP and all(
                compiled_step.supports(r, b) for _, r in members)
            results = _lockstep([r for _, r in members], b) if batch else None
        if results is None:
            for i, r in members:
                try:
                    out[i] = simulate(r)
                except Exception as e:  # noqa: BLE001 - recorded per run
                    out[i] = e
                    continue
                # the build above compiled what the first run would have: it is its time
                out[i][0]["compile_time_s"] += compile_s
                compile_s = 0.0
            continue
        wall = max(0.0, time.perf_counter() - t0 - compile_s) / len(members)
        for j, ((i, _), res) in enumerate(zip(members, results)):
            if isinstance(res, tuple):
                res[0]["compile_time_s"] = compile_s if j == 0 else 0.0
                res[0]["wall_time_s"] = wall
            out[i] = res
    return out


class _Setup:
    """What both loops draw up front from a run: the noise (a fixed order, so it depends
    on the seed only), the initial state and estimate, the target and the parameters per
    step and stage."""

    def __init__(self, run: Run, b: Built):
        c, model, sens, sc = run.settings, run.model, b.sensors, run.settings.scenario
        pos = list(model.position)
        self.K, self.N, dt = K, N, dt = c.steps, c.N, c.simulation.dt
        self.target = target = Target(sc.target, sc.target_speed, sc.target_radius)
        self.p_default = p_default = np.asarray(b.mf.p_default, float)
        std = np.array([0.0 if i in pos else sc.state_std.get(s, 0.0)
                        for i, s in enumerate(model.state_names)])
        z0_err, self.noise_y, self.noise_o = sens.noise(
            np.random.default_rng(sc.seed), K, sc.range_std, std, pos, sc.est_init_std)
        x = np.asarray(sc.x0, float)
        if sc.x0_spread > 0:  # its own stream, so the noise sequence stays that of the seed
            x[pos] += np.random.default_rng([sc.seed, 1]).uniform(-sc.x0_spread,
                                                                  sc.x0_spread, len(pos))
        self.x0, self.z0 = x, x[list(sens.est)] + z0_err
        self.t = t = np.arange(K + 1) * dt
        self.tgt = target.position(t)
        vel = list(b.vel_idx)
        self.p_plant = p_default.copy()  # the plant integrates absolute coordinates
        self.p_plant[vel] = 0.0
        # the filter's prediction over step k: the target's mean velocity over it; the
        # NMPC's stages: the mean velocity over each of its N steps (static: zero)
        self.p_pred = np.repeat(p_default[None, :], max(K, 1), axis=0)
        self.p_stage = np.repeat(p_default[None, :, None], max(K, 1), axis=0).repeat(N, 2)
        self.p_pred[:, vel], self.p_stage[:, vel, :] = 0.0, 0.0
        if target.kind != "static":
            for k in range(K):
                self.p_pred[k, vel] = target.mean_velocity(t[k], dt)
                self.p_stage[k][vel] = target.mean_velocity(t[k] + dt * np.arange(N), dt).T


def _loop(run: Run, b: Built):
    """The time loop as a generator: yields each NMPC solve's keywords, receives its
    :class:`~obsanalysis.nmpc.SolveResult`, returns ``(summary, arrays)``. Runs every
    configuration (any estimator, plant hook or supervisor, and solvers that need the
    watchdog); :mod:`.compiled_step` runs the common ones faster, with the same numbers."""
    c, model = run.settings, run.model
    pos, sens = list(model.position), b.sensors
    est, other = list(sens.est), list(sens.other)
    su = _Setup(run, b)
    K, p_default = su.K, su.p_default
    x = su.x0.copy()
    filt = make_estimator(c.estimator, b.estimator, b.ekf, su.z0, sens.P0, sens.Q, sens.R)
    h, F_plant = FastFunction(sens.h), FastFunction(b.F_plant)  # this run's own buffers
    hook = run.plant.post_step
    supervisor = _supervisor(c, run.plant)
    tr = Trace(K, model.n, model.m, len(est), len(other), len(sens.names))
    ang, ang_o = list(sens.angles), [k for k, i in enumerate(other) if i in sens.angle_states]
    u_prev = np.asarray(c.scenario.u0, float)
    healthy = True
    for k in range(K + 1):
        y = h(x, p_default)[0].ravel() + su.noise_y[k]
        xo = x[other] + su.noise_o[k]
        if ang:  # an angle sensor reads in (-pi, pi]
            y[ang] = wrap_angle(y[ang])
        if ang_o:
            xo[ang_o] = wrap_angle(xo[ang_o])
        if healthy:
            tr.updated[k] = True
            tr.z_prior[k] = filt.z
            t0 = time.perf_counter()
            nu, _ = filt.update(xo, y, p_default)
            tr.estimator_ms[k] += 1e3 * (time.perf_counter() - t0)
            if getattr(filt, "y_pred", None) is not None:  # the UKF's sigma-point mean
                if tr.y_pred is None:
                    tr.y_pred = np.full_like(tr.y, np.nan)
                tr.y_pred[k] = filt.y_pred
            tr.estimator_ok[k] = getattr(filt, "status", "converged") == "converged"
            tr.innovations[k] = nu
            healthy = filt.healthy
        tr.x[k], tr.y[k], tr.xo[k], tr.z[k], tr.P[k] = x, y, xo, filt.z, filt.P
        tr.healthy[k] = healthy
        if k == K:
            break
        x_hat = x.copy()
        x_hat[est] = filt.z
        x_hat[other] = xo
        lo = hi = None
        if supervisor is not None:
            lo, hi = supervisor.bounds(su.t[k], x_hat, u_prev)
        res = yield {"x0": x_hat, "u_prev": u_prev, "alpha": c.nmpc.alpha,
                     "p_stage": su.p_stage[k], "P0": filt.P, "u_lo": lo, "u_hi": hi}
        du_lo, du = b.nmpc.du_lo, b.nmpc.du  # per step (asymmetric rate limits too)
        u = np.clip(np.clip(res.u, u_prev + du_lo, u_prev + du), c.nmpc.u_min, c.nmpc.u_max)
        if lo is not None:  # the supervisor's bounds, as far as the rate bounds allow
            u = np.clip(u, np.minimum(lo, u_prev + du), np.maximum(hi, u_prev + du_lo))
        tr.u[k], tr.solve_ms[k], tr.solver_ok[k], tr.iterations[k] = \
            u, res.solve_ms, res.ok, res.iterations
        tr.retried[k], tr.killed[k], tr.ran[k] = res.retried, res.killed, res.solver
        # plant, in absolute coordinates
        xa = x.copy()
        xa[pos] += su.tgt[k]
        xa = F_plant(xa, u, su.p_plant)[0].ravel()
        if hook is not None:
            xa = hook(xa)
        xa[pos] -= su.tgt[k + 1]
        x = xa
        if healthy:
            t0 = time.perf_counter()
            filt.predict(xo, u, su.p_pred[k])
            tr.estimator_ms[k] += 1e3 * (time.perf_counter() - t0)
            healthy = filt.healthy
        u_prev = u
    return summarise(run, b, su, tr, describe(c.estimator, filt))


def summarise(run: Run, b: Built, su: _Setup, tr: Trace, estimator: dict,
              nmpc=None) -> tuple[dict, dict]:
    """``(summary, arrays)`` of a run from its :class:`~.trace.Trace` (either loop's);
    ``nmpc`` the run's controller when it is not ``b``'s own (a run of a batch)."""
    c, model, mf, sens = run.settings, run.model, b.mf, b.sensors
    nm = b.nmpc if nmpc is None else nmpc
    pos, est, K, t = list(model.position), list(sens.est), su.K, su.t
    healthy = bool(tr.healthy[-1])
    rec = tr.records(sens, b.ekf.position, model.position, su.p_default, list(sens.angles))
    X, Z, U = tr.x, rec["pos_est"], tr.u
    nees_k = rec["nees"]
    est_err = np.linalg.norm(X[:, pos] - Z, axis=1)
    track_err = np.linalg.norm(X[:, pos], axis=1)
    if not (np.all(np.isfinite(est_err)) and np.all(np.isfinite(track_err))):
        k = int(np.argmin(np.isfinite(est_err) & np.isfinite(track_err)))
        raise SolverError(f"the plant or the filter left the finite numbers at t = "
                          f"{t[k]:g} s ({c.label})")
    U_ext = np.vstack([U, U[-1:]]) if K else np.tile(c.scenario.u0, (1, 1))
    Pm = np.repeat(su.p_default[:, None], K + 1, axis=1)
    met = np.asarray(mf.metrics.map(K + 1)(X.T, U_ext.T, Pm))
    inconsistent, t_inc = _divergence(nees_k, c.divergence.nees_bound, c.divergence.window, t)
    diverged, t_div = _divergence(np.where(est_err > c.divergence.error, nees_k, 0.0),
                                  c.divergence.nees_bound, c.divergence.window, t)
    if not healthy:
        diverged, t_div = True, t_div if t_div is not None else float(t[-1])
    solve_ms, solver_ok, ran = tr.solve_ms, tr.solver_ok, tr.ran
    summary = {
        "schema_version": SCHEMA_VERSION,
        "package_version": __version__,
        "key": run.key,  # of the requested config: the cache looks it up
        "config": {**c.to_dict(), "target_trajectory": su.target.describe(),
                   "state_names": model.state_names, "input_names": model.input_names,
                   "assumptions": ASSUMPTIONS},
        "estimation_error": _pick(_stats(est_err), "max", "mean", "final"),
        "estimation_error_by_state": _error_stats(X, rec["x_est"], est, model.state_names,
                                                  sens.angle_states),
        "tracking_error": _pick(_stats(track_err), "min", "mean", "final"),
        "solver": {"name": nm.solver_name, "requested": c.nmpc.solver,
                   "median_ms": float(np.median(solve_ms)) if K else 0.0,
                   "p95_ms": float(np.percentile(solve_ms, 95)) if K else 0.0,
                   "failures": int((~solver_ok).sum()),
                   # steps where the fast solver failed and IPOPT solved instead; of
                   # them, those stopped at the time limit (config solver_timeout)
                   "retries": int(tr.retried.sum()), "killed": int(tr.killed.sum()),
                   "mean_iterations": float(tr.iterations.mean()) if K else 0.0,
                   "n_solves": int(K),
                   # which attempt's plan was applied (nmpc.controller), steps per name
                   "ran": {str(n): int(m) for n, m in zip(*np.unique(ran, return_counts=True))},
                   "failures_per_1000": float(1000 * (~solver_ok).mean()) if K else 0.0,
                   # "auto" only: its primary kept or switched to IPOPT, and why
                   "auto_decision": nm.auto_decision(),
                   # why auto left its usual pick (a long horizon); only then
                   **({"note": nm.note} if nm.note else {})},
        "constraints": _constraint_record(stage_costs(c, model), X, model.state_names,
                                          model.position),
        "cost": {"metric_form": c.nmpc.metric_form, "normalise": c.nmpc.normalise,
                 "gramian_prior": c.nmpc.gramian_prior if c.nmpc.metric == "O4" else None,
                 # (s_T, s_O) of the first plan: the cost is alpha T/s_T + (1-alpha) O/s_O
                 "scales": None if nm.scales is None else list(nm.scales)},
        # the estimator that ran ([estimator] kind), its cost per step and, for the MHE,
        # its solves and EKF fallbacks; the "ekf" entry below is that estimator's record
        "estimator": {**estimator, **_timing(tr.estimator_ms)},
        "ekf": {"filter": sens.kind, "states": [model.state_names[i] for i in est],
                "fused": list(sens.names),
                "diverged": bool(diverged), "divergence_time": t_div,
                "inconsistent": bool(inconsistent), "inconsistency_time": t_inc,
                "filter_failed": not healthy,
                "nees_mean": float(np.mean(nees_k[np.isfinite(nees_k)])) if healthy else None,
                "nees_max": float(np.max(nees_k)) if healthy else None,
                "nees_bound": c.divergence.nees_bound,
                "fraction_above_bound": float(np.mean(nees_k > c.divergence.nees_bound)),
                "consistency": _consistency(nees_k, len(pos), c.divergence.nees_bound),
                **_ekf_record(sens, rec["nees_full"], healthy)},
        "compile_time_s": 0.0,  # set by simulate
        "wall_time_s": 0.0,  # set by simulate
    }
    arrays = {
        "t": t, "x_true": X, "x_est": rec["x_est"], "P": rec["P"], "pos_est": Z,
        "P_pos": rec["P_pos"], "y": tr.y, "y_pred": rec["y_pred"],
        "innovations": tr.innovations, "nees_full": rec["nees_full"], "u": U,
        "target": su.tgt, "tracker": X[:, pos] + su.tgt, "est_error": est_err,
        "track_error": track_err, "O1": met[0], "O2": met[1], "sigma_min": met[2],
        "nees": nees_k, "innovation": rec["innovation"],
        "u_lo": np.asarray(c.nmpc.u_min), "u_hi": np.asarray(c.nmpc.u_max),
        "solve_ms": solve_ms, "solver_ok": solver_ok, "solver_ran": ran,
        "estimator_ms": tr.estimator_ms, "estimator_ok": tr.estimator_ok,
    }
    return summary, arrays


def _error_stats(X, x_est, est, names, angle_states) -> dict:
    """``{state: {max, mean, final, rms}}`` of the absolute estimation error of every
    estimated state (angle states: wrapped to (-pi, pi] first)."""
    out = {}
    for i in est:
        e = X[:, i] - x_est[:, i]
        if i in angle_states:
            e = wrap_angle(e)
        a = np.abs(e)
        out[names[i]] = {"max": float(a.max()), "mean": float(a.mean()),
                         "final": float(a[-1]), "rms": float(np.sqrt(np.mean(e**2)))}
    return out


def _ekf_record(sens, nees_full, healthy) -> dict:
    """The summary's ``ekf`` entries about the full estimate and the noise model."""
    v = nees_full[np.isfinite(nees_full)]
    return {"angles": [sens.names[i] for i in sens.angles],
            "nees_full_dof": len(sens.est),
            "nees_full_mean": float(v.mean()) if healthy and v.size else None,
            "noise_model": sens.noise_model}


def _timing(ms) -> dict:
    """Median, 95th percentile and mean of the estimator's milliseconds per step
    (update and prediction); None where it was not timed apart (the compiled step)."""
    v = np.asarray(ms, float)
    if not np.isfinite(v).all():
        return {"median_ms": None, "p95_ms": None, "mean_ms": None}
    return {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)),
            "mean_ms": float(v.mean())}


def _pick(d: dict, *keys) -> dict:
    return {k: d[k] for k in keys}


def _consistency(nees_k, dof: int, bound: float) -> dict | None:
    """The filter's consistency over the run: the NEES against its chi-square band.

    Per step, the two-sided 95 % band of a chi-square with ``dof`` degrees of freedom
    (the position NEES: ``dof = 2``, an exponential: ``[-2 ln 0.975, -2 ln 0.025]``) and
    the fractions of the steps below, inside and above it; the ANEES (the run's mean NEES)
    against the 95 % band of a mean of ``K + 1`` independent such NEES (Wilson-Hilferty;
    the steps are correlated, so the band is narrower than the truth). ``verdict`` is
    ``conservative`` (ANEES below its band: the covariance overstates the error),
    ``consistent`` or ``optimistic``; ``flag_scale = sqrt(dof / ANEES)`` is the factor by
    which an error must exceed a consistent filter's for the NEES-based flags
    (``diverged``, ``inconsistent``: NEES above ``nees_bound``) to fire alike.
    """
    from statistics import NormalDist

    v = np.asarray(nees_k, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None

    def chi2(q, k):  # Wilson-Hilferty; exact for k = 2 (an exponential with mean 2)
        if k == 2:
            return -2.0 * np.log1p(-q)
        z = NormalDist().inv_cdf(q)
        return k * (1 - 2 / (9 * k) + z * np.sqrt(2 / (9 * k))) ** 3

    lo, hi = float(chi2(0.025, dof)), float(chi2(0.975, dof))
    n, anees = v.size, float(v.mean())
    alo, ahi = float(chi2(0.025, dof * n)) / n, float(chi2(0.975, dof * n)) / n
    return {"dof": int(dof), "band95": [lo, hi], "below": float(np.mean(v < lo)),
            "inside": float(np.mean((v >= lo) & (v <= hi))), "above": float(np.mean(v > hi)),
            "anees": anees, "anees_band95": [alo, ahi],
            "verdict": "conservative" if anees < alo else "optimistic" if anees > ahi
            else "consistent",
            "flag_scale": float(np.sqrt(dof / anees)) if anees > 0 else None,
            "nees_bound": float(bound)}


def _divergence(nees_k, bound, window, t):
    """First time the NEES stays above its chi-square bound for ``window`` steps.

    Used twice: "inconsistent" (the covariance understates the error) on the NEES alone,
    and "diverged" where, in addition, the error exceeds ``divergence_error`` metres.
    """
    run = 0
    for k, v in enumerate(nees_k):
        run = run + 1 if v > bound else 0
        if run >= window:
            return True, float(t[k - window + 1])
    return False, None
