"""The NMPC controller: problem (4) built once, solved every control step.

:class:`NMPC` holds the problem (:mod:`.problem`), its single-shooting NLP
(:mod:`.transcriptions`), the robust IPOPT solver and the primary solver of the
configuration (:mod:`.presets`). Each :meth:`NMPC.solve` makes an ordered list of
attempts, from the same warm start (the shifted previous plan and multipliers):

1. the primary solver;
2. with the compiled SQP (``sqp``, ``sqp-stages``): the same SQP resumed from where an
   unaccepted solve stopped (:class:`~.solvers.sqp.Resumed`);
3. IPOPT (when the primary is another solver);
4. the shifted previous plan, clipped to the bounds (never fails).

The step's :class:`SolveResult` names the attempt that produced its input (``solver``);
the closed loop counts them per run. With ``solver = "auto"`` the primary solver is
judged on the first :data:`~.presets.AUTO_WINDOW` solves of every run
(:func:`.presets.auto_rule`): one that handed most of them to IPOPT is dropped for the rest
of the run (:meth:`NMPC.auto_decision` says what was decided and why); the next run
(:meth:`NMPC.reset`) starts with it again, so a run's numbers depend on its configuration
only. Building the primary solver announces and times its compiles
(:func:`.cache.building`; :attr:`NMPC.compile_time_s`). Solvers are not thread-safe
(IPOPT with MUMPS): run closed loops in processes.
"""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..codegen import ModelFunctions
from ..errors import ConfigError
from ..runtime.ekf import EKFFunctions
from ..runtime.fastcall import FastFunction
from ..settings import SOLVERS
from . import presets, solvers
from .cache import building
from .isolated import SolverTimeout
from .problem import Problem
from .solvers import ipopt as ipopt_solvers
from .solvers.sqp import Resumed, SQPSolver
from .transcriptions import cost_terms, single_shooting
from .watchdog import Abandoned

DEFAULT_SOLVER = "auto"
DEFER_IPOPT_LIMIT_S = 10.0
"""The robust IPOPT is built on first use only with a solve time limit of at least this
(the default is 20 s): its build (1.5 s for the fish on a quiet machine, several under
load) then counts into the first solve handed to it without passing the watchdog's
deadline. A shorter limit builds it with the controller."""
SHIFTED_PLAN = "shifted-plan"
"""The name of the last attempt (no solver: the previous plan shifted and clipped)."""
RESUMED = "sqp-resumed"
"""The name of the compiled SQP's second attempt (:class:`~.solvers.sqp.Resumed`)."""


@dataclass
class SolveResult:
    """One NMPC solve: the input to apply, the plan, and how the solvers fared."""

    u: np.ndarray
    plan: np.ndarray
    ok: bool
    iterations: int
    solve_ms: float
    status: str
    retried: bool = False  # the primary solver failed and IPOPT was tried
    killed: bool = False  # ... because the primary solve was stopped at its time limit
    solver: str = ""  # the attempt whose plan is applied (SHIFTED_PLAN if none succeeded)


class NMPC:
    """Problem (4) with its solvers; :meth:`solve` per control step.

    Parameters
    ----------
    F : casadi.Function
        Prediction step ``F(x, u, p)``.
    mf : ModelFunctions
        The model's functions.
    metric : str
        O1, O2, O3 or O4 (eq. 14; O3 the planned trace of P, O4 the Gramian).
    N, dt : int, float
        Horizon (steps) and control step (s).
    u_lo, u_hi, du_max : array_like
        Input bounds and rate bounds (per second): ``|du/dt| <= du_max``.
    du_min : array_like, optional
        The lower rate bound (per second, at most 0) where it is not ``-du_max``
        (asymmetric ``input_rate_limits``).
    F_dt : casadi.Function, optional
        ``F`` with the step length as its last parameter, ``F_dt(x, u, [p; dt]) = F(x, u,
        p)`` (:func:`obsanalysis.runtime.dynamics.rk4_step_dt`): code generated for the
        dynamics then serves every ``dt`` (:class:`~.problem.Problem` ``step``).
    ekf, Q, R, h
        For O3 (planned covariance) and O4 (Gramian of ``h``).
    max_iter, tol : int, float
        IPOPT's and FATROP's iteration limit and tolerance.
    solver : str
        A name of :data:`obsanalysis.nmpc.presets.SOLVER_NAMES`.
    fixed_p : array_like, optional
        Model parameters constant over the run (NaN: set per stage); the staged
        FATROP folds them into its compiled functions.
    timeout : float, optional
        ``fatrop-stages`` only: each solve in a child process killed past it.
    time_limit : float, optional
        IPOPT's wall-time limit (and the watchdog's, :mod:`obsanalysis.nmpc.watchdog`).
    info : casadi.Function, optional
        The information form's metrics (``[nmpc] metric_form = "information"``,
        :class:`~obsanalysis.nmpc.problem.Problem`).
    normalise : {"none", "first_plan", "each_plan"}
        Divide each term of the cost by its scale (:meth:`normalisation`): on the simple
        plans of the first step of a run, or on each step's warm start.
    prior : {"none", "filter"}
        O4's Gramian from zero over the plan, or from the filter's information.
    costs : StageCosts, optional
        Soft state limits, keep-out distance, effort and terminal weights
        (:class:`~obsanalysis.nmpc.problem.StageCosts`).
    """

    def __init__(self, F: ca.Function, mf: ModelFunctions, metric: str, N: int, dt: float,
                 u_lo, u_hi, du_max, ekf: EKFFunctions | None = None, Q=None, R=None,
                 max_iter: int = 100, tol: float = 1e-6, solver: str = DEFAULT_SOLVER,
                 fixed_p=None, timeout: float | None = None, time_limit: float | None = None,
                 h=None, info=None, normalise: str = "none", prior: str = "none",
                 costs=None, du_min=None, F_dt: ca.Function | None = None):
        if solver not in SOLVERS:
            raise ConfigError(f"unknown NMPC solver {solver!r}: choose {', '.join(SOLVERS)}")
        kinds = presets.primary(solver, metric, mf.nx, isolated=timeout is not None, N=N,
                                nu=mf.nu)
        if costs is not None and costs.terminal > 0:  # a last-stage term: single shooting
            if solver not in ("auto", "ipopt"):
                raise ConfigError(f"terminal_weight is solved by 'ipopt' (single shooting), "
                                  f"not {solver!r}", param="terminal_weight")
            kinds = ["ipopt"]
        if metric == "O4" and h is None:
            raise ConfigError("metric O4 needs the measurement function h")
        self.nx, self.nu, self.np, self.N, self.dt = mf.nx, mf.nu, mf.np, N, dt
        self.fixed_p = None if fixed_p is None else np.asarray(fixed_p, float)
        self.metric = metric
        self.u_lo, self.u_hi = np.asarray(u_lo, float), np.asarray(u_hi, float)
        self.du = np.asarray(du_max, float) * dt
        # the lower rate bound (at most 0): -du_max unless asymmetric rate limits say more
        self.du_lo = -self.du if du_min is None else np.asarray(du_min, float) * dt
        self.problem = Problem(F, mf, metric, N, self.du, ekf, Q, R, h, info,
                               normalise != "none", prior, costs, du_lo=self.du_lo,
                               step=None if F_dt is None else (F_dt, float(dt)))
        self.layout = self.problem.layout
        nlp = single_shooting(self.problem)
        self._terms = None  # (U, p) -> (T, O), the two terms alone (without the limits)
        if normalise != "none":
            self._terms = cost_terms(dataclasses.replace(self.problem, costs=None))
        self._mapped = (None, None)  # (n, _terms mapped over n plans)
        self.scales = None  # (s_T, s_O) of this run's first plan (normalise)
        self.rescale = normalise == "each_plan"
        opts = ipopt_solvers.options(max_iter, tol, time_limit)
        self.time_limit = time_limit
        self._ipopt_build = (nlp, opts)  # the single-shooting NLP (reference solves, tests)
        # a long horizon (presets.past_budget): the IPOPT retry on the stage-ordered NLP,
        # whose build is linear in the stages (single shooting's Hessian is not)
        long = presets.past_budget(N, mf.nu) and kinds[0] != "ipopt"
        self.ipopt_single_shooting = not long  # the retry (else FATROP's stage-ordered NLP)
        self.note = None  # why "auto" left its usual pick (long horizons), else None
        if long and solver == "auto":
            self.note = presets.budget_note(N, mf.nu, kinds[0])
        if long:
            from .solvers.fatrop import FatropSolver
            from .transcriptions import MultipleShooting

            ms = MultipleShooting(self.problem)
            self._make_ipopt = lambda: FatropSolver(ms, max_iter, tol, ipopt=opts)
        else:
            self._make_ipopt = lambda: ipopt_solvers.make(nlp, opts)
        # IPOPT is built when first asked for (1.5 s for the fish's expanded rollout, and
        # most runs never hand it a solve), unless the watchdog's limit is too short to
        # cover its build inside a solve (then it is built here; see DEFER_IPOPT_LIMIT_S)
        # or the retry is IPOPT on a long horizon's stage-ordered NLP (its expansion grows
        # with the stages, up to the documented 200)
        self._ipopt_cell = [None]  # shared with fork()'s copies: built once for a batch
        if kinds[0] == "ipopt" or long or (time_limit is not None
                                           and time_limit < DEFER_IPOPT_LIMIT_S):
            self._ipopt_cell[0] = self._make_ipopt()
        self._lock = threading.Lock()
        self._epoch = 0  # bumped by abandon(): a late solve then changes nothing
        self.abandoned = 0
        self.solver, self.solver_name, self.compiled = None, "ipopt", False
        self.compile_time_s = 0.0  # compiling libraries the cache lacked (cache.building)
        for i, kind in enumerate(kinds):
            if kind == "ipopt":
                break
            try:
                with building(f"{mf.name} {metric}: solver {kind}, {N} stages") as rec:
                    try:
                        self.solver, self.compiled = solvers.primary(kind, solvers.Build(
                            self.problem, nlp, max_iter, tol, opts, self.fixed_p, timeout,
                            solver == "auto" and self.note is None))
                    finally:
                        self.compile_time_s += rec.seconds
                self.solver_name = kind
                break
            except ConfigError:
                if i == len(kinds) - 1 or solver != "auto":
                    raise
        if self.solver is None:  # the primary is IPOPT
            self.solver = self.ipopt
        self.auto = solver == "auto"  # only then is the primary judged on the run
        self._solves = self._handed = 0  # solves of this run; of them, primary failures
        self._decision = None  # presets.auto_rule's, once made
        self._switched_from = None  # (name, solver) the rule dropped in this run
        if timeout is not None and getattr(self.solver, "isolated", None) is None:
            able = " or ".join(repr(k) for k in presets.ISOLATED)
            raise ConfigError(f"solver_timeout needs the solver {able} (this NMPC "
                              f"uses {self.solver_name!r})")
        self.lbx, self.ubx = np.tile(self.u_lo, N), np.tile(self.u_hi, N)
        self.lbg, self.ubg = np.tile(self.du_lo, N), np.tile(self.du, N)
        self._plan = None
        self.last_args = None
        self._attempts_key, self._attempts_list = None, []
        self._fixed_key, self._fixed_val = None, None
        self._lam_x = np.zeros(self.nu * N)
        self._lam_g = np.zeros(self.nu * N)

    # -- the ordered attempts ---------------------------------------------------------------

    @property
    def ipopt(self):
        """The robust IPOPT (the retry of every other primary), built on first use."""
        return _Deferred(self._ipopt_cell, self._make_ipopt).solver()

    @ipopt.setter
    def ipopt(self, solver):
        self._ipopt_cell = [solver]  # this controller's alone (tests, benchmarks)

    @property
    def on_ipopt(self) -> bool:
        """Whether the solver in use is the robust IPOPT (never builds it)."""
        return self.solver is not None and self.solver is self._ipopt_cell[0]

    def attempts(self) -> list[tuple[str, object]]:
        """``[(name, solver), ...]`` tried in order before the shifted plan."""
        out = [(self.solver_name, self.solver)]
        if self.solver_name in ("sqp", "sqp-stages") and isinstance(self.solver, SQPSolver):
            out.append((RESUMED, Resumed(self.solver)))  # an unaccepted solve, resumed
        if not self.on_ipopt:
            out.append(("ipopt", _Deferred(self._ipopt_cell, self._make_ipopt)))
        return out

    @property
    def _fixed_block(self):
        """``(mask, values (k, N))`` of the parameters folded constant, or None; rebuilt
        only when ``fixed_p`` is replaced."""
        if self.fixed_p is None:
            return None
        if self._fixed_key is not self.fixed_p:
            const = ~np.isnan(self.fixed_p)
            self._fixed_key = self.fixed_p
            self._fixed_val = (const, np.repeat(self.fixed_p[const][:, None], self.N, 1))
        return self._fixed_val

    @property
    def _attempts(self) -> list[tuple[str, object]]:
        """:meth:`attempts`, rebuilt only when a solver was swapped (benchmarks, abandon)."""
        key = (self.solver_name, id(self.solver), id(self._ipopt_cell))
        if self._attempts_key != key:
            self._attempts_key, self._attempts_list = key, self.attempts()
        return self._attempts_list

    def abandon(self):
        """Give up on the solve in progress (past its time limit, see watchdog.py).

        The solve's thread may never return: its solver is dropped, and the rest of the
        run uses a new IPOPT instance (a CasADi Function's statistics belong to one
        memory, which the stuck call holds). ``solver_name`` then says ``ipopt``.
        """
        with self._lock:
            self._epoch += 1
            self.abandoned += 1
            if self.auto and not self.on_ipopt:
                self._decision = {
                    "picked": self.solver_name, "switched": presets.FALLBACK,
                    "why": f"the solve of step {self._solves} passed the time limit "
                           f"({self.time_limit:g} s)", "at_step": int(self._solves),
                    "window": presets.AUTO_WINDOW, "retried": int(self._handed)}
            self._ipopt_cell = [self._make_ipopt()]  # this controller's alone
            self.solver, self.solver_name = self.ipopt, "ipopt"
            self._switched_from = None  # never back to a solver a thread may hold

    def rescue(self, request: dict) -> SolveResult:
        """Solve ``request`` (the keywords of :meth:`solve`) after :meth:`abandon`, with
        the fresh IPOPT; the result says ``killed``."""
        self.abandon()
        res = self.solve(**request)
        res.retried = res.killed = True
        res.status = f"time limit {self.time_limit:g} s passed; ipopt: {res.status}"
        return res

    def auto_decision(self) -> dict | None:
        """What ``"auto"`` decided in this run about its primary solver, and why
        (:func:`.presets.auto_rule`, or :func:`.presets.auto_undecided` before it decided);
        None for an explicit solver (never switched)."""
        if not self.auto:
            return None
        if self._decision is not None:
            return dict(self._decision)
        picked = self._switched_from[0] if self._switched_from else self.solver_name
        return presets.auto_undecided(picked, self._solves, self._handed)

    def _judge(self, handed: bool) -> None:
        """Count one solve of this run for ``"auto"``'s rule; switch to IPOPT when it
        says so (called under the lock)."""
        if not self.auto or self.on_ipopt:
            return
        self._solves += 1
        self._handed += bool(handed)
        if self._decision is not None:
            return
        d = presets.auto_rule(self.solver_name, self._solves, self._handed)
        if d is None:
            return
        self._decision = d
        if "switched" in d:
            self._switched_from = (self.solver_name, self.solver)
            self.solver, self.solver_name = self.ipopt, presets.FALLBACK

    def reset(self):
        """Forget the warm start (a new run begins); solvers with a memory start anew.
        A primary solver that ``"auto"`` dropped in the last run is tried again."""
        if self._switched_from is not None:
            self.solver_name, self.solver = self._switched_from
            self._switched_from = None
        self._solves = self._handed = 0
        self._decision = None
        self._plan = None
        self.scales = None
        self._lam_x[:] = 0
        self._lam_g[:] = 0
        for _, s in self.attempts():
            if hasattr(s, "renew"):
                s.renew()
            if hasattr(s, "forget"):  # the SQP's kept Hessian is the last run's
                s.forget()

    def fork(self, inputs: dict | None = None, outputs: dict | None = None) -> NMPC:
        """This controller for one run of a batch, as :meth:`reset` leaves it: the same
        problem and solvers, the compiled SQP forked (a buffer of its own, reading its
        inputs from ``inputs`` and writing its outputs into ``outputs``,
        :meth:`~.solvers.sqp.SQPSolver.fork`), and the per-run state (warm start,
        multipliers, cost scales, ``auto``'s counts) its own."""
        other = copy.copy(self)
        if self._switched_from is not None:  # auto dropped it in the last run: back
            other.solver_name, other.solver = self._switched_from
        if isinstance(other.solver, SQPSolver):
            other.solver = other.solver.fork(inputs, outputs)
        other._lock = threading.Lock()
        other._epoch = other.abandoned = 0
        other._solves = other._handed = 0
        other._decision = other._switched_from = other._plan = other.scales = None
        other.last_args = None
        other._mapped = (None, None)  # the mapped cost terms' buffer: its own
        other._attempts_key, other._attempts_list = None, []
        other._lam_x, other._lam_g = np.zeros_like(self._lam_x), np.zeros_like(self._lam_g)
        other.lbx, other.ubx = np.tile(self.u_lo, self.N), np.tile(self.u_hi, self.N)
        return other

    def _shift(self, a: np.ndarray) -> np.ndarray:
        """A stacked plan (or its multipliers) one stage on, the last stage repeated."""
        out = np.empty_like(a)
        nu = self.nu
        out[:-nu], out[-nu:] = a[nu:], a[-nu:]
        return out

    def _tile(self, v: np.ndarray) -> np.ndarray:
        out = np.empty(self.N * self.nu)
        out.reshape(self.N, self.nu)[:] = v
        return out

    def feasible_fallback(self, u_prev) -> np.ndarray:
        """The shifted previous plan clipped to the bounds and rate bounds, stage by stage."""
        plan = (self._shift(self._plan) if self._plan is not None
                else np.tile(u_prev, self.N)).reshape(self.N, self.nu)
        prev = np.asarray(u_prev, float)
        lo, hi = self.lbx[: self.nu], self.ubx[: self.nu]
        for k in range(self.N):
            plan[k] = np.clip(np.clip(plan[k], prev + self.du_lo, prev + self.du), lo, hi)
            prev = plan[k]
        return plan

    def solve(self, x0, u_prev, alpha: float, p_stage, P0=None, u_lo=None,
              u_hi=None) -> SolveResult:
        """Solve from state ``x0`` with the applied input ``u_prev``; never raises on failure.

        ``p_stage`` is ``(np, N)``: model parameters per stage (the target velocity).
        ``u_lo``/``u_hi`` tighten the input bounds for this solve (e.g. a depth supervisor).
        """
        u_prev = np.asarray(u_prev, float)
        if not (np.isfinite(x0).all() and (P0 is None or np.isfinite(P0).all())):
            # a solver must never start from NaN (FATROP does not return from one)
            with self._lock:
                return self._fallback(u_prev, 0, 0.0,
                                      "not solved: non-finite state or covariance")
        if self._fixed_block is not None:
            const, block = self._fixed_block
            if not np.array_equal(np.asarray(p_stage, float)[const], block):
                raise ValueError("p_stage changes parameters this NMPC was built constant")
        lo, hi = self.prepare_bounds(u_prev, u_lo, u_hi)
        if self._plan is None:
            guess = self._tile(np.clip(u_prev, lo, hi))
        else:
            guess = np.clip(self._shift(self._plan), self.lbx, self.ubx)
        J0 = self._prior(P0) if self.layout.nj else None
        weights = self.cost_weights(x0, u_prev, alpha, p_stage, P0, J0, lo, hi,
                                    None if self._plan is None else guess)
        p = self.layout.pack(x0, u_prev, weights, p_stage,
                             P0 if self.layout.covariance else None, J0)
        # kept so that a benchmark can solve the same step with another solver
        self.last_args = args = dict(x0=guess, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg,
                                     ubg=self.ubg, lam_x0=self._shift(self._lam_x),
                                     lam_g0=self._shift(self._lam_g))
        return self.solve_prepared(args, u_prev)

    def prepare_bounds(self, u_prev, u_lo=None, u_hi=None) -> tuple[np.ndarray, np.ndarray]:
        """The first input's bounds ``(lo, hi)`` of a solve from ``u_prev`` (tightened by
        ``u_lo``, ``u_hi`` where given), set as every stage's (``lbx``, ``ubx``)."""
        lo = self.u_lo if u_lo is None else np.maximum(self.u_lo, u_lo)
        hi = self.u_hi if u_hi is None else np.minimum(self.u_hi, u_hi)
        # never tighter than what the rate bounds let the first input reach (feasibility)
        lo, hi = np.minimum(lo, u_prev + self.du), np.maximum(hi, u_prev + self.du_lo)
        self.lbx, self.ubx = self._tile(lo), self._tile(hi)
        return lo, hi

    def cost_weights(self, x0, u_prev, alpha: float, p_stage, P0, J0, lo, hi, plan):
        """The cost's weights as the NLP parameter takes them: ``alpha``, or with a
        normalised cost ``(alpha / s_T, (1 - alpha) / s_O)`` with the scales of
        :meth:`normalisation` (taken at the first solve of a run, ``plan`` None, or at
        every solve with ``normalise = "each_plan"``)."""
        if self._terms is None:
            return alpha
        if self.scales is None or self.rescale:
            self.scales = self.normalisation(x0, u_prev, p_stage, P0, J0, lo, hi, plan)
        return (alpha / self.scales[0], (1 - alpha) / self.scales[1])

    def solve_prepared(self, args: dict, u_prev, primary=None) -> SolveResult:
        """The attempts of :meth:`solve` from its prepared solver arguments ``args``
        (``x0`` the warm start, ``p``, the bounds and the shifted multipliers).

        ``primary``: ``(status, iterations, ms)`` of an attempt of the primary solver
        that the caller made itself and that failed (the compiled step,
        :mod:`obsanalysis.runtime.compiled_step`): the attempts then start after it,
        exactly as if this call had made it.
        """
        epoch = self._epoch
        t0 = time.perf_counter()
        iters, status, killed, tried, ok = 0, "", False, [], False
        why = []  # each failed attempt and its status, for the step's record
        attempts, ms0 = self._attempts, 0.0
        if primary is not None:
            (name, solver), attempts = attempts[0], attempts[1:]
            status, iters, ms0 = primary
            tried.append(name)
            why.append(f"{name} {status}")
            if hasattr(solver, "forget"):
                solver.forget()
        for name, solver in attempts:
            tried.append(name)
            try:
                sol = solver(**args)
                st = solver.stats()
                w = np.asarray(sol["x"], float).ravel()
                ok = bool(st.get("success")) and np.isfinite(w).all()
                iters += int(st.get("iter_count", 0))
                status = str(st.get("return_status"))
            except SolverTimeout as e:  # never returned: its process was killed
                ok, killed, status = False, True, f"killed: {e}"
            except RuntimeError as e:  # an evaluation error inside the solver
                ok, status = False, f"exception: {e}"
            if ok:
                break
            why.append(f"{name} {status}")
            if hasattr(solver, "forget"):
                solver.forget()
        ms = ms0 + (time.perf_counter() - t0) * 1e3
        retried = len(tried) > 1
        if retried:
            status = f"{tried[-1]} retry ({'; '.join(why[:len(tried) - 1])}): {status}"
        with self._lock:
            if epoch != self._epoch:  # given up on by the watchdog: leave everything as is
                raise Abandoned
            self._judge("ipopt" in tried[1:])  # handed to IPOPT (a resumed SQP is not)
            if not ok:
                return self._fallback(u_prev, iters, ms, status, retried, killed)
            self._plan = w
            self._lam_x = np.asarray(sol["lam_x"], float).ravel()
            self._lam_g = np.asarray(sol["lam_g"], float).ravel()
            plan = w.reshape(self.N, self.nu)
            return SolveResult(u=plan[0].copy(), plan=plan, ok=True, iterations=iters,
                               solve_ms=ms, status=status, retried=retried, killed=killed,
                               solver=tried[-1])

    def _prior(self, P0) -> np.ndarray:
        """O4's prior ``J0``: the filter's information about the position, the inverse of
        the position block of ``P0`` (paper form), or ``P0^-1`` over every estimated
        state (information form; the Schur complement is taken in the NLP)."""
        from .information import prior_information

        P0 = np.asarray(P0, float)
        if self.layout.nj == 2 and self.problem.info is None:
            i = list(self.problem.ekf.position)[:2]
            P0 = P0[np.ix_(i, i)]
        return prior_information(P0)

    def normalisation(self, x0, u_prev, p_stage, P0=None, J0=None, lo=None, hi=None,
                      plan=None) -> tuple[float, float]:
        """The scales ``(s_T, s_O)`` of a normalised cost at the first step of a run.

        ``s_T`` and ``s_O`` are the largest values that the tracking term
        ``sum_k ||tau_e(x_k)||^2`` and ``|sum_k O_k|`` take over a set of simple plans
        from the current state: the held input and the constant inputs at the centre and
        the corners of the input box. The cost is then ``alpha T / s_T + (1 - alpha)
        O / s_O``: both terms are of order one on this step, on any model and for any
        units, so that alpha trades comparable quantities. A scale that is zero on every
        probe (no information on any simple plan) is taken as 1.
        """
        lo = self.u_lo if lo is None else lo
        hi = self.u_hi if hi is None else hi
        held = np.clip(np.asarray(u_prev, float), lo, hi)
        box = [np.where(np.isfinite(v), v, held) for v in (lo, hi)]
        probes = [self._tile(held), self._tile((box[0] + box[1]) / 2)]
        for corner in np.ndindex(*(2,) * self.nu):
            probes.append(self._tile(np.array([box[c][i] for i, c in enumerate(corner)])))
        if plan is not None:  # each_plan: the warm start of this step too
            probes.append(np.asarray(plan, float))
        # one rollout a probe gives both terms, and one call of the mapped function all of
        # them (the weights in p are not read)
        p = self.layout.pack(x0, u_prev, (1.0, 0.0), p_stage,
                             P0 if self.layout.covariance else None, J0)
        terms = self._terms_map(len(probes))
        T, O = (t.ravel().tolist()
                for t in terms(np.column_stack([np.ravel(U) for U in probes]), p))
        sT, sO = max(T) - min(T), max(O) - min(O)
        finite = np.isfinite([sT, sO])
        return (float(sT) if finite[0] and sT > 1e-12 else 1.0,
                float(sO) if finite[1] and sO > 1e-12 else 1.0)

    def _terms_map(self, n: int) -> FastFunction:
        """:func:`~.transcriptions.cost_terms` mapped over ``n`` plans of one ``p``,
        called through its buffer (a fork builds its own, :meth:`fork`)."""
        if self._mapped[0] != n:
            self._mapped = (n, FastFunction(
                self._terms.map("cost_terms_map", "serial", n, [1], [])))
        return self._mapped[1]

    def _fallback(self, u_prev, iters, ms, status, retried=False, killed=False):
        """The last attempt: the shifted plan; the warm start is dropped."""
        plan = self.feasible_fallback(u_prev)
        self._plan = plan.ravel()
        self._lam_x[:] = 0
        self._lam_g[:] = 0
        return SolveResult(u=plan[0].copy(), plan=plan, ok=False, iterations=iters,
                           solve_ms=ms, status=status, retried=retried, killed=killed,
                           solver=SHIFTED_PLAN)


class _Deferred:
    """The robust IPOPT as an attempt, built the first time it is called.

    ``cell`` is the controller's one-element list holding the solver once built (shared
    by the controller's forks, so a batch builds it once); ``make`` builds it.
    """

    def __init__(self, cell: list, make):
        self.cell, self.make = cell, make

    def solver(self):
        """The solver, built now if it was not yet (:attr:`NMPC.ipopt` too)."""
        if self.cell[0] is None:
            self.cell[0] = self.make()
        return self.cell[0]

    def __call__(self, **args):
        return self.solver()(**args)

    def stats(self) -> dict:
        return self.solver().stats()

    def forget(self):
        s = self.cell[0]
        if s is not None and hasattr(s, "forget"):
            s.forget()

    def renew(self):
        s = self.cell[0]
        if s is not None and hasattr(s, "renew"):
            s.renew()
