"""The closed loop's step around the solve as one CasADi Function: the loop at the floor.

Between two NMPC solves the loop applies the plan's first input (clipped to the rate
bounds and the bounds), steps the plant, predicts with the filter, measures, updates the
filter and prepares the next solve (its warm start, parameter vector and bounds). Done in
Python, each of these costs a few NumPy and CasADi calls of microseconds each, ten times
the arithmetic: on the unicycle about 0.5 ms a step, five times the solve. Here they are
one CasADi Function (:func:`step_function`), built once per :class:`~.closed_loop.Built`
from the very Functions the Python loop calls (the plant's RK4 step, the EKF's predict
and update, ``h``), so the arithmetic is the same operation by operation, and evaluated
through its buffer with the per-step rows precomputed (:func:`run`):

    measure_0, update_0 -> solve_0 -> [apply, plant, predict, measure, update] -> solve_1 ...

The solver reads its inputs from the step's output arrays and the step reads the plan
and multipliers from the solver's output arrays (no copies); the Python loop only copies
three rows per step (the state, the step's inputs, the record) and decides what it must:
a failed solve goes to the controller's remaining attempts
(:meth:`obsanalysis.nmpc.NMPC.solve_prepared`: IPOPT, then the shifted plan), whose plan
and multipliers are written back; the first solve's cost scales, O4's prior from the
filter. A run is bit-identical to the same run through the Python loop
(``tests/test_compiled_step.py``).

:func:`run` drives a batch of runs of one build in lockstep (a study's or sweep's batch,
:mod:`obsanalysis.study.batches`): the step Function mapped over the batch is one call per
control step for all of them, each run's solve its own (a forked controller and solver,
bound to the run's rows), so every run gets the numbers it gets alone
(``tests/test_compiled_step.py``, ``tests/test_batches.py``).

Runs it does not take (:func:`supports`): another estimator than the EKF, a plant hook or
a supervisor (the fish), primary solvers that can hang (FATROP; they need the watchdog,
:mod:`obsanalysis.nmpc.watchdog`) and controllers whose ``solve`` was replaced (a
benchmark's baseline, a test's spy): those run the Python loop. The compiled SQP
is bounded by its iteration count and the IPOPT retry by its wall-time limit, so these
runs need no watchdog thread.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from ..nmpc.solvers.sqp import SQPSolver

FAST_SOLVERS = ("sqp", "rti", "ipopt")
"""Primary solvers the compiled step drives (bounded without the watchdog)."""


def supports(run, b) -> bool:
    """Whether :func:`run` takes this run: the EKF, no plant hook, no supervisor, a
    primary solver of :data:`FAST_SOLVERS` (the compiled SQP without a kept Hessian, or
    IPOPT on single shooting) and IPOPT retries on single shooting."""
    n = b.nmpc
    sqp = n.solver if isinstance(n.solver, SQPSolver) else None
    return (run.settings.estimator.kind == "ekf" and run.plant.post_step is None
            and run.plant.supervisor is None and n.solver_name in FAST_SOLVERS
            and (sqp is None or not sqp.reuse) and n.ipopt_single_shooting
            and (sqp is not None or n.on_ipopt)
            # a replaced solve (a spy, a baseline) is called: the Python loop calls it
            and getattr(n.solve, "__func__", None) is type(n).solve)


def _wrap(a):
    """NumPy's ``pi - mod(pi - a, 2 pi)`` (:func:`~.sensors.wrap_angle`) in CasADi:
    ``fmod`` with NumPy's sign rule, so the bits are NumPy's."""
    r = ca.fmod(np.pi - a, 2 * np.pi)
    r = ca.if_else(r < 0, r + 2 * np.pi, r)
    return np.pi - r


def _finite(v) -> ca.SX:
    """1 when every entry of ``v`` is finite (``|v| < inf`` is false for inf and NaN;
    not ``0 * v``, which CasADi's SX simplifies to 0)."""
    return ca.mmin(ca.fabs(ca.vec(v)) < np.inf) == 1


def _positive_definite(P) -> ca.SX:
    """1 when the symmetric ``P`` is positive definite: every pivot of its Cholesky
    factorisation positive (NaN pivots, after a negative one, fail too)."""
    n = P.shape[0]
    L = ca.SX(n, n)
    ok = ca.SX(1)
    for j in range(n):
        d = P[j, j] - sum((L[j, k] ** 2 for k in range(j)), ca.SX(0))
        ok = ca.logic_and(ok, d > 0)
        L[j, j] = ca.sqrt(d)
        for i in range(j + 1, n):
            L[i, j] = (P[i, j] - sum((L[i, k] * L[j, k] for k in range(j)), ca.SX(0))) / L[j, j]
    return ok


def _healthy(z, P) -> ca.SX:
    """:func:`obsanalysis.runtime.ekf.healthy` in CasADi."""
    return ca.logic_and(ca.logic_and(_finite(z), _finite(P)), _positive_definite(P))


class Layout:
    """Where each quantity sits in the step's vectors: the state ``s`` (``x``, ``z``,
    ``P``, ``x_o``, ``u``, ``on``), the per-step inputs ``e`` and the record ``r``."""

    def __init__(self, **sizes):
        self.sizes, start, self.slices = sizes, 0, {}
        for k, n in sizes.items():
            self.slices[k] = slice(start, start + n)
            start += n
        self.size = start

    def split(self, v):
        return {k: v[s] for k, s in self.slices.items()}


def step_function(b, model) -> tuple[ca.Function, dict]:
    """The step Function of a built run ``b`` and its layouts.

    Inputs: ``s`` (state), ``e`` (this step's row), the constants ``c`` (``Q``, ``R``,
    the model's parameters, the plant's, the bounds), the last plan and multipliers.
    Outputs: the next state, the record row, the next solve's ``x0``, ``p``, ``lbx``,
    ``ubx``, ``lam_x0``, ``lam_g0``, a copy of the last plan (for the shifted-plan
    fallback) and whether the solve's start is finite.
    """
    sens, mf, ekf, n = b.sensors, b.mf, b.ekf, b.nmpc
    nx, nu, npar, N = mf.nx, mf.nu, mf.np, n.N
    est, other, pos = list(sens.est), list(sens.other), list(model.position)
    ne, no, ny = len(est), len(other), len(sens.names)
    lay = n.layout
    S = Layout(x=nx, z=ne, P=ne * ne, xo=no, u=nu, on=1)
    E = Layout(tgt0=len(pos), tgt1=len(pos), p_pred=npar, noise_y=ny, noise_o=no,
               p_stage=npar * N, first=1)
    C = Layout(Q=ne * ne, R=ny * ny, p=npar, p_plant=npar, weights=lay.na,
               lo=nu, hi=nu, du_lo=nu, du=nu)
    R = Layout(x=nx, y=ny, xo=no, z_prior=ne, z=ne, P=ne * ne, nu=ny, updated=1,
               healthy=1, u=nu)
    s, e, c = ca.SX.sym("s", S.size), ca.SX.sym("e", E.size), ca.SX.sym("c", C.size)
    plan, lamx, lamg = (ca.SX.sym(k, N * nu) for k in ("plan", "lam_x", "lam_g"))
    sv, ev, cv = S.split(s), E.split(e), C.split(c)
    x, z, xo, u_prev, on = sv["x"], sv["z"], sv["xo"], sv["u"], sv["on"]
    P = ca.reshape(sv["P"], ne, ne)
    Q, Rm = ca.reshape(cv["Q"], ne, ne), ca.reshape(cv["R"], ny, ny)
    first = ev["first"]
    lo, hi, du_lo, du = cv["lo"], cv["hi"], cv["du_lo"], cv["du"]

    # apply the plan's first input (the loop's two clips), step the plant in absolute
    # coordinates, predict: skipped (selected away) at the first measurement
    u_new = ca.fmin(ca.fmax(ca.fmin(ca.fmax(plan[:nu], u_prev + du_lo), u_prev + du), lo), hi)
    xa = ca.SX(x)
    for j, i in enumerate(pos):
        xa[i] = xa[i] + ev["tgt0"][j]
    xa = b.F_plant(xa, u_new, cv["p_plant"])
    for j, i in enumerate(pos):
        xa[i] = xa[i] - ev["tgt1"][j]
    zp, Pp = ekf.predict(z, P, xo, u_new, ev["p_pred"], Q)
    moved = ca.logic_and(ca.logic_not(first), on)  # predicted (the filter was healthy)
    u1 = ca.if_else(first, u_prev, u_new)
    x1 = ca.if_else(first, x, xa)
    z1, P1 = ca.if_else(moved, zp, z), ca.if_else(moved, Pp, P)
    h2 = ca.if_else(first, on, ca.logic_and(on, _healthy(zp, Pp)))

    # measure and update
    y = sens.h(x1, cv["p"]) + ev["noise_y"]
    xo1 = x1[other] + ev["noise_o"]
    for r in sens.angles:
        y[r] = _wrap(y[r])
    for k, i in enumerate(other):
        if i in sens.angle_states:
            xo1[k] = _wrap(xo1[k])
    zu, Pu, innov, _ = ekf.update(z1, P1, xo1, y, cv["p"], Rm)
    z2, P2 = ca.if_else(h2, zu, z1), ca.if_else(h2, Pu, P1)
    h3 = ca.logic_and(h2, _healthy(zu, Pu))

    # the next solve: its bounds, warm start (the shifted plan) and parameter vector
    lo_t, hi_t = ca.fmin(lo, u1 + du), ca.fmax(hi, u1 + du_lo)
    lbx, ubx = ca.repmat(lo_t, N, 1), ca.repmat(hi_t, N, 1)

    def shift(a):
        return ca.vertcat(a[nu:], a[-nu:])

    start = ca.repmat(ca.fmin(ca.fmax(u1, lo_t), hi_t), N, 1)
    guess = ca.if_else(first, start, ca.fmin(ca.fmax(shift(plan), lbx), ubx))
    x_hat = ca.SX(nx, 1)
    for k, i in enumerate(est):
        x_hat[i] = z2[k]
    for k, i in enumerate(other):
        x_hat[i] = xo1[k]
    parts = [x_hat, u1, cv["weights"], ev["p_stage"]]
    if lay.covariance:
        parts.append(ca.vec(P2))
    if lay.nj:
        parts.append(ca.SX.zeros(lay.nj * lay.nj))  # O4's prior: set by the loop
    p_nlp = ca.vertcat(*parts)
    finite = ca.logic_and(_finite(x_hat), _finite(P2))

    s_next = ca.vertcat(x1, z2, ca.vec(P2), xo1, u1, h3)
    rec = ca.vertcat(x1, y, xo1, z1, z2, ca.vec(P2), innov, h2, h3, u1)
    fn = ca.Function("closed_loop_step", [s, e, c, plan, lamx, lamg],
                     [s_next, rec, guess, p_nlp, lbx, ubx, shift(lamx), shift(lamg), plan,
                      finite],
                     ["s", "e", "c", "plan", "lam_x", "lam_g"],
                     ["s_next", "record", "x0", "p", "lbx", "ubx", "lam_x0", "lam_g0",
                      "plan_prev", "finite"])
    return fn, {"s": S, "e": E, "c": C, "r": R}


SOLVER_IN = ("x0", "p", "lbx", "ubx", "lam_x0", "lam_g0")
"""The step's outputs that are the next solve's inputs (``lbg``, ``ubg`` are constant)."""


def compiled(b, model):
    """The step Function and layouts of ``b`` (:func:`step_function`), built once and
    kept on it."""
    if b.step is None:
        b.step = step_function(b, model)
    return b.step


class _Batch:
    """The arrays of ``B`` runs in lockstep: every input and output of the step Function
    as a ``(B, size)`` array (CasADi's ``size x B`` matrix, a run per column), the
    Function mapped over them (itself for one run) behind one buffer, and each run's
    controller forked (:meth:`obsanalysis.nmpc.NMPC.fork`) with its solver reading its
    inputs from the run's rows of the step's outputs and writing its plan and
    multipliers into the run's rows of the step's inputs: no copies between the two."""

    def __init__(self, fn: ca.Function, B: int, nmpc):
        self.fn = fn if B == 1 else fn.map(B)  # serial: each column the same evaluation
        self.buf, self.eval = self.fn.buffer()
        self.inp = {k: np.zeros((B, fn.nnz_in(i))) for i, k in enumerate(fn.name_in())}
        self.out = {k: np.zeros((B, fn.nnz_out(i))) for i, k in enumerate(fn.name_out())}
        for i, k in enumerate(fn.name_in()):
            self.buf.set_arg(i, memoryview(self.inp[k]))
        for i, k in enumerate(fn.name_out()):
            self.buf.set_res(i, memoryview(self.out[k]))
        lbg, ubg = np.tile(nmpc.lbg, (B, 1)), np.tile(nmpc.ubg, (B, 1))
        self.solver_in = [{**{k: self.out[k][r] for k in SOLVER_IN}, "lbg": lbg[r],
                           "ubg": ubg[r]} for r in range(B)]
        self.solver_out = [{"x": self.inp["plan"][r], "lam_x": self.inp["lam_x"][r],
                            "lam_g": self.inp["lam_g"][r]} for r in range(B)]
        self.nmpcs = [nmpc.fork(self.solver_in[r], self.solver_out[r]) for r in range(B)]


def run(runs, b, setups, traces) -> list:
    """Drive the runs ``runs`` of one build ``b`` in lockstep with the compiled step,
    filling each run's :class:`~.trace.Trace` (``traces``); ``setups`` are their
    :class:`~.closed_loop._Setup` (noise, targets, parameters per step), all with the same
    number of steps. One call of the step Function advances every run by a step; each
    run's solve is then its own (its forked controller, its failures handled for it
    alone), so a run's numbers are those it has when run alone. Returns each run's
    controller (the summary reads its solver, decision and scales)."""
    model = runs[0].model
    fn, lay = compiled(b, model)
    S, E, C, R = lay["s"], lay["e"], lay["c"], lay["r"]
    B, K = len(runs), setups[0].K
    if any(su.K != K for su in setups):
        raise ValueError("a batch runs in lockstep: every run needs the same steps")
    bt = _Batch(fn, B, b.nmpc)
    n0, sens = b.nmpc, b.sensors
    nu, ne = n0.nu, len(sens.est)

    # constants of each run, and every step's row, up front
    cst, state = bt.inp["c"], bt.inp["s"]
    rows = np.zeros((K + 1, B, E.size))
    u0 = np.zeros((B, nu))
    for r, (rn, su) in enumerate(zip(runs, setups)):
        c = rn.settings
        cst[r, C.slices["Q"]] = np.asarray(sens.Q, float).ravel(order="F")
        cst[r, C.slices["R"]] = np.asarray(sens.R, float).ravel(order="F")
        cst[r, C.slices["p"]], cst[r, C.slices["p_plant"]] = su.p_default, su.p_plant
        cst[r, C.slices["weights"]] = c.nmpc.alpha
        cst[r, C.slices["lo"]], cst[r, C.slices["hi"]] = n0.u_lo, n0.u_hi
        cst[r, C.slices["du_lo"]], cst[r, C.slices["du"]] = n0.du_lo, n0.du
        e = rows[:, r]
        e[:, E.slices["noise_y"]], e[:, E.slices["noise_o"]] = su.noise_y, su.noise_o
        e[0, E.slices["first"]] = 1.0
        e[0, E.slices["tgt0"]] = e[0, E.slices["tgt1"]] = su.tgt[0]
        e[1:, E.slices["tgt0"]], e[1:, E.slices["tgt1"]] = su.tgt[:-1], su.tgt[1:]
        e[0, E.slices["p_pred"]] = su.p_pred[0]
        e[1:, E.slices["p_pred"]] = su.p_pred[:K]
        ps = su.p_stage.transpose(0, 2, 1).reshape(len(su.p_stage), -1)  # stage by stage
        e[:K, E.slices["p_stage"]] = ps[:K]
        if K:
            e[K, E.slices["p_stage"]] = ps[K - 1]  # not solved: any finite row
        u0[r] = np.asarray(c.scenario.u0, float)
        state[r, S.slices["x"]], state[r, S.slices["z"]] = su.x0, su.z0
        state[r, S.slices["P"]] = np.asarray(sens.P0, float).ravel(order="F")
        state[r, S.slices["u"]], state[r, S.slices["on"]] = u0[r], 1.0
    record = np.zeros((K + 1, B, R.size))
    ev, e_in, s_next, rec_out, finite = (bt.eval, bt.inp["e"], bt.out["s_next"],
                                         bt.out["record"], bt.out["finite"])
    lay_n = n0.layout
    weights, x0_slot = lay_n.slice("alpha"), lay_n.slice("x0")
    J0 = lay_n.slice("J0") if lay_n.nj else None
    P_at, u_at = S.slices["P"], R.slices["u"]
    solvers = []
    for n in bt.nmpcs:
        sq = n.solver if isinstance(n.solver, SQPSolver) else None
        solvers.append(None if sq is None else (sq, sq._eval, sq._buf.ret, sq._out["rel"],
                                                sq._out["iter"], sq.decrease_tol))
    for k in range(K + 1):
        e_in[:] = rows[k]
        ev()
        record[k] = rec_out
        state[:] = s_next
        if k == K:
            break
        for r in range(B):
            n, tr, sin, sout = bt.nmpcs[r], traces[r], bt.solver_in[r], bt.solver_out[r]
            u_prev = record[k, r, u_at] if k else u0[r]
            if not finite[r, 0]:  # a solver must never start from NaN
                res = _not_finite(n, record[:, r], k, u_at, u0[r], u_prev, sout)
                _write_back(n, sout)
                _record(tr, k, res)
                continue
            p_nlp = sin["p"]
            if J0 is not None:  # O4's prior: the filter's information, from its covariance
                p_nlp[J0] = n._prior(state[r, P_at].reshape(ne, ne, order="F")).ravel(order="F")
            if n._terms is not None and (k == 0 or n.rescale):
                Jm = None if J0 is None else p_nlp[J0].reshape(lay_n.nj, lay_n.nj, order="F")
                w = n.cost_weights(p_nlp[x0_slot].copy(), u_prev, runs[r].settings.nmpc.alpha,
                                   setups[r].p_stage[k],
                                   state[r, P_at].reshape(ne, ne, order="F"), Jm,
                                   sin["lbx"][:nu].copy(), sin["ubx"][:nu].copy(),
                                   None if k == 0 else sin["x0"].copy())
                cst[r, C.slices["weights"]] = p_nlp[weights] = w
            sq = solvers[r]
            if sq is not None and n.solver is sq[0]:
                t1 = time.perf_counter()
                sq[1]()
                flag = sq[2]()
                ms = 1e3 * (time.perf_counter() - t1)
                rel, its = float(sq[3][0]), int(sq[4][0])
                if flag == 0 and rel <= sq[5]:
                    n._judge(False)
                    tr.solver_ok[k], tr.solve_ms[k], tr.iterations[k] = True, ms, its
                    tr.ran[k] = n.solver_name
                    continue
                res = _attempts(n, k, sin, bt.out["plan_prev"][r], u_prev,
                                (sq[0]._why(flag, rel), its, ms))
            else:
                res = _attempts(n, k, sin, bt.out["plan_prev"][r], u_prev, None)
            _write_back(n, sout)
            _record(tr, k, res)
    for r, tr in enumerate(traces):
        _fill(tr, record[:, r], R, K)
        # the filter ran inside the step's one call, with the plant: not timed apart
        tr.estimator_ms[:] = np.nan
    return bt.nmpcs


def _attempts(n, k, solver_in, plan_prev, u_prev, primary):
    """The controller's attempts at step ``k`` after (or, ``primary`` None, including)
    its primary, from the step's prepared arguments."""
    args = {key: v.copy() for key, v in solver_in.items()}
    n.lbx, n.ubx = args["lbx"], args["ubx"]  # as NMPC.solve leaves them
    n._plan = plan_prev.copy() if k else None  # the shifted-plan fallback's source
    n.last_args = args
    return n.solve_prepared(args, u_prev, primary)


def _not_finite(n, record, k, u_at, u0, u_prev, solver_out):
    """The step :meth:`NMPC.solve` takes from a non-finite start: the shifted plan, with
    the bounds of the last solve it prepared (that of step ``k - 1``)."""
    if k:
        n.prepare_bounds(record[k - 1, u_at] if k >= 2 else u0)  # that solve's u_prev
    n._plan = solver_out["x"].copy() if k else None  # the last plan applied
    return n._fallback(u_prev, 0, 0.0, "not solved: non-finite state or covariance")


def _write_back(n, solver_out):
    """The plan and multipliers the controller kept, into the arrays the step reads."""
    solver_out["x"][:] = n._plan
    solver_out["lam_x"][:], solver_out["lam_g"][:] = n._lam_x, n._lam_g


def _record(trace, k, res):
    trace.solver_ok[k], trace.solve_ms[k], trace.iterations[k] = res.ok, res.solve_ms, \
        res.iterations
    trace.retried[k], trace.killed[k], trace.ran[k] = res.retried, res.killed, res.solver


def _fill(trace, record, R, K):
    """The trace's rows from one run's step records ``(K + 1, R.size)``."""
    r = R.split(record.T)
    ne = trace.z.shape[1]
    trace.x[:], trace.y[:], trace.xo[:] = r["x"].T, r["y"].T, r["xo"].T
    trace.z_prior[:], trace.z[:] = r["z_prior"].T, r["z"].T
    trace.P[:] = r["P"].T.reshape(K + 1, ne, ne).transpose(0, 2, 1)
    trace.updated[:], trace.healthy[:] = r["updated"][0] > 0, r["healthy"][0] > 0
    trace.innovations[:] = np.where(trace.updated[:, None], r["nu"].T, np.nan)
    trace.u[:] = r["u"].T[1:]
