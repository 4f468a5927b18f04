"""The compiled SQP on stage-assembled derivatives (``solver = "sqp-stages"``).

Fast: its pieces interpreted (the scaled convexification, the adjoint gradient, the fish's
stage-assembled Hessian against CasADi's own) and a compiled unicycle closed loop (small
stage functions, seconds to compile). Slow: the fish's accepted plans against IPOPT (its
library takes about 90 s to compile on an empty cache).
"""

from __future__ import annotations

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from obsanalysis.codegen import model_functions
from obsanalysis.models import load_model
from obsanalysis.nmpc import presets
from obsanalysis.nmpc.derivatives import (
    _fold,
    convexified,
    gauss_newton,
    rollout_gradient,
)
from obsanalysis.runtime.closed_loop import build, resolve, simulate
from obsanalysis.runtime.dynamics import rk4_step
from obsanalysis.settings import make_settings

sys.path.insert(0, str(Path(__file__).parent))

from nmpc_records import accepted_plans  # noqa: E402


def test_scaled_convexification_keeps_positive_definite_and_repairs_indefinite():
    """Badly scaled (diagonal 1e-2 .. 1e4, like the fish's): a positive definite matrix is
    kept, an indefinite one becomes positive definite."""
    rng = np.random.default_rng(11)
    n = 6
    H = ca.SX.sym("H", n, n)
    fn = ca.Function("c", [H], [convexified(H, scaled=True)])
    s = np.diag(10.0 ** np.linspace(-1, 2, n))
    M = rng.normal(size=(n, n))
    pd = s @ (M @ M.T + 0.5 * np.eye(n)) @ s
    np.testing.assert_allclose(np.array(fn(pd)), pd, rtol=1e-9, atol=1e-12)
    for _ in range(5):
        S = rng.normal(size=(n, n))
        ind = s @ (S + S.T) @ s
        assert np.linalg.eigvalsh(ind).min() < 0
        out = np.array(fn(ind))
        np.testing.assert_allclose(out, out.T, atol=1e-9 * np.abs(out).max())
        assert np.linalg.eigvalsh(out).min() > 0
    assert np.all(np.isfinite(np.array(fn(np.zeros((n, n))))))


def _stage_cost(mf, metric="O1"):
    from obsanalysis.nmpc import Problem

    pb = Problem(rk4_step(mf.f, 0.2, 2), mf, metric, 6, np.ones(mf.nu))
    return pb.F, pb.stage_cost()


def test_adjoint_gradient_equals_the_forward_sensitivities():
    mf = model_functions(load_model("unicycle"))
    F, L = _stage_cost(mf, "O2")
    N = 6
    gn, adj = gauss_newton(F, L, N), rollout_gradient(F, L, N)
    rng = np.random.default_rng(2)
    U = 0.3 * rng.normal(size=mf.nu * N)
    x0 = np.zeros(mf.nx)
    x0[list(mf.position)] = (2.0, -1.0)
    p = np.concatenate([x0, np.zeros(mf.nu), [0.4], np.tile(mf.p_default, N)])
    f1, g1 = gn.grad_f(U, p)
    f2, g2 = adj(U, p)
    assert abs(float(f1) - float(f2)) <= 1e-12 * max(1.0, abs(float(f1)))
    np.testing.assert_allclose(np.array(g2), np.array(g1), rtol=1e-9, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("metric", ["O1", "O2"])
def test_fish_stage_oracle_equals_casadis_own_derivatives(metric):
    """What the fish's SQP is given (stage functions with the constant parameters folded,
    interpreted here): f, gradient and exact Hessian equal CasADi's, of the whole rollout,
    at a random point (6-12 s each, CasADi's Hessian of the rollout; sqp-stages is not a
    default, so its tests are in the slow tier)."""
    run = resolve(make_settings(**{"model": "fish", "target": "static",
                                   "metric": metric, "alpha": 0.6, "duration": 3.0,
                                   "solver": "ipopt"}))
    c = run.settings
    nm = build(run).nmpc
    pb, nlp = nm.problem, nm._ipopt_build[0]
    F, L = _fold(pb.F, 2, nm.fixed_p), _fold(pb.stage_cost(), 2, nm.fixed_p)
    oracle = gauss_newton(F, L, pb.N, exact=True).oracle
    adj = rollout_gradient(F, L, pb.N)
    H, g = ca.hessian(nlp["f"], nlp["x"])
    ref = ca.Function("ref", [nlp["x"], nlp["p"]], [nlp["f"], g, H])
    rng = np.random.default_rng(5)
    s = c.scenario
    U = np.tile(s.u0, c.N) + 1e-3 * rng.normal(size=3 * c.N)
    p_stage = np.tile(np.asarray(nm.fixed_p)[:, None], (1, c.N))
    p_stage[np.isnan(p_stage)] = 0.01
    p = nm.layout.pack(s.x0, s.u0, 0.6, p_stage)
    fe, ge, He = (np.array(v) for v in ref(U, p))
    f, gs, Hs = (np.array(ca.densify(v)) for v in oracle(U, p))
    assert abs(f - fe).max() <= 1e-10 * abs(fe).max()
    np.testing.assert_allclose(gs, ge, rtol=1e-8, atol=1e-10 * np.abs(ge).max())
    np.testing.assert_allclose(np.array(adj(U, p)[1]), ge, rtol=1e-8,
                               atol=1e-10 * np.abs(ge).max())
    assert np.abs(Hs - He).max() <= 1e-8 * np.abs(He).max()


def _check_local_minima(nm, records, every, rel_tol, bound_tol):
    """IPOPT at tol 1e-10 started from each accepted plan ends at its objective within
    ``rel_tol`` (relative); the plans keep the bounds and rate bounds."""
    from obsanalysis.nmpc.solvers.ipopt import make, options

    opts = options(300, 1e-10)
    opts["ipopt"].update(warm_start_init_point="no", bound_push=1e-9, bound_frac=1e-9)
    ref = make(nm._ipopt_build[0], opts)
    f = ref.get_function("nlp_f")
    gaps = []
    for args, plan, _ in records[::every]:
        u_prev = nm.layout.unpack(args["p"])["u_prev"]
        rates = np.diff(np.vstack([u_prev, plan.reshape(nm.N, nm.nu)]), axis=0).ravel()
        for lo, v, hi in ((args["lbx"], plan, args["ubx"]), (args["lbg"], rates, args["ubg"])):
            assert np.all(v >= lo - bound_tol) and np.all(v <= hi + bound_tol)
        sol = ref(**dict(args, x0=plan, lam_x0=0, lam_g0=0))
        assert ref.stats()["success"]
        fs, fr = float(f(plan, args["p"])), float(sol["f"])
        gaps.append((fs - fr) / abs(fr))
    assert max(gaps) <= rel_tol, gaps
    return np.array(gaps)


@pytest.mark.slow  # two 8 s closed loops (5-10 s each) of the fish's solver on the unicycle
@pytest.mark.parametrize("metric, alpha", [("O1", 0.05), ("O2", 0.4)])
def test_sqp_stages_on_the_unicycle_accepts_local_minima(metric, alpha):
    """The same solver on a small model, with the unicycle SQP's acceptance test (1e-6):
    every fourth accepted plan after the first is a local minimum (IPOPT from it gains at
    most 1e-5, relative) and keeps the bounds. The first solve starts at rest, where the
    cost has almost no gradient in the turn rate and negative curvature (either turn
    raises |det O_p|): there the Jacobi-scaled convexification makes the first step so
    short that it passes the test, 0.8-1 % above IPOPT's objective (the unicycle's own
    SQP, unscaled, takes 5 steps there); from the second solve on the gaps are below
    3e-7. The Hessian is fresh every solve here (``reuse`` off): kept from that first
    solve at rest, it makes the second one stop 1.5e-3 short (the fish's kept Hessians
    are judged on the fish, in the slow test below and benchmarks/bench_fish.py)."""
    from obsanalysis.nmpc.solvers.sqp import STAGES_LOOP, make_stages

    run = resolve(make_settings(**{"model": "unicycle", "metric": metric,
                                   "alpha": alpha, "duration": 8.0,
                                   "solver": "sqp-stages"}))
    c = run.settings
    nm = build(run).nmpc
    nm.solver = make_stages(nm.problem, nm._ipopt_build[0], nm.fixed_p, decrease_tol=1e-6,
                            reuse=False)
    nm, records = accepted_plans(run, "sqp-stages")
    assert len(records) >= c.steps // 2
    _check_local_minima(nm, records[1:], 4, 1e-5, 10 * STAGES_LOOP["viol_tol"])


def test_a_kept_hessian_is_shifted_and_refreshed():
    """``reuse``: a solve starts from the previous one's Hessian moved one stage on (the
    last stage's block repeated), and takes a fresh one every ``refresh_every``-th solve
    (unicycle O2, 8 s)."""
    from obsanalysis.nmpc.solvers.sqp import make_stages

    run = resolve(make_settings(**{"model": "unicycle", "metric": "O2", "alpha": 0.4,
                                   "duration": 8.0, "solver": "sqp-stages"}))
    c = run.settings
    nm = build(run).nmpc
    nm.solver = sv = make_stages(nm.problem, nm._ipopt_build[0], nm.fixed_p,
                                 refresh_every=3)
    assert sv.reuse
    s, _ = simulate(c)
    n = s["solver"]["n_solves"]
    assert s["solver"]["failures"] == 0
    assert n / 3 <= sv.fresh_count < n and sv.fresh_count >= sv.stale_failed
    k, N = nm.nu, nm.N
    H = np.arange((k * N) ** 2, dtype=float).reshape(k * N, k * N)
    sv._out["H"][:] = H.ravel(order="F")
    sv._keep()
    S = sv._in["H0"].reshape(k * N, k * N, order="F")
    np.testing.assert_array_equal(S[:-k, :-k], H[k:, k:])
    np.testing.assert_array_equal(S[-k:, -k:], H[-k:, -k:])
    assert not S[:-k, -k:].any() and not S[-k:, :-k].any()


def test_a_kept_hessian_gets_a_budget_of_steps_then_a_fresh_one():
    """``stale_iterations``: a solve with the kept Hessian stops after that many steps
    (a switch in the compiled loop), and one that was not accepted by then is solved
    again from its start with a fresh Hessian and the whole budget (unicycle O2, 8 s)."""
    from obsanalysis.nmpc.solvers.sqp import SQPSolver, make_stages

    run = resolve(make_settings(**{"model": "unicycle", "metric": "O2", "alpha": 0.4,
                                   "duration": 8.0, "solver": "sqp-stages"}))
    nm = build(run).nmpc
    nm.solver = sv = make_stages(nm.problem, nm._ipopt_build[0], nm.fixed_p,
                                 refresh_every=1000, stale_iterations=2)
    calls = []
    run_once = SQPSolver._run

    def spy(self, fresh):
        out = run_once(self, fresh)
        calls.append((fresh, out[2], out[0] == 0 and out[1] <= self.decrease_tol))
        return out

    SQPSolver._run = spy
    try:
        s, _ = simulate(run.settings)
    finally:
        SQPSolver._run = run_once
    stale = [(its, ok) for fresh, its, ok in calls if not fresh]
    assert stale and max(its for its, _ in stale) == 2  # the budget, and no more
    assert any(not ok for _, ok in stale) and any(ok for _, ok in stale)
    assert sv.stale_failed == sum(not ok for _, ok in stale)
    assert set(sv.stale_why) <= {"not converged in 2 iterations",
                                 "infeasible iterate after 2 iterations"}
    assert max(its for fresh, its, _ in calls if fresh) > 2  # a fresh one: the whole budget
    assert s["solver"]["failures"] == 0


def test_the_staged_sqp_is_the_fishs_default_and_can_be_asked_for_by_name():
    """``auto``'s pick above :data:`~obsanalysis.nmpc.presets.AUTO_MAX_NX` states on O1
    and O2 (presets.AUTO_STAGES), FATROP and IPOPT after it; by name on any model."""
    assert presets.primary("auto", "O1", 18) == ["sqp-stages", "fatrop-stages",
                                                 "ipopt-stages", "ipopt"]
    assert presets.primary("sqp-stages", "O2", 3) == ["sqp-stages"]
    from obsanalysis.errors import ConfigError

    with pytest.raises(ConfigError, match="sqp-stages"):
        presets.primary("sqp-stages", "O3", 18)


@pytest.mark.slow
@pytest.mark.parametrize("metric, alpha", [("O1", 0.6), ("O2", 0.4)])
def test_fish_sqp_stages_accepts_local_minima(metric, alpha):
    """On the fish: over a 20 s closed loop every fourth accepted plan is a local
    minimum of the NLP (IPOPT at tol 1e-10 from it gains at most 1e-4, relative; the
    acceptance test is a predicted decrease of 1e-6, the Hessian kept across steps) and
    keeps the bounds."""
    from obsanalysis.nmpc.solvers.sqp import STAGES_LOOP

    run = resolve(make_settings(**{"model": "fish", "target": "static",
                                   "metric": metric, "alpha": alpha,
                                   "duration": 20.0, "solver": "sqp-stages"}))
    c = run.settings
    nm, records = accepted_plans(run, "sqp-stages")
    assert len(records) >= c.steps - 2
    # a solve whose kept Hessian did not do is solved again with a fresh one: both count
    assert max(it for *_, it in records) <= nm.solver.iterations * (1 + nm.solver.reuse)
    _check_local_minima(nm, records, 4, 1e-4, 10 * STAGES_LOOP["viol_tol"])


def test_the_metrics_of_one_plan_size_share_the_convexification_library():
    """The convexification is a library of its own, named by its content: the O1 and the
    O2 SQP (unicycle, sqp-stages) compile it once and both link that one, and its compiled
    result is the interpreted one's (a positive definite matrix from an indefinite one)."""
    import subprocess

    from obsanalysis.nmpc import cache
    from obsanalysis.nmpc.solvers.sqp import STAGES_LOOP, convexify_function, make_stages

    used = {}
    for metric in ("O1", "O2"):
        run = resolve(make_settings(**{"model": "unicycle", "metric": metric, "alpha": 0.4,
                                       "duration": 2.0, "solver": "sqp-stages"}))
        nm = build(run).nmpc
        start = len(cache.USED)
        make_stages(nm.problem, nm._ipopt_build[0], nm.fixed_p)
        used[metric] = set(cache.USED[start:])
    convex = {m: {n for n in names if n.startswith("sqp_convexify_")} for m, names in
              used.items()}
    assert len(convex["O1"]) == 1 and convex["O1"] == convex["O2"]
    sqps = {m: [n for n in names if n.startswith("nmpc_sqp_stages_")] for m, names in
            used.items()}
    assert len(sqps["O1"]) == len(sqps["O2"]) == 1 and sqps["O1"] != sqps["O2"]
    (lib,) = convex["O1"]
    for m in ("O1", "O2"):  # each SQP library calls into the shared one
        dyn = subprocess.run(["readelf", "-d", str(cache.cache_dir() / sqps[m][0])],
                             capture_output=True, text=True, check=True).stdout
        assert any(lib in ln for ln in dyn.splitlines() if "(NEEDED)" in ln), dyn
    n = nm.N * nm.nu
    fn = convexify_function(n, STAGES_LOOP["scaled"])
    ext = ca.external(fn.name(), str(cache.cache_dir() / lib))
    rng = np.random.default_rng(3)
    A = rng.normal(size=(n, n))
    H = A + A.T - 2 * np.eye(n)  # indefinite
    assert np.linalg.eigvalsh(H).min() < 0
    M = np.asarray(ext(H))
    np.testing.assert_allclose(M, np.asarray(fn(H)), rtol=1e-12, atol=1e-12)
    assert np.linalg.eigvalsh((M + M.T) / 2).min() > 0
