"""The compiled step (obsanalysis.runtime.compiled_step) gives the Python loop's numbers.

Each run below is run twice, through the compiled step and through the Python loop
(``closed_loop.COMPILED_STEP = False``), and every array of ``trajectory.npz`` and every
entry of the summary but the timings must be identical, bit for bit: the step is built
from the very Functions the Python loop calls. The configurations cover the paths the
step takes: the range-only position filter, a full filter with a bearing (angle rows
wrapped), a moving target, O3's covariance, a normalised cost, O4's prior from the
filter, IPOPT as the primary, and failed SQP solves (the resumed SQP, IPOPT, the shifted
plan).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from obsanalysis.api import run_settings
from obsanalysis.runtime import closed_loop, compiled_step
from obsanalysis.runtime.ekf import healthy
from obsanalysis.runtime.sensors import wrap_angle

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
USER = Path(__file__).resolve().parent / "models_user"

CASES = {
    "O2 static": ("unicycle", "static", "O2", {}),  # 120 s: resumed and IPOPT steps
    "O3 moving": ("unicycle", "moving", "O3", {"duration": 20.0}),
    "O1 normalised": ("unicycle", "static", "O1",
                      {"duration": 20.0, "settings": {"nmpc": {"normalise": "first_plan"}}}),
    "O4 filter prior": ("unicycle", "static", "O4",
                        {"duration": 6.0, "settings": {"nmpc": {"gramian_prior": "filter"}}}),
    # a range, a bearing on its branch cut and a compass, all fused by the full filter
    # (wrapped rows, its own noise model), with resumed SQP solves and a shifted plan: a
    # 3-state model at order 2 whose O1 library compiles in ~10 s
    "bearing, full filter": (str(USER / "bearing_unicycle.toml"), "static", "O1",
                             {"duration": 30.0}),
    # the same path on the 3-D AUV with two beacons and depth (4 states, 5 outputs, order
    # 3): its O1 library alone takes 35-60 s to compile on an empty cache
    "beacon AUV, full filter": (str(EXAMPLES / "beacon_bearing_auv.toml"), "static", "O1",
                                {"duration": 40.0}),
}
SLOW_CASES = ("beacon AUV, full filter",)  # the slow tier's; "bearing, full filter" is fast


def _timeless(summary: dict) -> dict:
    s = json.loads(json.dumps(summary))
    for k in ("wall_time_s", "compile_time_s"):
        s.pop(k)
    for k in ("median_ms", "p95_ms"):
        s["solver"].pop(k)
    for k in ("median_ms", "p95_ms", "mean_ms"):
        s["estimator"].pop(k)
    return s


def _both(model, target, metric, kw, monkeypatch):
    c = run_settings(model, target, metric, **kw)
    run = closed_loop.resolve(c)
    assert compiled_step.supports(run, closed_loop.build(run))
    fast = closed_loop.simulate(c)
    monkeypatch.setattr(closed_loop, "COMPILED_STEP", False)
    slow = closed_loop.simulate(c)
    return fast, slow


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c in SLOW_CASES
                                  else c for c in CASES])
def test_the_compiled_step_gives_the_python_loops_numbers(case, monkeypatch):
    (s1, a1), (s2, a2) = _both(*CASES[case], monkeypatch)
    if "bearing" in case:  # the angle rows (after the range) read on both sides of +-pi
        assert (a1["y"][:, 1:] > 3.0).any() and (a1["y"][:, 1:] < -3.0).any()
    assert _timeless(s1) == _timeless(s2)
    assert set(a1) == set(a2)
    for k in a1:
        if k in ("solve_ms", "estimator_ms"):
            continue
        u, v = np.asarray(a1[k]), np.asarray(a2[k])
        if u.dtype.kind == "f":
            assert u.shape == v.shape and np.array_equal(u, v, equal_nan=True), k
        else:
            assert np.array_equal(u, v), k


def test_failed_solves_take_the_same_attempts_in_both_loops(monkeypatch):
    """O2's unaccepted SQP solves (resumed, then IPOPT) and a bearing model's shifted
    plans: the same attempts ran on the same steps."""
    (s1, a1), (s2, a2) = _both(*CASES["O2 static"], monkeypatch)
    ran = s1["solver"]["ran"]
    assert ran.get("sqp-resumed", 0) > 0  # the case exercises the resumed SQP
    assert np.array_equal(a1["solver_ran"], a2["solver_ran"])
    assert s1["solver"]["retries"] == s2["solver"]["retries"] > 0


def test_runs_it_does_not_take_run_the_python_loop():
    c = run_settings("unicycle", "static", "O1", duration=2.0,
                     settings={"estimator": {"kind": "ukf"}})
    run = closed_loop.resolve(c)
    assert not compiled_step.supports(run, closed_loop.build(run))
    c = run_settings("unicycle", "static", "O1", duration=2.0)
    run = closed_loop.resolve(c)
    b = closed_loop.build(run)
    b.nmpc.solve = lambda **kw: None  # a replaced solve is called, not bypassed
    try:
        assert not compiled_step.supports(run, b)
    finally:
        del b.nmpc.solve


def test_the_compiled_angle_wrap_is_numpys_bit_for_bit():
    import casadi as ca

    a = ca.SX.sym("a")
    f = ca.Function("w", [a], [compiled_step._wrap(a)])
    rng = np.random.default_rng(0)
    v = np.concatenate([rng.uniform(-50, 50, 2000), [np.pi, -np.pi, 3 * np.pi, -3 * np.pi,
                                                      0.0, -0.0, 2 * np.pi, 1e-300]])
    got = np.asarray(f.map(v.size)(v[None, :])).ravel()
    assert np.array_equal(got, wrap_angle(v))


def test_the_compiled_health_check_agrees_with_the_filters():
    import casadi as ca

    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 5):
        z, P = ca.SX.sym("z", n), ca.SX.sym("P", n, n)
        f = ca.Function("h", [z, P], [compiled_step._healthy(z, P)])
        cases = []
        for _ in range(40):
            M = rng.normal(size=(n, n))
            cases.append(M @ M.T + 0.1 * np.eye(n))  # definite
            S = M + M.T
            cases.append(S)  # indefinite (as a rule)
        bad = np.eye(n)
        bad[0, 0] = np.nan
        cases += [bad, np.where(np.eye(n) > 0, np.inf, 0.0), np.zeros((n, n)), -np.eye(n)]
        for Pm in cases:
            zz = np.ones(n)
            assert bool(float(f(zz, Pm))) == healthy(zz, Pm), (n, Pm)
        assert not bool(float(f(np.array([np.nan] + [0.0] * (n - 1)), np.eye(n))))


def _same_run(a, b):
    (s1, a1), (s2, a2) = a, b
    assert _timeless(s1) == _timeless(s2)
    for k in a1:
        if k in ("solve_ms", "estimator_ms"):
            continue
        u, v = np.asarray(a1[k]), np.asarray(a2[k])
        assert u.shape == v.shape and np.array_equal(u, v, equal_nan=u.dtype.kind == "f"), k


@pytest.mark.parametrize("metric", ["O2", "O4"])
def test_runs_in_lockstep_are_the_runs_one_by_one(metric):
    """A batch of runs of one build (seeds, alphas, targets differ) advanced together by
    the mapped step gives each run's numbers exactly as when it runs alone, including its
    own failed solves and ``auto``'s decision (O4: IPOPT as the primary)."""
    configs = [run_settings("unicycle", t, metric, alpha=a, seed=s, duration=d)
               for t, a, s, d in (("static", 0.4, 0, 40.0), ("moving", 0.9, 1, 40.0),
                                  ("static", 0.1, 2, 40.0), ("static", 0.4, 3, 40.0))]
    if metric == "O4":
        configs = [c.replace(duration=4.0) for c in configs]
    batch = closed_loop.simulate_batch(configs)
    for c, got in zip(configs, batch):
        assert isinstance(got, tuple), got
        _same_run(got, closed_loop.simulate(c))


def test_normalised_runs_in_lockstep_are_the_runs_one_by_one():
    """A cost normalised on every plan (a model file's default; each run's own scales,
    each fork its own mapped cost terms): in a batch each run's numbers are its own alone.
    The unicycle's: its library is the "O1 normalised" case's, compiled once."""
    each = {"nmpc": {"normalise": "each_plan"}}
    configs = [run_settings("unicycle", t, "O1", alpha=a, seed=s, duration=12.0,
                            settings=each)
               for t, a, s in (("static", 0.2, 0), ("moving", 0.8, 1), ("static", 0.5, 2))]
    batch = closed_loop.simulate_batch(configs)
    for c, got in zip(configs, batch):
        assert isinstance(got, tuple), got
        assert got[0]["cost"]["scales"] is not None
        _same_run(got, closed_loop.simulate(c))


def test_a_batch_runs_mixed_builds_and_unsupported_runs_alone():
    """Configs of different builds or steps, and runs the compiled step does not take
    (the UKF), are grouped or run alone; a bad config is its own error."""
    cs = [run_settings("unicycle", "static", "O1", seed=0, duration=4.0),
          run_settings("unicycle", "static", "O1", seed=1, duration=6.0),
          run_settings("unicycle", "static", "O1", seed=2, duration=4.0,
                       settings={"estimator": {"kind": "ukf"}}),
          run_settings("unicycle", "static", "O3", seed=3, duration=4.0)]
    bad = cs[0].replace(x0=(1.0, 2.0))  # a wrong length: refused when resolved
    out = closed_loop.simulate_batch(cs + [bad])
    for c, got in zip(cs, out):
        _same_run(got, closed_loop.simulate(c))
    assert isinstance(out[-1], Exception) and "x0" in str(out[-1])


def test_a_filter_that_fails_mid_run_fails_alike_in_both_loops(monkeypatch):
    """A measurement that is not a number at step 20: the filter turns unhealthy there,
    stops predicting and updating, every later solve starts from a non-finite state (the
    shifted plan) and the run ends in the same error; up to it both loops kept the same
    rows (the health flags, the estimates, the inputs, the attempts)."""
    from obsanalysis.errors import SolverError

    c = run_settings("unicycle", "static", "O1", duration=8.0)
    real = closed_loop._Setup.__init__

    def poisoned(self, run, b):
        real(self, run, b)
        self.noise_y = self.noise_y.copy()
        self.noise_y[20, 0] = np.nan

    monkeypatch.setattr(closed_loop._Setup, "__init__", poisoned)
    kept = []
    summarise = closed_loop.summarise

    def keep(run, b, su, tr, *a, **k):
        kept.append(tr)
        return summarise(run, b, su, tr, *a, **k)

    monkeypatch.setattr(closed_loop, "summarise", keep)
    for flag in (True, False):
        monkeypatch.setattr(closed_loop, "COMPILED_STEP", flag)
        with pytest.raises(SolverError, match="finite numbers"):
            closed_loop.simulate(c)
    fast, slow = kept
    assert fast.healthy[:20].all() and not fast.healthy[20:].any()
    assert fast.ran[20:].tolist() == ["shifted-plan"] * (fast.K - 20)
    for k in ("x", "y", "xo", "z", "P", "updated", "healthy", "u", "solver_ok", "ran",
              "iterations", "retried"):
        assert np.array_equal(getattr(fast, k), getattr(slow, k), equal_nan=k in (
            "x", "y", "xo", "z", "P", "u")), k
