"""The NMPC of problem (4) on the unicycle, in closed loop: bounds, limits, failures."""

from __future__ import annotations

import numpy as np
import pytest

from obsanalysis.nmpc.problem import DET_EPS, GAMMA_EPS
from obsanalysis.runtime import closed_loop
from obsanalysis.runtime.closed_loop import build, resolve, simulate
from obsanalysis.settings import make_settings

SLACK = 1e-9   # applied inputs
PLAN_SLACK = 1e-6  # IPOPT's own bound tolerance on the whole plan


def cfg(**kw):
    values = {"model": "unicycle", "target": "static", "metric": "O1", "alpha": 0.5,
              "duration": 20.0}
    values.update(kw)
    return make_settings(**values)


def record_solves(monkeypatch, config):
    """Wrap the built NMPC's solve to keep every SolveResult (with its inputs)."""
    run = resolve(config)
    c = run.settings
    b = build(run)
    calls = []
    orig = b.nmpc.solve

    def spy(x0, u_prev, alpha, p_stage, P0=None, u_lo=None, u_hi=None):
        res = orig(x0, u_prev, alpha, p_stage, P0, u_lo, u_hi)
        calls.append((np.array(u_prev), res))
        return res

    monkeypatch.setattr(b.nmpc, "solve", spy)
    return c, b, calls


def check_applied_inputs(c, arrays):
    U = arrays["u"]
    lo, hi = np.asarray(c.nmpc.u_min), np.asarray(c.nmpc.u_max)
    du = np.asarray(c.nmpc.du_max) * c.simulation.dt
    np.testing.assert_array_equal(arrays["u_lo"], lo)
    np.testing.assert_array_equal(arrays["u_hi"], hi)
    assert np.all(U >= lo - SLACK) and np.all(U <= hi + SLACK)
    steps = np.diff(np.vstack([np.asarray(c.scenario.u0), U]), axis=0)  # includes u[0] - u0
    assert np.all(np.abs(steps) <= du + SLACK)
    return steps, du


def check_plan(c, u_prev, plan):
    lo, hi = np.asarray(c.nmpc.u_min), np.asarray(c.nmpc.u_max)
    du = np.asarray(c.nmpc.du_max) * c.simulation.dt
    assert plan.shape == (c.N, len(lo))
    assert np.all(plan >= lo - PLAN_SLACK) and np.all(plan <= hi + PLAN_SLACK)
    steps = np.diff(np.vstack([u_prev, plan]), axis=0)
    assert np.all(np.abs(steps) <= du + PLAN_SLACK)


@pytest.mark.parametrize("metric", ["O1", "O2", "O3"])
def test_every_bound_and_rate_bound_holds_at_every_step(monkeypatch, metric):
    config = cfg(metric=metric, alpha=0.3, duration=20.0)
    c, _, calls = record_solves(monkeypatch, config)
    summary, arrays = simulate(config)
    assert summary["solver"]["failures"] == 0
    steps, du = check_applied_inputs(c, arrays)
    # the constraints are exercised, not vacuous: rate bound and speed limit both active
    assert np.any(np.abs(steps) >= du - 1e-6)
    assert np.isclose(arrays["u"][:, 0].max(), c.nmpc.u_max[0], atol=1e-6)
    assert len(calls) == c.steps
    for u_prev, res in calls:
        check_plan(c, u_prev, res.plan)
    # what was applied is the first move of the plan
    np.testing.assert_allclose(arrays["u"], np.array([r.u for _, r in calls]), atol=PLAN_SLACK)


def test_tighter_configured_bounds_are_respected():
    config = cfg(alpha=1.0, duration=20.0, u_min=[0.05, -0.3], u_max=[0.2, 0.3],
                 du_max=[0.05, 0.2], u0=[0.05, 0.0])
    c = resolve(config).settings
    summary, arrays = simulate(config)
    steps, du = check_applied_inputs(c, arrays)
    assert np.isclose(arrays["u"][:, 0].max(), 0.2, atol=1e-6)  # speed bound reached
    assert np.any(np.abs(steps[:, 0]) >= du[0] - 1e-6)           # rate bound reached


def test_alpha_one_drives_to_a_static_target():
    summary, arrays = simulate(cfg(alpha=1.0, duration=60.0))
    err = arrays["track_error"]
    assert err[0] == pytest.approx(np.hypot(5.0, 5.0))
    assert err[-1] < 0.5
    assert summary["tracking_error"]["final"] == pytest.approx(err[-1])
    assert summary["tracking_error"]["min"] == pytest.approx(err.min())


def test_alpha_zero_differs_from_alpha_one():
    _, a1 = simulate(cfg(alpha=1.0, duration=10.0))
    _, a0 = simulate(cfg(alpha=0.0, duration=10.0))
    assert not np.allclose(a0["u"], a1["u"], atol=1e-3)
    # pure observability keeps the tracker farther away than pure tracking does
    assert a0["track_error"][-1] > a1["track_error"][-1]


def test_max_iter_one_failures_are_survived_and_counted():
    config = cfg(alpha=0.5, duration=10.0, max_iter=1, solver="ipopt")  # SQP: no max_iter
    c = resolve(config).settings
    summary, arrays = simulate(config)
    s = summary["solver"]
    assert s["failures"] > 0
    assert s["failures"] == int((~arrays["solver_ok"]).sum())
    assert s["n_solves"] == c.steps and arrays["u"].shape == (c.steps, 2)
    assert np.all(np.isfinite(arrays["u"])) and np.all(np.isfinite(arrays["x_true"]))
    check_applied_inputs(c, arrays)


class FlakySolver:
    """Delegates to the real CasADi solver but raises RuntimeError on chosen calls."""

    def __init__(self, real, fail_on):
        self.real, self.fail_on, self.calls = real, set(fail_on), 0

    def __call__(self, *args, **kwargs):
        k = self.calls
        self.calls += 1
        if k in self.fail_on:
            raise RuntimeError("forced failure")
        return self.real(*args, **kwargs)

    def stats(self):
        return self.real.stats()


class StepFlaky:
    """Delegates to ``real`` but raises on the steps where ``primary`` was made to fail."""

    def __init__(self, real, primary):
        self.real, self.primary, self.failed = real, primary, 0

    def __call__(self, **kwargs):
        if self.primary.calls - 1 in self.primary.fail_on:
            self.failed += 1
            raise RuntimeError("forced failure")
        return self.real(**kwargs)

    def stats(self):
        return self.real.stats()


def test_forced_exceptions_fall_back_to_the_shifted_plan(monkeypatch):
    config = cfg(alpha=0.5, duration=10.0)
    c, b, calls = record_solves(monkeypatch, config)
    fail_on = {0, 5, 6, 20, 49}
    flaky = FlakySolver(b.nmpc.solver, fail_on)
    monkeypatch.setattr(b.nmpc, "solver", flaky)
    # IPOPT, the second attempt, fails on those steps too: the third is the shifted plan
    ipopt = StepFlaky(b.nmpc.ipopt, flaky)
    monkeypatch.setattr(b.nmpc, "ipopt", ipopt)
    summary, arrays = simulate(config)
    assert flaky.calls == c.steps and ipopt.failed == len(fail_on)
    assert summary["solver"]["failures"] == len(fail_on)
    ran = summary["solver"]["ran"]
    assert ran["shifted-plan"] == len(fail_on) and sum(ran.values()) == c.steps
    assert summary["solver"]["failures_per_1000"] == pytest.approx(1000 * 5 / c.steps)
    np.testing.assert_array_equal(arrays["solver_ran"] == "shifted-plan", ~arrays["solver_ok"])
    np.testing.assert_array_equal(np.flatnonzero(~arrays["solver_ok"]), sorted(fail_on))
    lo, hi = np.asarray(c.nmpc.u_min), np.asarray(c.nmpc.u_max)
    du = np.asarray(c.nmpc.du_max) * c.simulation.dt
    U = arrays["u"]
    for k in sorted(fail_on):
        u_prev, res = calls[k]
        assert not res.ok and res.status.endswith("exception: forced failure")
        if k == 0:  # no plan yet: hold the initial input
            expected_plan = np.tile(np.clip(np.asarray(c.scenario.u0), lo, hi), (c.N, 1))
        else:
            prev_plan = calls[k - 1][1].plan
            shifted = np.vstack([prev_plan[1:], prev_plan[-1:]])
            expected_plan = np.empty_like(shifted)
            p = u_prev
            for j in range(c.N):
                p = np.clip(np.clip(shifted[j], p - du, p + du), lo, hi)
                expected_plan[j] = p
        np.testing.assert_allclose(res.plan, expected_plan, rtol=0, atol=1e-12)
        np.testing.assert_allclose(U[k], expected_plan[0], rtol=0, atol=1e-12)
        check_plan(c, u_prev, res.plan)
    check_applied_inputs(c, arrays)
    # the successful solves after a failure still work
    assert arrays["solver_ok"][7] and arrays["solver_ok"][21]


def test_a_failed_primary_solve_is_solved_by_ipopt_and_recorded(monkeypatch):
    """The ordered attempts: the primary solver, then IPOPT; the step says which ran."""
    config = cfg(alpha=0.5, duration=4.0)
    c, b, calls = record_solves(monkeypatch, config)
    assert b.nmpc.solver_name == "sqp" and b.nmpc.compiled  # the unicycle's default
    monkeypatch.setattr(b.nmpc, "solver", FlakySolver(b.nmpc.solver, {3, 4}))
    summary, arrays = simulate(config)
    s = summary["solver"]
    assert s["failures"] == 0 and s["retries"] == 2
    assert s["ran"] == {"sqp": c.steps - 2, "ipopt": 2}
    assert list(np.flatnonzero(arrays["solver_ran"] == "ipopt")) == [3, 4]
    assert calls[3][1].retried and calls[3][1].status.startswith("ipopt retry")
    assert not calls[5][1].retried and calls[5][1].solver == "sqp"


def test_fallback_clips_an_infeasible_previous_plan(monkeypatch):
    """The shifted plan is clipped to the rate bounds from u_prev, then to the bounds."""
    run = resolve(cfg(duration=2.0))
    c = run.settings
    b = build(run)
    monkeypatch.setattr(b.nmpc, "solver", FlakySolver(b.nmpc.solver, range(10)))
    monkeypatch.setattr(b.nmpc, "ipopt", FlakySolver(b.nmpc.ipopt, range(10)))
    lo, hi = np.asarray(c.nmpc.u_min), np.asarray(c.nmpc.u_max)
    du = np.asarray(c.nmpc.du_max) * c.simulation.dt
    rng = np.random.default_rng(5)
    p_stage = np.zeros((2, c.N))
    for _ in range(5):
        prev_plan = rng.uniform([-0.5, -2.0], [0.8, 2.0], (c.N, 2))  # far outside the bounds
        b.nmpc._plan = prev_plan.ravel().copy()
        u_prev = rng.uniform(lo, hi)
        res = b.nmpc.solve([-2.0, 1.0, 0.3], u_prev, 0.5, p_stage, np.eye(2) * 0.1)
        assert not res.ok
        check_plan(c, u_prev, res.plan)
        shifted = np.vstack([prev_plan[1:], prev_plan[-1:]])
        p = u_prev
        for j in range(c.N):
            p = np.clip(np.clip(shifted[j], p - du, p + du), lo, hi)
            np.testing.assert_allclose(res.plan[j], p, atol=1e-15)
        np.testing.assert_array_equal(res.u, res.plan[0])
    b.nmpc.reset()


def test_nmpc_is_built_once_per_configuration():
    config = cfg(duration=2.0)
    run = resolve(config)
    b1 = build(run)
    b2 = build(run.replace(alpha=0.9, seed=3))
    assert b1 is b2
    assert build(run.replace(metric="O2")) is not b1
    assert closed_loop._BUILT


# -- the NLP is problem (4) ---------------------------------------------------------------

def _unicycle_rk4(x, u, v, dt):
    def f(s):
        return np.array([u[0] * np.cos(s[2]) - v[0], u[0] * np.sin(s[2]) - v[1], u[1]])

    k1 = f(x)
    k2 = f(x + dt / 2 * k1)
    k3 = f(x + dt / 2 * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _problem4_cost(metric, plan, x0, alpha, v_stage, P0, dt, q_std, r_std):
    """Independent numpy cost: sum_k alpha ||tau_e(x_k)||^2 + (1 - alpha) O(x_k, u_{k-1})."""
    x, P, cost = np.asarray(x0, float), np.asarray(P0, float), 0.0
    Q, R = np.eye(2) * q_std**2, r_std**2
    for uk, v in zip(plan, v_stage):
        if metric == "O3":
            P = P + Q  # position dynamics do not depend on the position: A = I
        x = _unicycle_rk4(x, uk, v, dt)
        if metric == "O3":
            H = x[:2] / np.linalg.norm(x[:2])  # range measurement Jacobian
            S = H @ P @ H + R
            K = P @ H / S
            IKH = np.eye(2) - np.outer(K, H)
            P = IKH @ P @ IKH.T + R * np.outer(K, K)
            O = np.trace(P)
        else:
            Op = np.array([x[:2], [uk[0] * np.cos(x[2]) - v[0], uk[0] * np.sin(x[2]) - v[1]]])
            s = np.linalg.svd(Op, compute_uv=False)
            # O1 with |det| and Gamma smoothed as in obsanalysis.nmpc.problem.smooth_O1
            d, F = np.linalg.det(Op), s[0] ** 2 + s[1] ** 2
            gamma = np.sqrt((s[0] ** 2 - s[1] ** 2) ** 2 + GAMMA_EPS**2)
            O = (-2 * np.sqrt(d**2 + DET_EPS**2) / (F + gamma) if metric == "O1"
                 else -d**2)
        cost += alpha * (x[0] ** 2 + x[1] ** 2) + (1 - alpha) * O
    return cost


class RecordingSolver:
    def __init__(self, real):
        self.real, self.kwargs, self.sol = real, None, None

    def __call__(self, **kwargs):
        self.kwargs = kwargs
        self.sol = self.real(**kwargs)
        return self.sol

    def stats(self):
        return self.real.stats()


@pytest.mark.parametrize("metric", ["O1", "O2", "O3"])
def test_nlp_objective_and_constraints_are_problem_4(monkeypatch, metric):
    config = cfg(metric=metric, duration=2.0)
    run = resolve(config)
    c, model = run.settings, run.model
    b = build(run)
    rec = RecordingSolver(b.nmpc.solver)
    monkeypatch.setattr(b.nmpc, "solver", rec)
    x0, u_prev, alpha = np.array([-3.0, 2.0, 0.4]), np.array([0.1, 0.05]), 0.3
    v_stage = np.array([[0.05 + 0.01 * k, -0.02 * k] for k in range(c.N)])
    p_stage = np.stack([v for v in v_stage], axis=1)  # (np, N); p = (v_xta, v_yta)
    assert model.parameter_names == ["v_xta", "v_yta"]
    P0 = np.array([[0.2, 0.05], [0.05, 0.1]])
    res = b.nmpc.solve(x0, u_prev, alpha, p_stage, P0)
    assert res.ok, res.status
    check_plan(c, u_prev, res.plan)
    f = b.nmpc.ipopt.get_function("nlp_f")  # the one NLP every solver is called with
    g = b.nmpc.ipopt.get_function("nlp_g")
    w, p = rec.sol["x"], rec.kwargs["p"]
    np.testing.assert_allclose(np.asarray(w).reshape(c.N, 2), res.plan, atol=0)
    dt, q, r = c.simulation.dt, c.ekf.process_std, c.scenario.range_std
    expected = _problem4_cost(metric, res.plan, x0, alpha, v_stage, P0, dt, q, r)
    assert float(f(w, p)) == pytest.approx(expected, rel=1e-9, abs=1e-12)
    # at another (infeasible, arbitrary) point too, so it is not a coincidence at the optimum
    rng = np.random.default_rng(0)
    other = rng.uniform([0.0, -0.5], [0.3, 0.5], (c.N, 2))
    expected = _problem4_cost(metric, other, x0, alpha, v_stage, P0, dt, q, r)
    assert float(f(other.ravel(), p)) == pytest.approx(expected, rel=1e-9, abs=1e-12)
    dU = np.diff(np.vstack([u_prev, other]), axis=0)
    np.testing.assert_allclose(np.asarray(g(other.ravel(), p)).ravel(), dU.ravel(), atol=1e-15)
    # alpha = 1: pure tracking, the metric drops out
    p1 = np.asarray(p).ravel().copy()
    assert p1[5] == alpha  # [x0 (3), u_prev (2), alpha, ...]
    p1[5] = 1.0
    np.testing.assert_allclose(float(f(other.ravel(), p1)),
                               _problem4_cost("O1", other, x0, 1.0, v_stage, P0, dt, 0, 1),
                               rtol=1e-9)


def test_ipopt_is_built_when_first_handed_a_solve(monkeypatch):
    """The robust IPOPT costs nothing to a run that never hands it a solve: it is built on
    the first retry (and shared by the controller's forks), solves as one built up front,
    and is built with the controller when the solve time limit is too short for its build."""
    from obsanalysis.nmpc.controller import DEFER_IPOPT_LIMIT_S

    monkeypatch.setattr(closed_loop, "_BUILT", {})  # a controller of its own, not reused
    n = build(resolve(cfg(duration=2.0))).nmpc
    assert n._ipopt_cell[0] is None and n.solver_name == "sqp"
    twin = n.fork()
    monkeypatch.setattr(n, "solver", FlakySolver(n.solver, {0}))
    p_stage = np.zeros((2, n.N))
    res = n.solve([-2.0, 1.0, 0.3], np.array([0.1, 0.0]), 0.5, p_stage, np.eye(2) * 0.1)
    assert res.ok and res.solver == "ipopt" and n._ipopt_cell[0] is not None
    assert twin.ipopt is n.ipopt  # one build for the batch
    fresh = n._make_ipopt()(**n.last_args)  # an IPOPT built up front, the same arguments
    np.testing.assert_array_equal(res.plan.ravel(), np.asarray(fresh["x"]).ravel())
    tight = build(resolve(cfg(duration=2.0, solve_time_limit=DEFER_IPOPT_LIMIT_S / 2))).nmpc
    assert tight._ipopt_cell[0] is not None
