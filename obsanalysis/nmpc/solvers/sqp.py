"""A compiled SQP on the single-shooting NLP: Newton steps until converged, per control step.

One call runs SQP steps from the warm start (the shifted previous plan): at ``U_i`` the
gradient ``g_i`` and the exact Hessian ``H_i`` of the cost (the constraints of problem (4)
are linear, so it is the Hessian of the Lagrangian), made positive definite by
:func:`~obsanalysis.nmpc.derivatives.convexified`, then the QP

    min_d  1/2 d^T H_i d + g_i^T d   s.t.  lbx <= U_i + d <= ubx,  lbg <= D (U_i + d) + g0 <= ubg

by DAQP (a dual active-set solver for small dense QPs, shipped with CasADi), and
``U_{i+1} = U_i + d``. The loop stops at the first step whose QP predicts a relative
decrease below :data:`DECREASE_TOL`, at most :data:`ITERATIONS` steps: the test is inside
the compiled code (a CasADi switch per step, so steps not needed are not evaluated). The
whole loop is one CasADi Function, generated as C, compiled and cached
(:mod:`obsanalysis.nmpc.cache`), and called through ``Function.buffer()`` (an ordinary
call converts every argument and result, which costs more than the whole solve of a small
model; the buffered call writes into preallocated arrays). A solve is accepted when
every output is finite and the last step met the test: otherwise it counts as failed and
the controller's next attempt (IPOPT) solves the step.

The fixed point is a KKT point of the NLP itself whatever the Hessian modification,
so a converged SQP solve is as optimal as IPOPT's (checked per step against IPOPT at
1e-6 in the tests and benchmarks). ``iterations = 1`` is the real-time iteration (one
step per control step, no acceptance test).

Running the loop to convergence, instead of a fixed few steps tested once, keeps most
control steps off the slower IPOPT fallback. Rejected here: ``sqpmethod`` generated as C
(returns failure whenever its QP or its eigen-clip report anything, including
``max_iter``; its ``stats()`` raised in CasADi 3.8.2) and ``qrqp`` (fails on the
degenerate QPs where a bound and a rate bound are active together: every compiled solve
of a unicycle run failed).
"""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import casadi as ca
import numpy as np

from ...errors import ConfigError
from ..cache import compile_cached, generate_to, library_intact, load
from ..derivatives import _fold, convexified, gauss_newton, rollout_gradient, stage_hessian

ITERATIONS = 30
"""At most this many SQP steps per control step: the compiled loop stops at the first
step whose predicted relative decrease is below :data:`DECREASE_TOL` (most steps take
1-4; where the convexification flips much negative curvature the iterates creep towards
a bound at a linear rate, and some O2 steps need 15-30)."""

DECREASE_TOL = 1e-6
"""A solve is accepted when the decrease its last QP predicts, ``-(g^T d + d^T H d / 2)``,
is at most this fraction of ``|f|`` (what another step could still gain). Chosen against
IPOPT at 1e-6 from the same start on the unicycle's O1 and O2: a looser test accepts more
plans that fall short of IPOPT's, a tighter one sends more steps to IPOPT. The O2 plans
that remain worse than IPOPT's are other local minima (the cost is non-convex), not
inaccurate solves: they remain at 1e-9."""

BACKTRACK = (0.5, 0.25, 0.125, 0.0625)
"""The step multipliers the compiled SQP on CasADi's own derivatives (``sqp``) tries when a
full QP step does not lower the objective (:func:`_backtracked`)."""

QP_PRIMAL_TOL = 1e-10
"""DAQP's primal tolerance in ``sqp``: a tenth of :data:`VIOL_TOL`. At DAQP's default
(1e-6) a QP whose solution sits on a bound may return it up to 1e-6 outside, every step
afresh, and the SQP, which accepts iterates only within :data:`VIOL_TOL`, then ran all
its steps unaccepted. On the unicycle's O1 at alpha 0 (16 seeds, 60 s runs) the solves
handed to IPOPT had stopped at such an infeasible iterate; with this tolerance (and the
backtracking from feasible iterates only) none went to IPOPT, against 25 in 0.8.0
(``benchmarks/results_fallbacks.json``)."""

BACKTRACK_DEEPER = tuple(0.5 ** k for k in range(5, 11))
"""The step multipliers (1/32 to 1/1024) tried after :data:`BACKTRACK` when none of those
lowers the objective (:func:`_backtracked`): before, the best of them was taken all the
same, and at high alpha the iterates then wandered up and down without converging (the
QP, on a Hessian whose eigenvalues span -2 to 1e3, predicting decreases of 4-17 % a step
that never came) until IPOPT took over. Solves where a :data:`BACKTRACK` step descends are
unchanged. On the unicycle's O1 sweep (8 alphas from 0 to 1, 16 seeds each, 60 s runs) 52
solves went to IPOPT where 216 did, a run at alpha 0.9 takes 32 ms where it took 92, and
the plans, first or resumed, are as close to IPOPT's per step as before (``python -m
benchmarks.bench_fallbacks --gaps 4``, ``benchmarks/results_fallbacks_deeper.json``)."""

SQP_LOOP = {"backtrack": BACKTRACK, "backtrack_deeper": BACKTRACK_DEEPER,
            "active_rho": 10.0, "qp_primal_tol": QP_PRIMAL_TOL}
"""The :func:`sqp_function` options of ``sqp``. ``active_rho`` (:func:`_augmented`), as in
:data:`STAGES_LOOP`: where the convexification of an indefinite Hessian also changed the
curvature along the active set, the unicycle's O1 solves converged linearly, many of
them not within :data:`ITERATIONS` steps. On O1 (16 seeds each at alpha 0, 0.25, 0.5,
0.75, 1; 60 s runs) the mean SQP steps a solve fell from 2.7-6.6 to 2.2-4.7, the solves
resumed (:class:`Resumed`) from 652 to 107 and those handed to IPOPT from 138 to 73
(``python -m benchmarks.bench_fallbacks``, ``benchmarks/results_fallbacks.json``). What
remains is mostly at alpha 1, where a plan creeps along a direction of nearly constant
slope (steps of about 4e-5 a step); extrapolating along the steps (``extrapolate``)
halved the iterations there but sent more solves to IPOPT at alpha 0.75; the Jacobi-scaled
convexification (``scaled``, the fish's) sent fewer, but its plans were worse than IPOPT's
more often (at alpha 0.75 by up to 6e-3 where these are within 6e-6)."""

RESUME_ROUNDS = 3
"""A solve that ran its :data:`ITERATIONS` steps unaccepted is resumed from where it
stopped (its iterate and multipliers) up to this many more times before IPOPT is asked
(:class:`Resumed`). On the unicycle's default O2 run (static, 600 steps, seed 0), 56 steps
went to IPOPT without it, 17 after one round and 6 after three: most unaccepted solves
were still converging (their predicted relative decrease was 1e-6 to 1e-5 at the last
step), and a resumed round costs a few hundredths of an IPOPT solve. Since 0.9.0 the
fish's SQP (``sqp-stages``) is resumed too: on Tables VII and VIII (2 seeds each, 300 s
runs) the 38 solves it handed to IPOPT (about 60 ms each) all passed on resuming, and the
runs took 0.65x as long (``benchmarks/results_fallbacks_fish.json``)."""

VIOL_TOL = 1e-9
"""An iterate is accepted only within this distance of the bounds and rate bounds."""

FLAGS = ("-O1",)
"""Compiler flags of the SQP on CasADi's own derivatives (the unicycle's default). Chosen
by build against run time (``python -m benchmarks.bench_build --flags``, one run on a
loaded 2-core machine, unicycle O1, 600 steps): ``-O0`` builds in 6.2 s and solves in
0.170 ms (median), ``-O1`` 11.7 s and 0.089 ms, ``-O2`` 16.0 s and 0.120 ms: ``-O1``
builds in 0.73x the time of ``-O2`` and solves no slower (a report's 144 unicycle runs
spend about 9 s in these solves, its three libraries 35-50 s in the compiler). Without
``-march=native`` (no fused multiply-add) ``-O1`` and ``-O2`` give the same bits."""

ALIAS_LIMITS = ("--param=dse-max-alias-queries-per-store=16",
                "--param=sccvn-max-alias-queries-per-access=64")
"""gcc's alias queries per store and per access capped (defaults 256 and 1000): in the
fish's stage Hessian (a hundred thousand loads and stores of the work array) a third of
gcc's time went to walking aliases (``-ftime-report``). Capped, the library builds in
0.71x the time (30 s against 42 s, the same machine and load), gives the same bits and
evaluates as fast (0.100 against 0.101 ms a call)."""

STAGES_FLAGS = (("-O1", "-march=native", *ALIAS_LIMITS), ("-O1",))
"""Compiler flags of :func:`make_stages` (with CasADi's ``avoid_stack``), tried in order
(the second for compilers without ``-march=native``). The fish's stage Hessian is one
straight-line function of about 99 000 lines, and gcc's register allocation grows faster
than linearly in such a function's live values: with the values in local variables
(CasADi's default) it compiles several times slower than with them in the work array
(``avoid_stack``), which also runs faster; ``-O2`` compiles slower still and runs no
faster. The stage Hessian (the metric's cost does not enter it) is a library of its own
that the O1 and O2 libraries call, so an empty cache compiles it once for both, and with
the step length a parameter (:func:`~obsanalysis.runtime.dynamics.rk4_step_dt`) once for
every ``dt`` (the tables' 1 s and the paper's 0.2 s). The second flags also serve
compilers that do not take gcc's ``--param`` (:data:`ALIAS_LIMITS`). Build times:
``benchmarks/README.md``."""

STAGES_DECREASE_TOL = 1e-6
"""The SQP's acceptance test (:data:`DECREASE_TOL`) in :func:`make_stages`. With the
Hessian of :data:`STAGES_LOOP` (stiffened along the active set, kept across control
steps) a chord step needs no new Hessian, so the tighter test is cheap; against IPOPT at
1e-6 from the same state no step of a 300 s fish run is worse by more than 1e-3
(``benchmarks/results_fish_sqp.json``, "variants"). A looser test stopped short of IPOPT's
plans often enough to fail the ensemble check on the final tracking error."""

STAGES_LOOP = {"extrapolate": (2.0, 4.0, 8.0), "scaled": True, "viol_tol": 1e-7,
               "push": 0.5, "active_rho": 10.0, "reuse": True, "refresh_every": 10,
               "stale_iterations": 10}
"""The :func:`sqp_function` and :class:`SQPSolver` options of :func:`make_stages`.

``push``: where the cost first rises from a bound into the interior (gradient > 0) and then
falls (curvature < 0), as for the tail angle at the depth supervisor's bound 0, an
active-set SQP started at the bound stays in that local minimum, while IPOPT's barrier
pushes it off and it ends at the other bound. The SQP therefore starts such inputs inside
the range (:func:`_pushed`), at 0.5 of it, the centre, where an interior-point method's
barrier path starts: from there it picks the minimum IPOPT picks (turn now or later),
and the paired 8-seed check passes on O1 and O2, against IPOPT at 1e-6 and 1e-9 and on
held-out seeds (``benchmarks/results_fish_sqp.json``: the run, "calibrate",
"held_out_seeds_8_15"); a start a quarter of the range inside did not.

``active_rho``: the Hessian is indefinite at the solution along the active constraints
(its reduced Hessian is positive definite), so convexifying it as a whole changes the
reduced Hessian too and the steps converge only linearly, passing the predicted-decrease
test early; stiffening the active directions first (:func:`_augmented`) restores Newton's
rate. ``reuse``: the exact Hessian is most of a solve's cost and chord steps are cheap, so
it is kept across control steps (:class:`SQPSolver`), fresh every ``refresh_every``-th
solve or when the kept one fails. ``stale_iterations``: a solve with the kept Hessian
that is not accepted within 10 steps is solved again with a fresh one (before 0.9.1,
after all 30). On Tables VII and VIII (seed 0, 1,800 solves) 505 kept-Hessian solves ran
their 30 steps unaccepted, 43 % of the solver's time in a run (a chord step 0.13 ms, a
fresh Hessian 1.6 ms), while 90 % of those accepted took at most 10 steps; with the
budget at 10 the solver's time fell by about a quarter (modelled from the steps and
Hessians counted: 8 and 10 alike, 6 and 15 above them). ``rate_guard`` is off: with it
more of the fish's solves ran their :data:`ITERATIONS` steps unaccepted and went to IPOPT,
and the ensemble check failed all the same. DAQP's primal tolerance stays at its default
(1e-6) here: at a tenth of ``viol_tol``, as :data:`QP_PRIMAL_TOL` in ``sqp``, the
kept-Hessian solves that ended at an infeasible iterate fell only from 28 to 24 while 6
QPs failed (Tables VII and VIII, 2 seeds each, 3,600 solves; the 8-seed check still
passed)."""

def daqp_link() -> tuple[tuple, tuple] | None:
    """Compiler and linker arguments for CasADi's bundled DAQP (headers, static library),
    or None if this CasADi has none."""
    root = Path(ca.__file__).parent
    lib, inc = root / "libdaqpstat.a", root / "include" / "daqp"
    if not (lib.is_file() and inc.is_dir()):
        return None
    return (f"-I{root / 'include'}",), (str(lib), "-lm")


def _extrapolated(objective, U, d, P, lo, hi, D, off, lbg, ubg, factors):
    """``U + t d`` with ``t`` the best of 1 and ``factors`` by the objective, each cut to the
    longest step that stays within the (linear) constraints, never below 1."""
    def longest(x, dx, lo, hi):
        # the step multiplier at which each row meets its bound (inf where dx = 0)
        big = ca.inf
        t = ca.if_else(dx > 1e-14, (hi - x) / dx, ca.if_else(dx < -1e-14, (lo - x) / dx, big))
        return ca.mmin(ca.vertcat(t, big))

    DU, Dd = ca.mtimes(D, U) + off, ca.mtimes(D, d)
    t_max = ca.fmin(longest(U, d, lo, hi), longest(DU, Dd, lbg, ubg))
    t_best, f_best = ca.MX(1), objective(U + d, P)
    for a in factors:
        t = ca.fmax(ca.fmin(float(a), t_max), 1)
        f = objective(U + t * d, P)
        better = f < f_best  # false for NaN
        t_best, f_best = ca.if_else(better, t, t_best), ca.if_else(better, f, f_best)
    return U + t_best * d


def _backtracked(objective, U, d, Un, f0, P, factors, feasible, deeper=()):
    """``Un`` (the step's iterate) when it lowers the objective below ``f0`` (its value
    at ``U``) or ``U`` is not ``feasible``, else ``U + t d`` with ``t`` the best of
    ``factors`` (all below 1) by the objective, and when none of them lowers it either,
    the best of ``deeper`` (shorter still): short-circuit switches, so a step that
    descends costs one evaluation more and nothing else. Shorter steps stay inside the
    (linear) constraints when ``U`` and ``U + d`` satisfy them; from an infeasible ``U``
    they do not (the full step is what restores feasibility: backtracking from there kept
    every iterate of some unicycle solves outside a rate bound for all
    :data:`ITERATIONS` steps, and IPOPT solved them).

    Without it, the full QP steps can cycle where the convexified model overestimates
    how far to go: on the unicycle's O1 at alpha 0.95 (seed 0, 300 steps) a fifth of the
    solves ran their :data:`ITERATIONS` steps between two iterates of the same objective
    (predicted decrease 2-30 %), and every resumed round returned to them. Without
    ``deeper`` the best of ``factors`` is taken even when it is no lower than ``f0``, and
    at high alpha the iterates then wander (see :data:`BACKTRACK_DEEPER`)."""
    f_full = objective(Un, P)
    no_descent = ca.logic_and(ca.logic_not(f_full <= f0), feasible)  # NaN too

    def best(U, d, P, ts):
        """The best of the multipliers ``ts`` along ``d`` from ``U``, and its objective."""
        t_best, f_best = ca.MX(ts[0]), objective(U + ts[0] * d, P)
        for a in ts[1:]:
            f = objective(U + a * d, P)
            lower = f < f_best
            t_best, f_best = ca.if_else(lower, a, t_best), ca.if_else(lower, f, f_best)
        return t_best, f_best

    sU, sd, sP, sf = (ca.MX.sym("U", U.shape), ca.MX.sym("d", d.shape),
                      ca.MX.sym("P", P.shape), ca.MX.sym("f0"))
    t, f = best(sU, sd, sP, factors)
    if deeper:
        t_deep = ca.Function("backtracked_deeper", [sU, sd, sP], [best(sU, sd, sP, deeper)[0]])
        t = ca.if_else(ca.logic_not(f < sf), t_deep(sU, sd, sP), t, True)  # NaN too
    short = ca.Function("backtracked", [sU, sd, sP, sf], [sU + t * sd])
    return ca.if_else(no_descent, short(U, d, P, f0), Un, True)


def _pushed(U, H, lo, hi, frac):
    """``U`` with its entries that sit at a bound where ``H`` curves down (negative
    diagonal) moved ``frac`` of their range into the interior; and whether any moved.

    At such a bound the cost can still rise into the interior (a positive gradient)
    before it falls: a local minimum at the bound, which an active-set SQP started there
    keeps, while an interior-point method (IPOPT, FATROP) is pushed off the bound by its
    barrier and follows the falling cost to the other side. On the fish this is the tail
    angle at the depth supervisor's bound 0 (circling one way): left there, the plan
    is worse than IPOPT's by 0.1-2 % (benchmarks/results_fish_sqp.json, diagnosis)."""
    span = hi - lo
    eps = 1e-9 * ca.fmax(span, 1)
    bent = ca.logic_and(ca.diag(H) < 0, span > eps)
    low = ca.logic_and(bent, U <= lo + eps)
    high = ca.logic_and(bent, U >= hi - eps)
    moved = ca.if_else(low, lo + frac * span, ca.if_else(high, hi - frac * span, U))
    return moved, ca.mmax(ca.vertcat(low, high, 0))


def _augmented(H, lam_x, lam_g, D, rho):
    """``H + rho sum_i a_i a_i^T / |S^-1 a_i|^2`` over the constraints active by their
    multipliers (``a_i``: a unit row for a bound, a row of ``D`` for a rate bound;
    ``S = diag(|H_ii|)^(1/2)``): ``rho`` in Jacobi-scaled units.

    At a local minimum only the Hessian reduced to the active constraints' null space
    need be positive definite: on the fish the whole one is not (the tail's negative
    curvature at a bound), and convexifying it changes the reduced one too, so the SQP
    converges linearly (rate about 0.3). With the active directions stiffened first,
    the factorisation leaves the reduced Hessian as it is and the steps are Newton's on
    the active set (diagnosis: 3 steps to 1e-12 instead of 28)."""
    dg = ca.fabs(ca.diag(H))
    s2 = ca.fmax(dg, 1e-12 * ca.fmax(ca.mmax(dg), 1e-300))
    on_x = ca.if_else(lam_x != 0, rho * s2, 0)
    w = ca.if_else(lam_g != 0, rho / ca.mtimes(D * D, 1 / s2), 0)
    return H + ca.diag(on_x) + ca.mtimes([D.T, ca.diag(w), D])


def convexify_function(n: int, scaled: bool, name: str | None = None) -> ca.Function:
    """``H -> `` the convexification (:func:`~obsanalysis.nmpc.derivatives.convexified`) of
    the symmetric part of the ``n x n`` matrix ``H``, as the SQP's QP Hessian takes it;
    named ``name``, or by its content (``sqp_convexify_<hash>``, a library's name)."""
    Hs = ca.SX.sym("H", n, n)
    out = [convexified((Hs + Hs.T) / 2, scaled=scaled)]
    if name is None:
        probe = ca.Function("convexify", [Hs], out, {"cse": True})
        name = "sqp_convexify_" + hashlib.sha256(probe.serialize().encode()).hexdigest()[:16]
    return ca.Function(name, [Hs], out, {"cse": True})


def sqp_function(nlp: dict, iterations: int, name: str = "nmpc_sqp",
                 oracle: ca.Function | None = None, gradient: ca.Function | None = None,
                 extrapolate=(), scaled: bool = False, viol_tol: float = VIOL_TOL,
                 push: float = 0.0, active_rho: float = 0.0,
                 reuse: bool = False, rate_guard: bool = False,
                 backtrack=(), backtrack_deeper=(), qp_primal_tol: float | None = None,
                 convex: ca.Function | None = None) -> ca.Function:
    """The SQP loop as one Function ``(x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0, tol) ->
    (x, f, lam_x, lam_g, step, rel, iter)``.

    Up to ``iterations`` SQP steps; after the first, each runs only while the relative
    decrease the previous QP predicted (``rel``) is above ``tol`` (a CasADi switch: the
    skipped steps are not evaluated). ``rel`` comes out NaN when any output is not finite,
    ``iter`` is the number of steps taken.

    ``nlp`` is the single-shooting NLP (its constraints linear in ``x``); ``oracle``,
    ``(x, p) -> (f, grad, H)``, supplies the derivatives (default: CasADi's, of ``nlp``).
    With ``gradient``, ``(x, p) -> (f, grad)``, only the first step evaluates the Hessian
    and the later ones keep its convexification (chord steps: the same fixed point, a
    KKT point, for the price of a gradient). ``extrapolate``: step multipliers above 1
    tried along each QP step, cut to the constraints, the best by the objective kept
    (where the cost is concave along a step the convexified model underestimates how far
    to go, and full steps creep at a linear rate). ``scaled``: the convexification of the
    Jacobi-scaled Hessian (:func:`~obsanalysis.nmpc.derivatives.convexified`).
    ``viol_tol``: how far outside the constraints an accepted iterate may be.
    ``push`` (with ``gradient``): the first step starts from the warm start with its
    entries at bounds of negative curvature moved this fraction of their range inside
    (:func:`_pushed`; the first Hessian, taken at the warm start, is kept).
    ``active_rho``: each step's Hessian (with ``gradient`` the kept exact one) is
    stiffened along the constraints the previous QP had active (:func:`_augmented`)
    before it is convexified.
    ``reuse`` (with ``gradient``): three more inputs, ``H0`` (n x n), ``fresh`` and
    ``budget``, and one more output, ``H``: the first step takes the exact Hessian only
    where ``fresh`` is nonzero (a CasADi switch: otherwise the oracle, the dominant cost,
    is not evaluated) and else ``H0``; the loop takes at most ``budget`` steps (at most
    ``iterations``); ``H`` is the exact Hessian the solve used (see :class:`SQPSolver`).
    ``rate_guard``: the acceptance test divides the predicted decrease by ``(1 - q)^2``,
    ``q`` the ratio of the last two step lengths (a slowly, linearly converging loop,
    as with a kept Hessian far from the current one, is not accepted early).
    ``backtrack``: step multipliers below 1 tried, the best by the objective kept, when
    the full step does not lower the objective (:func:`_backtracked`);
    ``backtrack_deeper``: shorter multipliers still, tried when none of those lowers it.
    ``qp_primal_tol``: DAQP's primal feasibility tolerance (None: DAQP's default, 1e-6).
    ``convex``: the convexification as a Function of its own (:func:`convexify_function`,
    e.g. compiled into a library shared by several SQPs); by default built here.
    ``name`` must be a C identifier.
    """
    U, P, g = nlp["x"], nlp["p"], nlp["g"]
    n, m = U.numel(), g.numel()
    if oracle is None:
        H, grad = ca.hessian(nlp["f"], U)
        # common subexpressions eliminated: 28 % fewer operations on the unicycle, and
        # the code is run cold (the closed loop's Python evicts it between steps)
        oracle = ca.Function(f"{name}_oracle", [U, P], [nlp["f"], grad, H], {"cse": True})
    if convex is None:
        convex = convexify_function(n, scaled, f"{name}_convexify")
    # the objective alone (an oracle call would evaluate its Hessian too, the fish's
    # dominant cost, to report f)
    objective = ca.Function(f"{name}_f", [U, P], [nlp["f"]], {"cse": True})
    D = ca.jacobian(g, U)
    if ca.depends_on(D, ca.vertcat(U, P)):
        raise ConfigError("the SQP needs constraints linear in the inputs, with constant "
                          "coefficients")
    D = ca.DM(ca.evalf(D))
    g0 = ca.Function(f"{name}_g0", [P], [ca.substitute(g, U, ca.DM.zeros(n))])
    qp = ca.conic(f"{name}_qp", "daqp", {"h": ca.Sparsity.dense(n, n), "a": D.sparsity()},
                  {"error_on_fail": False,
                   **({} if qp_primal_tol is None else
                      {"daqp": {"primal_tol": float(qp_primal_tol)}})})
    sizes = (("x0", n), ("p", P.numel()), ("lbx", n), ("ubx", n), ("lbg", m), ("ubg", m),
             ("lam_x0", n), ("lam_g0", m))
    ins = [ca.MX.sym(k, s) for k, s in sizes]
    tol = ca.MX.sym("tol")
    Uk, Pm, lbx, ubx, lbg, ubg, lx, lg = ins

    # one SQP step, state (U, lam_x, lam_g, step, rel[, H]) -> the same, as a Function
    S = [ca.MX.sym(k, s) for k, s in sizes] + [ca.MX.sym("off", m), ca.MX.sym("step"),
                                               ca.MX.sym("rel")]
    sU, sP, slbx, subx, slbg, subg, slx, slg, soff, sstep, srel = S
    Dm = ca.MX(D)

    def violation(Ui, DUi):
        """How far ``Ui`` (with ``DUi = D Ui + off``) is outside the linear constraints."""
        return ca.mmax(ca.vertcat(slbx - Ui, Ui - subx, slbg - DUi, DUi - subg, 0))

    def step(fk, gk, Hm, Uc=sU):
        """One QP step from ``Uc`` (the state's iterate unless the first step moved it)."""
        DU = ca.mtimes(Dm, Uc) + soff
        r = qp(h=Hm, g=gk, a=Dm, lbx=slbx - Uc, ubx=subx - Uc,
               lba=slbg - DU, uba=subg - DU, lam_x0=slx, lam_a0=slg)
        Un = Uc + r["x"]
        if extrapolate:
            Un = _extrapolated(objective, Uc, r["x"], sP, slbx, subx, Dm, soff, slbg, subg,
                               extrapolate)
        if backtrack:
            # only from a feasible iterate: from one outside the constraints (a warm start
            # off a rate bound) a shorter step stays outside, and the full step is the repair
            Un = _backtracked(objective, Uc, r["x"], Un, fk, sP, backtrack,
                              violation(Uc, DU) <= viol_tol, backtrack_deeper)
        # how far the new iterate is outside the (linear) constraints: DAQP, warm-started,
        # now and then returns a step that violates a rate bound by ~1e-4 with a tiny
        # predicted decrease; the next QP, whose constraints are exact, repairs it
        viol = violation(Un, ca.mtimes(Dm, Un) + soff)
        # the decrease is made non-acceptable (+inf) while the iterate is infeasible
        rel = (-r["cost"] / ca.fmax(ca.fabs(fk), 1e-12)
               + ca.if_else(viol > viol_tol, ca.inf, 0))
        size = ca.mmax(ca.fabs(Un - sU))
        if rate_guard:
            # steps that shrink only by the factor q converge linearly: what is left after
            # this one is about 1 / (1 - q)^2 times its predicted decrease (q from the last
            # two step lengths; none before the second step)
            q = ca.if_else(sstep > 0, ca.fmin(size / ca.fmax(sstep, 1e-300), 0.99), 0)
            rel = rel / (1 - q) ** 2
        return [Un, r["lam_x"], r["lam_a"], size, rel]

    def model(H):
        """The QP's Hessian from the kept exact one (see ``active_rho``)."""
        return convex(_augmented(H, slx, slg, Dm, active_rho) if active_rho else H)

    fk, gk, Hk = oracle(sU, sP)
    if gradient is None:
        first = advance = ca.Function(f"{name}_step", S, step(fk, gk, model(Hk)))
        kept = []
    else:  # the first step's Hessian is carried through the chord steps
        f1, g1, H1, extra = fk, gk, Hk, []
        if reuse:
            sH0, sfresh = ca.MX.sym("H0", n, n), ca.MX.sym("fresh")
            fgh = ca.if_else(sfresh, ca.vertcat(fk, gk, ca.vec(Hk)),
                             ca.vertcat(*gradient(sU, sP)[:2], ca.vec(sH0)), True)
            f1, g1, H1, extra = fgh[0], fgh[1:n + 1], ca.reshape(fgh[n + 1:], n, n), \
                [sH0, sfresh]
        # kept raw when each step stiffens it along its own active set, else convexified
        keep, sH = (H1 if active_rho else convex(H1)), ca.MX.sym("Hm", n, n)
        Uc, fc0, gc0 = sU, f1, g1
        if push:
            Uc, moved = _pushed(sU, H1, slbx, subx, push)
            # the gradient at the moved start, evaluated only where one moved (short-circuit)
            fg = ca.if_else(moved, ca.vertcat(*gradient(Uc, sP)[:2]), ca.vertcat(f1, g1),
                            True)
            fc0, gc0 = fg[0], fg[1:]
        out1 = step(fc0, gc0, model(keep) if active_rho else keep, Uc)
        if push:
            # a first step from a moved start is never accepted: the move can leave the
            # rate bounds, and the QP step that restores them predicts an increase, which
            # would pass the test (on the unicycle plans 7 % above IPOPT's were accepted)
            out1[4] = ca.if_else(moved, ca.inf, out1[4])
        first = ca.Function(f"{name}_first", S + extra, out1 + [keep]
                            + ([H1] if reuse else []))
        fc, gc = gradient(sU, sP)[:2]
        advance = ca.Function(f"{name}_step", S + [sH],
                              step(fc, gc, model(sH) if active_rho else sH) + [sH])
        kept = [sH]
    stay = ca.Function(f"{name}_stay", S + kept, [sU, slx, slg, sstep, srel] + kept)
    maybe = ca.Function.if_else(f"{name}_maybe", stay, advance)

    off = g0(Pm)
    extra_in = [ca.MX.sym("H0", n, n), ca.MX.sym("fresh")] if reuse else []
    budget = ca.MX.sym("budget") if reuse else None
    state = list(first(Uk, Pm, lbx, ubx, lbg, ubg, lx, lg, off, 0, 0, *extra_in))
    extra_out = [state.pop()] if reuse else []
    count = ca.MX(1)
    for _ in range(iterations - 1):
        Ui, lxi, lgi, stepi, rel, *Hi = state
        done = ca.logic_or(rel <= tol, rel != rel)  # accepted, or no use going on
        if reuse:  # this call's budget of steps spent
            done = ca.logic_or(done, count >= budget)
        state = maybe(done, Ui, Pm, lbx, ubx, lbg, ubg, lxi, lgi, off, stepi, rel, *Hi)
        count = count + 1 - done
    Uk, lx, lg, step_size, rel = state[:5]
    f = objective(Uk, Pm)
    # NaN when any output is not finite (0 * inf and 0 * NaN are NaN; no fast-math flags,
    # so the compiler keeps them)
    rel = rel + 0 * (ca.sum1(Uk) + ca.sum1(lx) + ca.sum1(lg) + f)
    return ca.Function(name, ins + [tol] + extra_in + ([budget] if reuse else []),
                       [Uk, f, lx, lg, step_size, rel, count] + extra_out,
                       [str(v.name()) for v in ins] + ["tol"]
                       + (["H0", "fresh", "budget"] if reuse else []),
                       ["x", "f", "lam_x", "lam_g", "step", "rel", "iter"]
                       + (["H"] if reuse else []))


class SQPSolver:
    """The compiled SQP behind the single-shooting interface (:mod:`..solvers`).

    With ``reuse`` (:func:`sqp_function`) a solve starts from the exact Hessian of the
    previous one, shifted by a stage like the plan (the controller calls the solver once
    per control step with the shifted plan; :meth:`forget` drops it), and takes a fresh
    one only every ``refresh_every``-th solve, after a solve that needed more than
    ``refresh_after`` steps, or when the solve with the kept one failed within
    ``stale_iterations`` steps (then it is solved again from the same start;
    ``iter_count`` counts the steps of both). The chord steps converge to the same KKT
    point whichever positive definite Hessian they keep; the Hessian only sets how fast.
    """

    def __init__(self, nlp: dict, iterations: int = ITERATIONS,
                 decrease_tol: float | None = None, oracle: ca.Function | None = None,
                 name: str | None = None, flags=FLAGS, avoid_stack: bool = False,
                 nu: int | None = None, refresh_every: int = 1, refresh_after: int = 0,
                 stale_iterations: int | None = None, needs=None, **loop):
        """``loop``: the other keywords of :func:`sqp_function`; ``flags``: the compiler's;
        ``avoid_stack``: CasADi's code generator keeps work values in its work array, not
        in local variables (see :data:`STAGES_FLAGS`); ``nu``: inputs per stage (the
        shift of a kept Hessian, with ``reuse``); ``stale_iterations``: the steps a solve
        with a kept Hessian may take before it is solved again with a fresh one (default
        ``iterations``); ``needs``: ``() -> tuple | None``, the
        libraries the generated code calls into (linker arguments; built on demand, also
        when the cached library has to be rebuilt), None if they cannot be built."""
        link = daqp_link()
        if link is None:
            raise ConfigError("the SQP solver needs CasADi's DAQP (headers and "
                              "libdaqpstat.a)")
        name = name or ("nmpc_sqp" if iterations > 1 else "nmpc_rti")
        self.iterations = int(iterations)
        self.decrease_tol = (DECREASE_TOL if iterations > 1 else np.inf) \
            if decrease_tol is None else float(decrease_tol)
        opts = {"with_header": False, "avoid_stack": bool(avoid_stack)}
        # built only when its C is to be generated: a library of the same recipe in the
        # cache is loaded without it (cache.recalled)
        generate = generate_to(name, lambda: [sqp_function(nlp, self.iterations, name,
                                                           oracle, **loop)], opts)
        recipe = _recipe(nlp, self.iterations, name, oracle, loop, opts)

        def build():
            extra = () if needs is None else needs()
            if extra is None:
                return None
            libs = compile_cached([(name, generate, recipe)], tuple(flags) + link[0],
                                  tuple(link[1]) + tuple(extra))
            return None if libs is None else libs[name]

        so = build()
        ext = None if so is None else load(name, so, build)
        if ext is None:
            raise ConfigError("the SQP solver needs a C compiler (its library could not "
                              "be built or loaded)")
        self.function = ext
        self.compiled = True
        self.bind()
        self._stats: dict = {}
        self.reuse = "H0" in self._in
        if self.reuse and not nu:
            raise ConfigError("an SQP that keeps its Hessian needs nu (the shift)")
        self.nu, self.refresh_every, self.refresh_after = nu, refresh_every, refresh_after
        self.stale_iterations = self.iterations if stale_iterations is None else \
            min(int(stale_iterations), self.iterations)
        self._kept = False  # with reuse: H0 holds the previous solve's Hessian, shifted
        self._age = 0  # solves since the last fresh Hessian
        self.fresh_count = 0  # solves that evaluated the exact Hessian
        self.stale_failed = 0  # ... of them because the kept one did not do
        self.stale_why: dict = {}  # ... and why not (the failure status, counted)

    def bind(self, inputs: dict | None = None, outputs: dict | None = None) -> None:
        """A buffer of its own for the compiled function, reading its inputs from and
        writing its outputs into the arrays ``inputs`` and ``outputs`` (by name; the
        others, and all when None, are new arrays): a batch of runs binds each run's
        solver to its row of the batch's arrays (:mod:`obsanalysis.runtime.compiled_step`)."""
        ext = self.function
        self._buf, self._eval = ext.buffer()
        self._in = {k: np.zeros(ext.nnz_in(i)) for i, k in enumerate(ext.name_in())}
        self._out = {k: np.zeros(ext.nnz_out(i)) for i, k in enumerate(ext.name_out())}
        self._in.update(inputs or {})
        self._out.update(outputs or {})
        for i, k in enumerate(ext.name_in()):
            self._buf.set_arg(i, memoryview(self._in[k]))
        for i, k in enumerate(ext.name_out()):
            self._buf.set_res(i, memoryview(self._out[k]))
        self._in["tol"][0] = self.decrease_tol if np.isfinite(self.decrease_tol) else 0.0

    def fork(self, inputs: dict | None = None, outputs: dict | None = None) -> SQPSolver:
        """The same compiled solver with a buffer and a memory of its own (:meth:`bind`):
        one per run of a batch, so that runs solved in turn share nothing but the code."""
        other = copy.copy(self)
        other.bind(inputs, outputs)
        other._stats, other.stale_why = {}, {}
        other._kept, other._age = False, 0
        other.fresh_count = other.stale_failed = 0
        return other

    def stats(self) -> dict:
        return self._stats

    def forget(self):
        """Drop the kept Hessian (the controller's warm start was dropped, or a new run
        begins: a run must not depend on the runs before it)."""
        self._kept = False
        self._age = 0

    def _keep(self):
        """The Hessian just used, shifted one stage on (the last stage's block repeated)."""
        n, k = self._in["x0"].size, self.nu
        H = self._out["H"].reshape(n, n, order="F")
        S = np.zeros((n, n))
        S[:n - k, :n - k] = H[k:, k:]
        S[n - k:, n - k:] = H[n - k:, n - k:]
        self._in["H0"][:] = S.ravel(order="F")
        self._kept = True

    def _run(self, fresh: bool):
        self._in["fresh"][0] = float(fresh)
        self._in["budget"][0] = float(self.iterations if fresh else self.stale_iterations)
        self._eval()
        return self._buf.ret(), float(self._out["rel"][0]), int(self._out["iter"][0])

    def __call__(self, *, x0, p, lbx, ubx, lbg, ubg, lam_x0=None, lam_g0=None) -> dict:
        i, o = self._in, self._out
        i["x0"][:], i["p"][:], i["lbx"][:], i["ubx"][:] = x0, p, lbx, ubx
        i["lbg"][:], i["ubg"][:] = lbg, ubg
        i["lam_x0"][:] = 0.0 if lam_x0 is None else lam_x0
        i["lam_g0"][:] = 0.0 if lam_g0 is None else lam_g0
        if not self.reuse:
            self._eval()
            flag, rel, iters = self._buf.ret(), float(o["rel"][0]), int(o["iter"][0])
        else:
            fresh = not self._kept or self._age + 1 >= self.refresh_every
            flag, rel, iters = self._run(fresh)
            if not fresh and not (flag == 0 and rel <= self.decrease_tol):
                # the kept Hessian did not do: again from the same start with the exact one
                why = self._why(flag, rel, self.stale_iterations).split(" (")[0]
                self.stale_why[why] = self.stale_why.get(why, 0) + 1
                flag, rel, more = self._run(True)
                iters, fresh = iters + more, True
                self.stale_failed += 1
            self._age = 0 if fresh else self._age + 1
            self.fresh_count += fresh
            if np.isfinite(o["H"]).all():
                self._keep()
            else:
                self._kept = False
            if self.refresh_after and iters > self.refresh_after:
                self._age = self.refresh_every  # the next solve takes a fresh one
        ok = flag == 0 and rel <= self.decrease_tol
        self._stats = {"success": ok, "iter_count": iters,
                       "return_status": "converged" if ok else self._why(flag, rel)}
        return {"x": o["x"].copy(), "f": float(o["f"][0]), "lam_x": o["lam_x"].copy(),
                "lam_g": o["lam_g"].copy()}

    def _why(self, flag: int, rel: float, steps: int | None = None) -> str:
        """Why a solve of ``steps`` steps (default ``iterations``) was not accepted."""
        steps = self.iterations if steps is None else steps
        if flag:
            return f"QP failed (flag {flag})"
        if rel != rel:
            return "non-finite iterate"
        if rel == np.inf:
            return f"infeasible iterate after {steps} iterations"
        return (f"not converged in {steps} iterations (predicted relative "
                f"decrease {rel:.2g})")


def _recipe(nlp: dict, iterations: int, name: str, oracle, loop: dict,
            opts: dict) -> bytes | None:
    """What :func:`sqp_function`'s C is generated from, as one hash: the NLP's and the
    oracle's serialisations, the loop's options (a Function, the stage libraries' external
    ones too, by its serialisation) and the code generator's options. None when a piece
    cannot be serialised: then there is no memo, and the C itself is the key (a name would
    not do: the stage functions fold a run's constant parameters in, which the NLP's
    serialisation does not show)."""
    def piece(v) -> bytes:
        return v.serialize().encode() if isinstance(v, ca.Function) else repr(v).encode()

    try:
        h = hashlib.sha256(piece(ca.Function("nlp", [nlp["x"], nlp["p"]],
                                             [nlp["f"], nlp["g"]])))
        for k, v in sorted({**loop, "oracle": oracle}.items()):
            h.update(f"\0{k}=".encode() + piece(v))
        h.update(repr((int(iterations), name, sorted(opts.items()))).encode())
    except (RuntimeError, TypeError, KeyError):
        return None
    return h.digest()


class Resumed:
    """The attempt after an unaccepted solve of :class:`SQPSolver` ``sqp``: the same
    solver from the iterate and multipliers where that solve stopped, up to ``rounds``
    more calls of :data:`ITERATIONS` steps each, until one is accepted (the same test, so
    an accepted plan is a KKT point as any). Not resumed: a solve that stopped at a
    non-finite or infeasible iterate (nothing to go on from)."""

    def __init__(self, sqp: SQPSolver, rounds: int = RESUME_ROUNDS):
        self.sqp, self.rounds = sqp, int(rounds)
        self._stats: dict = {}

    def stats(self) -> dict:
        return self._stats

    def __call__(self, *, x0, p, lbx, ubx, lbg, ubg, lam_x0=None, lam_g0=None) -> dict:
        o, iters = self.sqp._out, 0
        st = {"success": False, "iter_count": 0,
              "return_status": "not resumed (no finite iterate to go on from)"}
        sol = {"x": o["x"].copy(), "f": float(o["f"][0]), "lam_x": o["lam_x"].copy(),
               "lam_g": o["lam_g"].copy()}
        for _ in range(self.rounds):
            if not np.isfinite(o["rel"][0]) or not np.isfinite(o["x"]).all():
                break
            sol = self.sqp(x0=o["x"].copy(), p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg,
                           lam_x0=o["lam_x"].copy(), lam_g0=o["lam_g"].copy())
            st = self.sqp.stats()
            iters += st["iter_count"]
            if st["success"]:
                break
        self._stats = {**st, "iter_count": iters}
        return sol


def make_stages(pb, nlp: dict, fixed_p=None, **options) -> SQPSolver:
    """The compiled SQP with derivatives assembled per stage (``"sqp-stages"``).

    For models whose whole-rollout Hessian CasADi cannot compile (the 18-state fish):
    the first step of each solve takes the exact gradient and Hessian from
    :func:`~obsanalysis.nmpc.derivatives.gauss_newton` (``exact=True``), the later ones
    the gradient by adjoints (:func:`~obsanalysis.nmpc.derivatives.rollout_gradient`)
    with that Hessian kept; the options are :data:`STAGES_LOOP` (``options`` override
    them, and so does ``decrease_tol``, default :data:`STAGES_DECREASE_TOL`). Constant
    parameters (``fixed_p``, NaN where set per stage) are folded into
    the stage functions. The stage Hessian of the dynamics
    (:func:`~obsanalysis.nmpc.derivatives.stage_hessian`, most of the compile time) is
    compiled into a library of its own, named by its content, which the SQP's library
    calls (:data:`STAGES_FLAGS`). ``pb`` is the :class:`~obsanalysis.nmpc.problem.Problem`.
    """
    F, L = pb.F, pb.stage_cost()
    if fixed_p is not None:
        F, L = _fold(F, 2, fixed_p), _fold(L, 2, fixed_p)
    loop = {"decrease_tol": STAGES_DECREASE_TOL, **STAGES_LOOP, **options}
    grad = rollout_gradient(F, L, pb.N)
    name = loop.pop("name", "nmpc_sqp_stages")
    # named by the dynamics it differentiates (a short hash, where the Hessian's own
    # serialisation is megabytes): the same model's O1 and O2 libraries share one build,
    # and with the step length a parameter (pb.step) so do builds of every dt
    Fh, dt = F, None
    if pb.step is not None:
        Fh, dt = pb.step
        if fixed_p is not None:
            Fh = _fold(Fh, 2, np.append(np.asarray(fixed_p, float), np.nan))
    hess = stage_hessian(Fh, "stage_hess_" + hashlib.sha256(
        Fh.serialize().encode()).hexdigest()[:16])
    # the convexification depends on the plan's size only: one library for every metric
    # (the fish's O1 and O2 share its 30 x 30 factorisation, a third of each SQP's C)
    convex = convexify_function(pb.N * pb.nu, loop.get("scaled", False))
    shared = (hess, convex)
    for i, flags in enumerate(STAGES_FLAGS):
        lib = {}

        def needs(flags=flags, lib=lib):
            """The libraries of the stage Hessian and of the convexification (each
            compiled once, cached; linked by path). Generated again only when a library
            it built is gone or damaged (generating the stage Hessian's C is not free
            for the fish)."""
            if "args" in lib and all(library_intact(so) for so in lib["so"].values()):
                return lib["args"]
            lib["so"] = {}
            for fn in shared:
                generate = generate_to(fn.name(), [fn], {"with_header": False,
                                                         "avoid_stack": True})
                libs = compile_cached([(fn.name(), generate)], flags)
                if libs is None:
                    return None
                lib["so"][fn.name()] = libs[fn.name()]
            sos = list(lib["so"].values())
            lib["args"] = (*map(str, sos), f"-Wl,-rpath,{sos[0].parent}")
            return lib["args"]

        try:
            if needs() is None:
                raise ConfigError("the stage Hessian could not be compiled")
            ext = {fn.name(): ca.external(fn.name(), str(lib["so"][fn.name()]))
                   for fn in shared}
            gn = gauss_newton(F, L, pb.N, exact=True,
                              hess_dyn=_at_step(ext[hess.name()], dt))
            return SQPSolver(nlp, oracle=gn.oracle, gradient=grad, name=name, flags=flags,
                             avoid_stack=True, nu=pb.nu, needs=needs,
                             convex=ext[convex.name()], **loop)
        except ConfigError:
            if i == len(STAGES_FLAGS) - 1:
                raise


def _at_step(hess: ca.Function, dt: float | None) -> ca.Function:
    """``(x, u, p, lam) ->`` the stage Hessian ``hess`` at step length ``dt`` (the last
    parameter of a Hessian generated from :func:`~obsanalysis.runtime.dynamics.rk4_step_dt`);
    ``hess`` itself when ``dt`` is None (generated with the step built in)."""
    if dt is None:
        return hess
    args = [ca.MX.sym(hess.name_in(i), hess.size_in(i) if i != 2 else
                      (hess.size1_in(2) - 1, 1)) for i in range(4)]
    x, u, p, lam = args
    return ca.Function(hess.name() + "_at_step", args,
                       [hess(x, u, ca.vertcat(p, ca.MX(float(dt))), lam)])


def primary(name: str, build) -> tuple[SQPSolver, bool]:
    """``"sqp"`` (CasADi's derivatives of the whole rollout), ``"rti"`` (the same, one
    step per control step) or ``"sqp-stages"`` (:func:`make_stages`) as a primary solver
    (:func:`obsanalysis.nmpc.solvers.primary`)."""
    if name in ("sqp", "rti"):
        if name == "rti":
            return SQPSolver(build.nlp, iterations=1), True
        return SQPSolver(build.nlp, iterations=ITERATIONS, **SQP_LOOP), True
    return make_stages(build.problem, build.nlp, build.fixed_p), True
