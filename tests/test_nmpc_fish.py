"""Stage-wise Hessians of the NMPC cost (``gauss_newton``; ``solver = "ipopt-stages"``).

For a LINEAR prediction model the dynamics have no curvature, so the generalized
Gauss-Newton (GGN) Hessian ``sum_k G_k^T Hess l_k G_k`` must equal the exact Hessian of
the single-shooting cost. With the second-order adjoint term (``exact=True``, what the
fish's default uses) it equals the exact Hessian for a nonlinear model too.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from obsanalysis.codegen import model_functions
from obsanalysis.models import load_model
from obsanalysis.nmpc import NMPC, compiled_functions, gauss_newton

N = 6


def linear_model(nx, nu, npar, seed=0):
    """``F(x, u, p) = A x + B u + C p``: no curvature."""
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.normal(size=(nx, nx))
    B = 0.3 * rng.normal(size=(nx, nu))
    C = 0.05 * rng.normal(size=(nx, npar))
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
    return ca.Function("F_lin", [x, u, p], [A @ x + B @ u + C @ p])


def point(mf, rng):
    nx, nu = mf.nx, mf.nu
    x0 = np.zeros(nx)
    x0[list(mf.position)] = (2.0, -1.5)
    x0 += 0.1 * rng.normal(size=nx)
    p_stage = np.tile(np.asarray(mf.p_default, float)[:, None], (1, N))
    p = np.concatenate([x0, np.zeros(nu), [0.4], p_stage.T.ravel()])
    U = 0.2 * rng.normal(size=nu * N)
    return U, p


@pytest.fixture(scope="module")
def unicycle():
    return model_functions(load_model("unicycle"))


@pytest.mark.parametrize("metric", ["O1", "O2"])
def test_ggn_equals_exact_hessian_for_a_linear_model(unicycle, metric):
    mf = unicycle
    F = linear_model(mf.nx, mf.nu, mf.np)
    nm = NMPC(F, mf, metric, N, 0.2, [-1.0] * mf.nu, [1.0] * mf.nu, [1.0] * mf.nu,
              solver="ipopt-gn")  # a dropped name: runs "ipopt-stages"
    assert nm.solver_name == "ipopt-stages"
    gn_hess = nm.solver.get_function("nlp_hess_l")   # the option handed to IPOPT
    exact_hess = nm.ipopt.get_function("nlp_hess_l")       # CasADi's exact Hessian
    gn_grad = nm.solver.get_function("nlp_grad_f")
    exact_grad = nm.ipopt.get_function("nlp_grad_f")
    rng = np.random.default_rng(1)
    lam_g = np.zeros(mf.nu * N)
    for _ in range(3):
        U, p = point(mf, rng)
        for lam_f in (1.0, 0.37):
            Hg = np.array(ca.densify(gn_hess(U, p, lam_f, lam_g)))
            He = np.array(ca.densify(exact_hess(U, p, lam_f, lam_g)))
            scale = max(1.0, np.abs(He).max())
            assert np.abs(Hg - He).max() <= 1e-8 * scale
        fg, gg = gn_grad(U, p)
        fe, ge = exact_grad(U, p)
        assert abs(float(fg) - float(fe)) <= 1e-10 * max(1.0, abs(float(fe)))
        np.testing.assert_allclose(np.array(gg), np.array(ge), rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("metric", ["O1", "O2"])
def test_ggn_hessian_is_symmetric_and_matches_the_cost(unicycle, metric):
    mf = unicycle
    F = linear_model(mf.nx, mf.nu, mf.np, seed=3)
    l = stage_cost(mf, metric)
    gn = gauss_newton(F, l, N)
    exact = exact_cost_hessian(F, l, mf)  # the same single-shooting cost, on the rollout
    rng = np.random.default_rng(2)
    for _ in range(3):
        Uv, p = point(mf, rng)
        H = np.array(ca.densify(gn.hessian(Uv, p)))
        np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-12 * max(1.0, np.abs(H).max()))
        He = np.array(exact(Uv, p))
        assert np.abs(H - He).max() <= 1e-8 * max(1.0, np.abs(He).max())


def test_ggn_is_not_offered_for_O3(unicycle):
    F = linear_model(unicycle.nx, unicycle.nu, unicycle.np)
    with pytest.raises(ValueError, match="ipopt-gn"):
        NMPC(F, unicycle, "O3", N, 0.2, [-1.0] * 2, [1.0] * 2, [1.0] * 2, solver="ipopt-gn")


def stage_cost(mf, metric):
    """``l(x, u, p, alpha) = alpha ||tau_e||^2 + (1 - alpha) O`` written out independently."""
    i, j = mf.position
    xs, us, ps, a = (ca.SX.sym("x", mf.nx), ca.SX.sym("u", mf.nu), ca.SX.sym("p", mf.np),
                     ca.SX.sym("a"))
    Om = mf.O1 if metric == "O1" else mf.O2
    return ca.Function("l", [xs, us, ps, a],
                       [a * (xs[i] ** 2 + xs[j] ** 2) + (1 - a) * Om(xs, us, ps)])


def exact_cost_hessian(F, l, mf):
    """The exact Hessian in U of the single-shooting cost, by CasADi on the whole rollout."""
    U = ca.SX.sym("U", mf.nu * N)
    P = ca.SX.sym("P", mf.nx + mf.nu + 1 + mf.np * N)
    x, cost = P[:mf.nx], 0
    pm = ca.reshape(P[mf.nx + mf.nu + 1:], mf.np, N)
    for k in range(N):
        uk = U[k * mf.nu:(k + 1) * mf.nu]
        x = F(x, uk, pm[:, k])
        cost = cost + l(x, uk, pm[:, k], P[mf.nx + mf.nu])
    return ca.Function("exact", [U, P], [ca.hessian(cost, U)[0]])


@pytest.mark.parametrize("metric", ["O1", "O2"])
def test_stagewise_exact_hessian_of_a_nonlinear_model(unicycle, metric):
    """``exact=True`` adds the dynamics' curvature back: the exact Hessian (nonlinear F)."""
    from obsanalysis.runtime.dynamics import rk4_step

    mf = unicycle
    F = rk4_step(mf.f, 0.2, 2)
    l = stage_cost(mf, metric)
    exact = exact_cost_hessian(F, l, mf)
    st = gauss_newton(F, l, N, exact=True)
    ggn = gauss_newton(F, l, N)
    rng = np.random.default_rng(4)
    Uv, p = point(mf, rng)
    He = np.array(exact(Uv, p))
    H = np.array(ca.densify(st.hessian(Uv, p)))
    assert np.abs(H - He).max() <= 1e-8 * max(1.0, np.abs(He).max())
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-12 * max(1.0, np.abs(H).max()))
    # the GGN differs here: it drops exactly that curvature
    assert np.abs(np.array(ca.densify(ggn.hessian(Uv, p))) - He).max() > 1e-6


def test_fish_stagewise_ipopt_has_the_exact_hessian():
    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.settings import make_settings

    run = resolve(make_settings(**{"model": "fish", "target": "static", "metric": "O1",
                               "alpha": 0.6, "duration": 3.0, "solver": "ipopt-stages"}))
    c = run.settings
    b = build(run)
    assert b.nmpc.solver_name == "ipopt-stages"
    rng = np.random.default_rng(5)
    U = np.tile(c.scenario.u0, c.N) + 1e-3 * rng.normal(size=3 * c.N)
    p = np.concatenate([c.scenario.x0, c.scenario.u0, [0.6], np.tile(b.mf.p_default, c.N)])
    args = (U, p, 0.7, np.zeros(3 * c.N))
    H = np.array(ca.densify(b.nmpc.solver.get_function("nlp_hess_l")(*args)))
    He = np.array(ca.densify(b.nmpc.ipopt.get_function("nlp_hess_l")(*args)))
    assert np.abs(H - He).max() <= 1e-8 * np.abs(He).max()
    g = np.array(b.nmpc.solver.get_function("nlp_grad_f")(U, p)[1])
    ge = np.array(b.nmpc.ipopt.get_function("nlp_grad_f")(U, p)[1])
    np.testing.assert_allclose(g, ge, rtol=1e-9, atol=1e-12 * np.abs(ge).max())


# -- "fatrop-stages": the stage-ordered NLP with derivatives assembled per stage ----------

@pytest.mark.parametrize("metric", ["O1", "O2", "O3"])
def test_staged_library_equals_casadis_own_nlp_functions(metric):
    """Every function of the compiled library (f, g, gradient, Jacobian, Hessian of the
    Lagrangian) equals CasADi's own on the same stage-ordered NLP, at random points and
    multipliers (unicycle: CasADi's expanded Hessian is small there)."""
    from obsanalysis.nmpc.solvers.fatrop import FatropSolver
    from obsanalysis.nmpc.transcriptions import MultipleShooting
    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.settings import make_settings

    run = resolve(make_settings(**{"model": "unicycle", "target": "static",
                               "metric": metric, "alpha": 0.3, "duration": 1.0}))
    c = run.settings
    b = build(run)
    ms = MultipleShooting(b.nmpc.problem)
    ref = FatropSolver(ms, 50, 1e-6).solver          # CasADi's derivatives of the NLP
    staged = FatropSolver(ms, 50, 1e-6, staged=True)
    assert staged.compiled
    rng = np.random.default_rng(7)
    nw, ng = ref.size1_in(0), ref.size1_out(2)
    for _ in range(3):
        w = rng.normal(size=nw) * 0.5
        if metric == "O3":  # keep the covariance states positive definite
            for k in range(c.N + 1):
                i = k * ms.stride + ms.nx + ms.nu
                w[i:i + 3] = [0.3, 0.05, 0.2]
        p = rng.normal(size=ms.pb.layout.size) * 0.05
        p[ms.pb.layout.slice("alpha")] = 0.3
        lam_f, lam_g = 0.7, rng.normal(size=ng)
        for name, extra in (("nlp_f", ()), ("nlp_g", ()), ("nlp_grad_f", ()),
                            ("nlp_jac_g", ()), ("nlp_hess_l", (lam_f, lam_g))):
            mine = staged.solver.get_function(name)(w, p, *extra)
            theirs = ref.get_function(name)(w, p, *extra)
            mine = mine if isinstance(mine, tuple) else (mine,)
            theirs = theirs if isinstance(theirs, tuple) else (theirs,)
            for a, e in zip(mine, theirs):
                a, e = np.array(ca.densify(a)), np.array(ca.densify(e))
                assert a.shape == e.shape, name
                assert np.abs(a - e).max() <= 1e-9 * max(1.0, np.abs(e).max()), name


def test_fish_fatrop_on_stages_agrees_with_ipopt():
    """``"fatrop-stages"``: the first solve from the reference start gives the same plan
    as the robust single-shooting IPOPT (same problem, both at tol 1e-6)."""
    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.settings import make_settings

    run = resolve(make_settings(**{"model": "fish", "target": "static", "metric": "O1",
                               "alpha": 0.6, "duration": 3.0,
                               "solver": "fatrop-stages"}))
    c = run.settings
    b = build(run)
    assert b.nmpc.solver_name == "fatrop-stages" and b.nmpc.solver.compiled
    p_stage = np.tile(np.asarray(b.mf.p_default, float)[:, None], (1, c.N))
    fast = b.nmpc.solve(np.asarray(c.scenario.x0), np.asarray(c.scenario.u0), 0.6, p_stage)
    assert fast.ok and not fast.retried, fast.status
    b.nmpc.reset()
    robust = b.nmpc.ipopt
    s = c.scenario
    sol = robust(x0=np.tile(s.u0, c.N), p=np.concatenate([s.x0, s.u0, [0.6],
                                                          p_stage.T.ravel()]),
                 lbx=b.nmpc.lbx, ubx=b.nmpc.ubx, lbg=b.nmpc.lbg, ubg=b.nmpc.ubg)
    assert robust.stats()["success"]
    plan = np.asarray(sol["x"]).reshape(c.N, 3)
    scale = np.asarray(c.nmpc.u_max) - np.asarray(c.nmpc.u_min)
    assert np.abs((fast.plan - plan) / scale).max() < 1e-3


def test_fish_fatrop_on_stages_that_never_returns_is_killed_and_goes_to_ipopt():
    """A FATROP solve past its time limit (what FATROP 1.1.8 does on NaN derivatives) is
    killed in its process; IPOPT solves the step, the result says so, and FATROP solves
    the next step again."""
    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.settings import make_settings

    run = resolve(make_settings(**{"model": "fish", "target": "static", "metric": "O1",
                               "alpha": 0.6, "duration": 3.0,
                               "solver": "fatrop-stages", "solver_timeout": 10.0}))
    c = run.settings
    nm = build(run).nmpc
    nm.reset()
    iso = nm.solver.isolated
    assert iso is not None and nm.solver.solver is iso
    p_stage = np.tile(np.asarray(nm.fixed_p)[:, None], (1, c.N))
    p_stage[np.isnan(p_stage)] = 0.0
    x0, u0 = np.asarray(c.scenario.x0), np.asarray(c.scenario.u0)
    assert nm.solve(x0, u0, 0.6, p_stage).ok
    iso.timeout, restarts = 0.0, iso.restarts
    try:
        res = nm.solve(x0, u0, 0.6, p_stage)
    finally:
        iso.timeout = c.nmpc.solver_timeout
    assert res.ok and res.retried and res.killed and "killed" in res.status
    assert iso.restarts == restarts + 1
    again = nm.solve(x0, u0, 0.6, p_stage)
    assert again.ok and not again.retried, again.status


def test_staged_derivatives_are_always_finite():
    """What FATROP sees is finite: NaN -> 0, +-inf and huge entries -> +-bound, the rest
    unchanged (evaluated interpreted and through generated C alike)."""
    from obsanalysis.nmpc import DERIVATIVE_BOUND as B
    from obsanalysis.nmpc import _finite

    x = ca.SX.sym("x", 5)
    fn = ca.Function("fin", [x], [_finite(ca.vertcat(1 / x[0], ca.sqrt(x[1]), 1e20 * x[2],
                                                     x[3], -1 / x[4]))])
    expect = [B, 0.0, B, 2.5, -B]
    np.testing.assert_array_equal(np.array(fn([0, -1, 1, 2.5, 0])).ravel(), expect)
    libs = compiled_functions([fn])
    if libs is not None:
        np.testing.assert_array_equal(np.array(libs["fin"]([0, -1, 1, 2.5, 0])).ravel(),
                                      expect)


def test_folded_parameters_give_the_same_function():
    from obsanalysis.nmpc import _fold

    x, p = ca.SX.sym("x", 2), ca.SX.sym("p", 3)
    fn = ca.Function("fn", [x, p], [ca.vertcat(p[0] * ca.sin(x[0]) + p[1] * x[1] ** 2,
                                               p[2] * x[0] + p[0] * p[1])])
    values = np.array([2.0, np.nan, -0.5])
    folded = _fold(fn, 1, values)
    xv, pv = np.array([0.3, -1.2]), np.array([2.0, 0.7, -0.5])
    np.testing.assert_allclose(np.array(folded(xv, pv)), np.array(fn(xv, pv)), rtol=1e-15)
    # the folded entries are constants now: other values there are ignored
    np.testing.assert_allclose(np.array(folded(xv, [9.0, 0.7, 9.0])), np.array(fn(xv, pv)),
                               rtol=1e-15)


def test_nmpc_refuses_to_change_a_parameter_it_folded():
    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.settings import make_settings

    run = resolve(make_settings(**{"model": "unicycle", "metric": "O1", "duration": 1.0}))
    c = run.settings
    b = build(run)
    nm = b.nmpc
    assert nm.fixed_p is not None and np.isnan(nm.fixed_p).all()  # velocity only
    p_stage = np.zeros((b.mf.np, c.N))
    assert nm.solve(np.asarray(c.scenario.x0), np.asarray(c.scenario.u0), 0.5, p_stage).ok
    saved, nm.fixed_p = nm.fixed_p, np.array([0.0, np.nan])  # as if v_xta were folded
    try:
        p_stage[0, 3] = 0.1
        with pytest.raises(ValueError, match="constant"):
            nm.solve(np.asarray(c.scenario.x0), np.asarray(c.scenario.u0), 0.5, p_stage)
    finally:
        nm.fixed_p = saved


def test_solver_timeout_is_checked():
    from obsanalysis.errors import ConfigError
    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.settings import make_settings

    for bad in (0, -1.0, float("inf"), True, "10"):
        with pytest.raises(ConfigError, match="solver_timeout"):
            make_settings(**{"solver_timeout": bad})
    run = resolve(make_settings(**{"model": "unicycle", "solver": "ipopt",
                               "solver_timeout": 5.0, "duration": 1.0}))
    with pytest.raises(ConfigError, match="fatrop-stages"):
        build(run)


@pytest.mark.slow
def test_a_run_does_not_depend_on_the_runs_before_it_in_the_process():
    """FATROP's memory carries state from one solve to the next run's (seen: 5.4 against
    13.1 iterations a step): NMPC.reset() gives each run a new FATROP instance, so a run
    reproduces itself after another run with other settings in the same process."""
    from obsanalysis.runtime.closed_loop import simulate
    from obsanalysis.settings import make_settings

    b = make_settings(**{"model": "fish", "metric": "O1", "alpha": 0.7, "duration": 30.0,
                     "supervisor": {"m0_glide": [0.0495, 0.0505],
                                    "rp1_glide": [0.0099, 0.0101]}})
    first, z1 = simulate(b)
    simulate(b.replace(supervisor={}, alpha=0.4))  # same NMPC build, other settings
    again, z2 = simulate(b)
    np.testing.assert_array_equal(z1["x_true"], z2["x_true"])
    assert first["solver"]["mean_iterations"] == again["solver"]["mean_iterations"]
