"""The NMPC package's pieces: the parameter layout, the Hessian convexification, the
compiled SQP against IPOPT on the same NLP, the presets and the compile cache's pruning."""

from __future__ import annotations

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from obsanalysis.errors import ConfigError
from obsanalysis.nmpc import Layout, presets
from obsanalysis.nmpc.derivatives import convexified
from obsanalysis.runtime.closed_loop import build, resolve, simulate
from obsanalysis.settings import SOLVERS, make_settings

sys.path.insert(0, str(Path(__file__).parent))

from nmpc_records import accepted_plans  # noqa: E402


def test_layout_packs_and_unpacks_the_same_values():
    lay = Layout(nx=3, nu=2, np=2, N=4, covariance=True)
    x0, up, a = np.array([1.0, 2, 3]), np.array([0.1, 0.2]), 0.3
    ps = np.arange(8.0).reshape(2, 4)
    P0 = np.array([[1.0, 0.2], [0.3, 2.0]])
    p = lay.pack(x0, up, a, ps, P0)
    assert p.size == lay.size == 3 + 2 + 1 + 8 + 4
    v = lay.unpack(p)
    np.testing.assert_array_equal(v["x0"], x0)
    np.testing.assert_array_equal(v["p_stage"], ps)
    np.testing.assert_array_equal(v["P0"], P0)
    assert v["alpha"] == a
    # the symbolic unpacking reads the same entries
    sym, pieces = lay.symbols()
    f = ca.Function("f", [sym], [pieces["p_stage"], pieces["P0"]])
    got_ps, got_P = f(p)
    np.testing.assert_array_equal(np.array(got_ps), ps)
    np.testing.assert_array_equal(np.array(got_P), P0)


def test_convexified_keeps_a_positive_definite_matrix_and_repairs_an_indefinite_one():
    rng = np.random.default_rng(3)
    n = 6
    H = ca.SX.sym("H", n, n)
    fn = ca.Function("c", [H], [convexified(H)])
    M = rng.normal(size=(n, n))
    pd = M @ M.T + 0.5 * np.eye(n)
    np.testing.assert_allclose(np.array(fn(pd)), pd, rtol=1e-10, atol=1e-12)
    for _ in range(5):
        S = rng.normal(size=(n, n))
        ind = S + S.T  # indefinite
        assert np.linalg.eigvalsh(ind).min() < 0
        out = np.array(fn(ind))
        np.testing.assert_allclose(out, out.T, atol=1e-12)
        assert np.linalg.eigvalsh(out).min() > 0
    assert np.all(np.isfinite(np.array(fn(np.zeros((n, n))))))


def test_sqp_plans_are_as_good_as_ipopts_on_the_same_nlp():
    """Per step of a closed loop, the same NLP from the same start: an accepted SQP plan's
    objective is within 1e-3 (relative) of IPOPT's at tol 1e-9, and most are within 1e-6
    or better (the cost is non-convex: either may find the better local minimum)."""
    run = resolve(make_settings(**{"model": "unicycle", "metric": "O1", "alpha": 0.05,
                               "duration": 6.0}))
    c = run.settings
    ref = build(run.replace(solver="ipopt", tol=1e-9)).nmpc.ipopt
    f = ref.get_function("nlp_f")
    nm, records = accepted_plans(run, "sqp")
    gaps = []
    for args, plan, _ in records:
        sol = ref(**args)
        assert ref.stats()["success"]
        fr = float(sol["f"])
        gaps.append((float(f(plan, args["p"])) - fr) / abs(fr))
    g = np.array(gaps)
    assert g.size >= c.steps // 2
    assert g.max() <= 1e-3
    assert np.mean(g <= 1e-6) >= 0.8


@pytest.mark.parametrize("metric, alpha", [("O1", 0.05), ("O2", 0.4)])
def test_an_accepted_sqp_plan_is_a_local_minimum_of_the_nlp(metric, alpha):
    """Where the compiled SQP accepts a plan, IPOPT at tol 1e-10 started from that plan
    (same NLP, same parameters and bounds) ends at the same objective within 1e-6
    (relative): the SQP stopped at a local minimum, not short of one. (Not the same plan:
    on O1 the cost is nearly flat in the last stages' turn rates, and IPOPT's plan may
    differ there by 0.01-0.02 rad/s at the same objective.) The loop inside the compiled
    function takes as many steps as it needs, at most ``ITERATIONS``, and every accepted
    plan keeps the bounds and rate bounds."""
    from obsanalysis.nmpc.solvers.ipopt import make, options
    from obsanalysis.nmpc.solvers.sqp import ITERATIONS, VIOL_TOL

    run = resolve(make_settings(**{"model": "unicycle", "metric": metric,
                                   "alpha": alpha, "duration": 8.0}))
    c = run.settings
    nm, records = accepted_plans(run, "sqp")
    nlp = nm._ipopt_build[0]
    opts = options(300, 1e-10)
    opts["ipopt"].update(warm_start_init_point="no", bound_push=1e-9, bound_frac=1e-9)
    ref = make(nlp, opts)
    f = ref.get_function("nlp_f")
    assert len(records) >= c.steps // 2
    iters = [it for *_, it in records]
    assert 1 <= min(iters) and max(iters) <= ITERATIONS and len(set(iters)) > 1
    for args, plan, _ in records[::4]:
        u_prev = nm.layout.unpack(args["p"])["u_prev"]
        rates = np.diff(np.vstack([u_prev, plan.reshape(nm.N, nm.nu)]), axis=0).ravel()
        for lo, v, hi in ((args["lbx"], plan, args["ubx"]), (args["lbg"], rates, args["ubg"])):
            assert np.all(v >= lo - 10 * VIOL_TOL) and np.all(v <= hi + 10 * VIOL_TOL)
        sol = ref(**dict(args, x0=plan, lam_x0=0, lam_g0=0))
        assert ref.stats()["success"]
        fs, fr = float(f(plan, args["p"])), float(sol["f"])
        assert abs(fs - fr) <= 1e-6 * abs(fr)


def test_presets_map_every_configured_name():
    assert set(presets.SOLVER_NAMES) == set(SOLVERS)
    from obsanalysis.nmpc import solvers

    # every name is built by a solver module, the controller's IPOPT, or is an alias
    assert set(SOLVERS) == set(solvers.PRIMARY) | {"auto", "ipopt"} | set(presets.ALIASES)
    assert presets.primary("auto", "O1", 3) == ["sqp", "fatrop"]
    assert presets.primary("auto", "O3", 3) == ["sqp", "fatrop"]
    assert presets.primary("auto", "O1", 18)[0] == "sqp-stages"
    # a solver_timeout runs each solve in a child process: only FATROP can
    assert presets.primary("auto", "O2", 18, isolated=True) == ["fatrop-stages", "ipopt"]
    assert presets.primary("auto", "O3", 18) == ["ipopt"]
    assert presets.primary("auto", "O4", 3) == ["ipopt"]
    assert presets.primary("ipopt-gn", "O2", 18) == ["ipopt-stages"]  # a dropped option
    with pytest.raises(ConfigError, match="unknown NMPC solver"):
        presets.primary("newton", "O1", 3)
    with pytest.raises(ConfigError, match="O4"):
        presets.primary("sqp", "O4", 3)
    assert presets.primary("rti", "O2", 3) == ["rti"]  # by name only


@pytest.mark.slow  # compiles a library of its own (a solver that is not a default)
def test_the_real_time_iteration_takes_one_step_per_control_step():
    """``solver = "rti"``: one SQP step per control step, never a retry (no acceptance
    test), plans within the bounds, the tracker closing in (unicycle O1, 20 s)."""
    run = resolve(make_settings(**{"model": "unicycle", "metric": "O1", "alpha": 0.05,
                                   "duration": 20.0, "solver": "rti"}))
    c = run.settings
    nm, records = accepted_plans(run, "rti")
    assert nm.solver.iterations == 1 and len(records) == c.steps
    assert all(it == 1 for *_, it in records)
    for args, plan, _ in records:
        assert np.all(plan >= args["lbx"] - 1e-9) and np.all(plan <= args["ubx"] + 1e-9)
    summary, _ = simulate(c)
    assert summary["solver"]["name"] == "rti" and summary["solver"]["failures"] == 0
    tr = summary["tracking_error"]
    assert tr["final"] <= tr["min"] + 1e-9 and tr["final"] < 0.7 * tr["mean"]


def test_summary_names_the_solver_that_ran():
    summary, arrays = simulate(make_settings(**{"model": "unicycle", "metric": "O2",
                                            "alpha": 0.4, "duration": 2.0}))
    s = summary["solver"]
    assert s["requested"] == "auto" and s["name"] == "sqp"
    assert sum(s["ran"].values()) == s["n_solves"] == len(arrays["solver_ran"])
    assert set(s["ran"]) <= {"sqp", "ipopt", "shifted-plan"}
    assert s["failures_per_1000"] == 1000 * s["failures"] / s["n_solves"]


def test_cache_is_pruned_to_its_cap_oldest_first(tmp_path, monkeypatch):
    import os

    from obsanalysis.nmpc import cache

    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path))
    d = cache.cache_dir()
    d.mkdir(parents=True)
    for i in range(4):
        so = d / f"lib{i}.so"
        so.write_bytes(b"x" * 1000)
        (d / f"lib{i}.so.sha256").write_text("0\n")
        os.utime(so, (1000 + i, 1000 + i))
    removed = cache.prune(cap=2500)
    assert [p.name for p in removed] == ["lib0.so", "lib1.so"]
    assert sorted(p.name for p in d.glob("*.so")) == ["lib2.so", "lib3.so"]
    assert not (d / "lib0.so.sha256").exists()


def test_a_cached_sqp_library_is_loaded_without_building_its_function(monkeypatch):
    """The second set-up of the same SQP (another process, another run's build) finds its
    library by its recipe: it neither builds the SQP Function nor generates its C, loads
    the very library, and solves alike."""
    from obsanalysis.nmpc import cache
    from obsanalysis.nmpc.solvers import sqp

    run = resolve(make_settings(model="unicycle", target="static", metric="O2", alpha=0.4,
                                seed=0, duration=2.0))
    first = build(run).nmpc.solver
    built = []
    real = sqp.sqp_function
    monkeypatch.setattr(sqp, "sqp_function", lambda *a, **k: built.append(1) or real(*a, **k))
    nlp = build(run).nmpc._ipopt_build[0]
    used = len(cache.USED)
    second = sqp.SQPSolver(nlp, iterations=sqp.ITERATIONS, **sqp.SQP_LOOP)
    assert built == [] and len(cache.USED) == used + 1
    assert cache.USED[-1] in cache.USED[:used]  # the library the first set-up loaded
    rng = np.random.default_rng(0)
    n = build(run).nmpc
    args = dict(x0=np.tile((n.u_lo + n.u_hi) / 2, n.N), p=rng.normal(size=n.layout.size),
                lbx=n.lbx, ubx=n.ubx, lbg=n.lbg, ubg=n.ubg)
    args["p"][n.layout.slice("alpha")] = 0.4
    a, b = first(**args), second(**args)
    assert all(np.array_equal(a[k], b[k]) for k in ("x", "lam_x", "lam_g"))


def test_an_sqp_recipe_changes_with_everything_its_c_is_generated_from():
    from obsanalysis.nmpc.solvers.sqp import _recipe

    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    nlp = {"x": x, "p": p, "f": ca.sumsqr(x - p), "g": x[0] - x[1]}
    oracle = ca.Function("o", [x, p], [ca.sumsqr(x)])
    base = _recipe(nlp, 30, "n", oracle, {"active_rho": 10.0}, {"avoid_stack": False})
    assert base == _recipe(dict(nlp), 30, "n", oracle, {"active_rho": 10.0},
                           {"avoid_stack": False})  # deterministic
    others = [
        _recipe({**nlp, "f": ca.sumsqr(x + p)}, 30, "n", oracle, {"active_rho": 10.0},
                {"avoid_stack": False}),
        _recipe(nlp, 29, "n", oracle, {"active_rho": 10.0}, {"avoid_stack": False}),
        _recipe(nlp, 30, "m", oracle, {"active_rho": 10.0}, {"avoid_stack": False}),
        _recipe(nlp, 30, "n", ca.Function("o", [x, p], [ca.sumsqr(2 * x)]),
                {"active_rho": 10.0}, {"avoid_stack": False}),
        _recipe(nlp, 30, "n", oracle, {"active_rho": 9.0}, {"avoid_stack": False}),
        _recipe(nlp, 30, "n", oracle, {"active_rho": 10.0}, {"avoid_stack": True}),
        _recipe(nlp, 30, "n", None, {"active_rho": 10.0}, {"avoid_stack": False}),
    ]
    assert base is not None and len({base, *others}) == 1 + len(others)
