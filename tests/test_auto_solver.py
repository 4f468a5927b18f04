"""``solver = "auto"`` judged on the run (nmpc.presets.auto_rule), compile announcements
and ``compile_time_s`` (nmpc.cache.building), and the summary line that counts retries.

Fast: the primary solver is a fake (no compile); IPOPT, the next attempt, is real; the
rule's window is shortened to 20 steps so that the runs stay short.
"""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest

from obsanalysis.commands.simulate import solver_words
from obsanalysis.nmpc import cache, presets, solvers
from obsanalysis.runtime import closed_loop
from obsanalysis.runtime.closed_loop import resolve, simulate
from obsanalysis.settings import make_settings


def cfg(**kw):
    values = {"model": "unicycle", "target": "static", "metric": "O1", "alpha": 0.5,
              "duration": 8.0}
    values.update(kw)
    return make_settings(**values)


class FakePrimary:
    """A primary solver that fails the solves whose index (counted over its whole life) is
    in ``fail``; otherwise it returns the warm start as its solution."""

    def __init__(self, fail=(), delay=0.0):
        self.fail, self.calls, self.delay = set(fail), 0, delay
        self._ok = False

    def __call__(self, **args):
        self._ok = self.calls not in self.fail
        self.calls += 1
        n = len(np.asarray(args["x0"]).ravel())
        return {"x": np.asarray(args["x0"], float), "lam_x": np.zeros(n),
                "lam_g": np.zeros(n)}

    def stats(self):
        return {"success": self._ok, "return_status": "fake " + ("ok" if self._ok else "fail"),
                "iter_count": 1}


@pytest.fixture
def fake(monkeypatch):
    """Install a FakePrimary as every primary solver of builds made from now on."""
    monkeypatch.setattr(closed_loop, "_BUILT", {})  # builds of this test only
    monkeypatch.setattr(presets, "AUTO_WINDOW", 20)
    holder = {}

    def install(fail=(), delay=0.0):
        f = FakePrimary(fail)

        def primary(kind, build):
            if delay:  # a build that compiles: announced and timed as one
                with cache.compiling([f"fake_{kind}"]):
                    time.sleep(delay)
            return f, True

        monkeypatch.setattr(solvers, "primary", primary)
        holder["f"] = f
        return f

    yield install


def test_the_rule_switches_above_half_of_the_window():
    w = presets.AUTO_WINDOW
    assert w == 50 and presets.AUTO_SWITCH_SHARE == 0.5
    assert presets.auto_rule("sqp", w - 1, w - 1) is None
    kept = presets.auto_rule("sqp", w, w // 2)
    assert kept["kept"] == "sqp" and "switched" not in kept and kept["at_step"] == w
    d = presets.auto_rule("sqp", w, w // 2 + 1)
    assert d["switched"] == "ipopt" and d["at_step"] == w and d["retried"] == w // 2 + 1
    assert d["why"].startswith(f"{w // 2 + 1} of the first {w} steps went to ipopt")
    assert presets.auto_rule("sqp", 20, 11, window=20)["switched"] == "ipopt"


def test_auto_switches_a_primary_that_hands_most_steps_to_ipopt(fake):
    fail = set(range(20)) - {3, 11}  # 18 of the first 20
    f = fake(fail)
    config = cfg()
    c = resolve(config).settings
    summary, arrays = simulate(config)
    s = summary["solver"]
    d = s["auto_decision"]
    assert d["picked"] == "sqp" and d["switched"] == "ipopt" and d["at_step"] == 20
    assert d["why"].startswith("18 of the first 20 steps went to ipopt")
    assert f.calls == 20  # never asked again in this run
    assert s["name"] == "ipopt" and s["retries"] == 18 and s["failures"] == 0
    assert s["ran"] == {"sqp": 2, "ipopt": c.steps - 2}
    assert set(arrays["solver_ran"][20:]) == {"ipopt"}
    assert solver_words(s) == (f"0 failures, {c.steps - 2} of {c.steps} steps by IPOPT "
                               f"(auto: sqp switched to ipopt at step 20: {d['why']})")


def test_the_next_run_of_the_same_build_starts_with_the_primary_again(fake):
    """A run is a function of its configuration: the switch of one run is not carried
    into the next run of the same (reused) build."""
    f = fake(range(40))  # the first 20 solves of both runs fail
    config = cfg()
    first, a1 = simulate(config)
    b = closed_loop.build(resolve(config))
    second, a2 = simulate(config)
    assert closed_loop.build(resolve(config)) is b
    assert f.calls == 40
    assert first["solver"]["auto_decision"] == second["solver"]["auto_decision"]
    for k in a1:
        if k not in ("solve_ms", "estimator_ms"):  # wall-clock arrays
            np.testing.assert_array_equal(a1[k], a2[k], err_msg=k)


def test_auto_keeps_a_primary_that_rarely_falls_back(fake):
    fake({0, 5, 9})
    summary, _ = simulate(cfg())
    s = summary["solver"]
    d = s["auto_decision"]
    assert d["kept"] == "sqp" and d["at_step"] == 20 and "switched" not in d
    assert d["why"].startswith("3 of the first 20 steps went to ipopt")
    assert s["name"] == "sqp" and s["ran"]["ipopt"] == 3
    assert solver_words(s) == f"0 failures, 3 of {s['n_solves']} steps by IPOPT"


def test_a_short_run_is_not_judged(fake):
    fake({0, 1, 2})
    summary, _ = simulate(cfg(duration=2.0))
    d = summary["solver"]["auto_decision"]
    assert d["kept"] == "sqp" and d["at_step"] is None and "fewer than the 20" in d["why"]


def test_an_explicit_solver_never_switches(fake):
    f = fake(range(10_000))  # fails every step
    config = cfg(solver="sqp")
    c = resolve(config).settings
    summary, _ = simulate(config)
    s = summary["solver"]
    assert f.calls == c.steps and s["name"] == "sqp" and s["auto_decision"] is None
    assert s["retries"] == c.steps and s["ran"] == {"ipopt": c.steps}
    assert solver_words(s) == f"0 failures, {c.steps} of {c.steps} steps by IPOPT"


def test_no_retries_say_failures_and_the_shifted_plans():
    assert solver_words({"failures": 2, "retries": 0, "n_solves": 50,
                         "ran": {"sqp": 48, "shifted-plan": 2}}) == (
        "2 failures, 2 of 50 steps on the shifted plan (no solver succeeded)")
    assert solver_words({"failures": 3, "retries": 3, "n_solves": 50,
                         "ran": {"sqp": 47, "ipopt": 1, "shifted-plan": 2}}) == (
        "3 failures, 1 of 50 steps by IPOPT, 2 of 50 steps on the shifted plan (no solver "
        "succeeded)")


def test_the_simulate_line_counts_the_steps_by_ipopt(fake, tmp_path, capsys):
    from obsanalysis.cli import main

    fake(set(range(20)))
    assert main(["simulate", "--model", "unicycle", "--target", "static", "--metric", "O1",
                 "--alpha", "0.5", "--duration", "8", "--out", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "0 failures, 40 of 40 steps by IPOPT (auto: sqp switched to ipopt at step 20: " \
           "20 of the first 20 steps went to ipopt" in out


def test_a_compile_is_announced_timed_and_left_out_of_the_wall_time(fake, capsys):
    fake(delay=0.6)
    config = cfg(duration=2.0)
    t0 = time.perf_counter()
    summary, _ = simulate(config)
    total = time.perf_counter() - t0
    err = capsys.readouterr().err
    c = resolve(config).settings
    assert f"compiling unicycle O1: solver sqp, {c.N} stages [fake_sqp] to C once" in err
    assert summary["compile_time_s"] >= 0.6
    assert summary["wall_time_s"] <= total - 0.6 + 1e-6
    again, _ = simulate(config)  # the same build, reused: nothing compiled
    assert again["compile_time_s"] == 0.0 and "compiling" not in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None,
                    reason="no C compiler")
def test_compile_cached_announces_only_what_the_cache_lacks(tmp_path, monkeypatch, capsys):
    import casadi as ca

    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path))
    x = ca.SX.sym("x")
    fn = ca.Function("announce_probe", [x], [ca.sin(x) * x])
    with cache.building("a probe") as rec:
        assert cache.compiled_functions([fn]) is not None
    err = capsys.readouterr().err
    assert "compiling a probe [announce_probe] to C once (not in the cache " in err
    assert rec.seconds > 0 and rec.libraries == ["announce_probe"]
    with cache.building("a probe") as rec:
        assert cache.compiled_functions([fn]) is not None
    assert capsys.readouterr().err == "" and rec.seconds == 0.0
