"""Observability-aware control of a user's own vehicle: the planner sees every fused
sensor (metric_form = information), the cost is scale-free (normalise), O4 remembers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from obsanalysis.runtime.closed_loop import resolve, simulate
from obsanalysis.settings import make_settings

ROOT = Path(__file__).resolve().parent.parent
VESSEL = str(ROOT / "examples" / "vessel.toml")


def test_model_files_default_to_the_information_form_and_the_catalogue_to_the_paper():
    f = resolve(make_settings(model=VESSEL, target="static", metric="O2", alpha=0.5))
    assert (f.settings.nmpc.metric_form, f.settings.nmpc.normalise) == ("information",
                                                                        "each_plan")
    c = resolve(make_settings(model="unicycle", target="static", metric="O2", alpha=0.5))
    assert (c.settings.nmpc.metric_form, c.settings.nmpc.normalise) == ("paper", "none")


@pytest.mark.parametrize("key,value", [("metric_form", "fisher"), ("normalise", "max"),
                                       ("gramian_prior", "yes")])
def test_unknown_cost_options_are_refused(key, value):
    from obsanalysis.errors import ConfigError

    with pytest.raises(ConfigError, match=f"unknown {key} '{value}'"):
        make_settings({"nmpc": {key: value}})


def _run(alpha, metric="O2", duration=40.0, **scenario_or_nmpc):
    scenario = {k: scenario_or_nmpc.pop(k) for k in ("initial_range",) if k in scenario_or_nmpc}
    cfg = make_settings({"nmpc": {"solver": "ipopt", **scenario_or_nmpc}}, model=VESSEL,
                        target="static", metric=metric, alpha=alpha, duration=duration,
                        **scenario)
    return simulate(resolve(cfg))


def test_alpha_means_something_on_a_true_range_output():
    """The vessel measures the true range sqrt(x^2 + y^2) and a compass, its speed
    unmeasured: with the normalised information form, alpha = 0.1 keeps the vessel out at
    range gathering information and alpha = 0.9 closes in; the raw information form (as
    the paper's raw cost on a true range) makes both the same loop. 25 s runs: the gap
    in mean range is 4.7 m there (6.5 m after 40 s), the raw cost's 0.02 m."""
    (s1, a1), (s9, a9) = _run(0.1, duration=25.0), _run(0.9, duration=25.0)
    assert s1["cost"]["scales"] is not None and s1["cost"]["metric_form"] == "information"
    t1, t9 = a1["track_error"].mean(), a9["track_error"].mean()
    assert t1 > t9 + 3.0, (t1, t9)
    assert s1["solver"]["failures"] == 0 and s9["solver"]["failures"] <= 5
    (_, b1), (_, b9) = (_run(a, normalise="none", duration=25.0) for a in (0.1, 0.9))
    assert abs(b1["track_error"].mean() - b9["track_error"].mean()) < 0.5


def test_o4_with_memory_runs_on_a_model_file():
    s, a = _run(0.5, metric="O4")
    assert s["cost"]["gramian_prior"] == "filter"
    assert np.isfinite(a["track_error"]).all() and s["solver"]["failures"] <= 5


DEPTH = str(ROOT / "examples" / "vehicle_3d_depth.toml")


def _depth_run(limits: bool, metric="O3", alpha=0.5, **nmpc):
    extra = {} if limits else {"state_limits": {}}
    cfg = make_settings({"nmpc": {"solver": "ipopt", **extra, **nmpc}}, model=DEPTH,
                        target="moving", metric=metric, alpha=alpha, duration=60.0)
    return simulate(resolve(cfg))


# two 60 s loops (the unconstrained one rises through the surface after 42 s): the slow
# tier's; tests/test_file_models.py's survey AUV checks a declared depth band in the fast one
@pytest.mark.slow
def test_a_depth_limit_keeps_the_vehicle_below_the_surface():
    """vehicle_3d_depth.toml declares [state_limits] z = [0, inf]: under O3 it stays below
    the surface; with the limit removed the same loop rises through it."""
    s, a = _depth_run(True)
    assert a["x_true"][:, 2].min() >= -1e-3
    assert s["constraints"]["max_violation"] <= 1e-3
    assert set(s["constraints"]["violations"]) == {"z"}
    s0, a0 = _depth_run(False)
    assert a0["x_true"][:, 2].min() < -0.02
    assert s0["constraints"]["violations"] == {}


# a 4 s horizon (20 stages, a distance constraint each) at ~1 s of CPU a simulated second
@pytest.mark.slow
def test_a_keep_out_distance_is_kept():
    """A keep-out distance (min_range) under a horizon long enough to stop in holds to 5 cm;
    without it the same loop closes in to under 2 m. Slow tier; the fast tier's check of
    min_range on the true states (IPOPT, a model file's own key) is
    tests/test_file_models.py::test_survey_auv_keeps_its_depth_band_and_keep_out_distance."""
    # from 7 m instead of the file's 10 m, for 16 s instead of 40 s: the 4 s horizon costs
    # ~1 s a simulated second; the vessel reaches the keep-out distance after 13 s, and
    # without it gets within 2 m after 14 s
    short = {"initial_range": 7.0, "duration": 16.0}
    s, a = _run(0.9, min_range=3.0, horizon=4.0, **short)  # the vessel needs ~3 s to stop
    r = a["track_error"]
    assert r[0] > 6.9
    assert r.min() >= 3.0 - 0.05 and s["constraints"]["violations"]["min_range"] <= 0.05
    _, free = _run(0.9, **short)
    assert free["track_error"].min() < 2.0


def test_an_effort_weight_lowers_the_inputs():
    _, a0 = _run(0.5)
    _, a1 = _run(0.5, effort_weight=50.0)
    assert np.abs(a1["u"]).sum() < 0.8 * np.abs(a0["u"]).sum()


def test_terminal_weight_is_single_shooting_only():
    from obsanalysis.errors import ConfigError

    cfg = make_settings({"nmpc": {"solver": "sqp", "terminal_weight": 1.0}}, model=VESSEL,
                        target="static", metric="O2", alpha=0.5, duration=1.0)
    with pytest.raises(ConfigError, match="terminal_weight is solved by 'ipopt'"):
        simulate(resolve(cfg))
    s, _ = _run(0.5, terminal_weight=1.0)
    assert s["solver"]["name"] == "ipopt"


@pytest.mark.parametrize("limits,match", [
    ({"q": [0, 1]}, "state_limits names unknown state"),
    ({"z": [1, 0]}, "lower limit 1 is above upper limit 0"),
    ({"z": [0]}, r"expected \[lower, upper\]"),
])
def test_bad_state_limits_are_refused(limits, match):
    from obsanalysis.errors import ConfigError

    cfg = make_settings({"nmpc": {"state_limits": limits}} if "q" in limits else {},
                        model=DEPTH, target="static", metric="O1", alpha=0.5)
    with pytest.raises(ConfigError, match=match):
        if "q" in limits:
            resolve(cfg)
        else:
            make_settings({"nmpc": {"state_limits": limits}}, model=DEPTH)


def test_a_model_file_declares_limits_and_weights(tmp_path):
    text = "min_range = 1.5\neffort_weight = 0.2\n" + Path(DEPTH).read_text()
    f = tmp_path / "d.toml"
    f.write_text(text)
    n = resolve(make_settings(model=str(f), target="static", metric="O1", alpha=0.5)
                ).settings.nmpc
    assert n.min_range == 1.5 and n.effort_weight == 0.2
    assert tuple(n.state_limits["z"]) == (0.0, float("inf"))
    bad = tmp_path / "b.toml"
    bad.write_text(text.replace("z = [0.0, inf]", "zz = [0.0, inf]"))
    from obsanalysis.errors import ModelError
    from obsanalysis.models import load_model

    with pytest.raises(ModelError, match="state_limits.zz: 'zz' is not a declared state"):
        load_model(str(bad))


@pytest.mark.parametrize("model,metric", [(VESSEL, "O1"), (VESSEL, "O3"),
                                          (str(ROOT / "examples" / "diff_drive_compass.toml"),
                                           "O4")])
def test_the_cost_terms_are_the_objective_at_unit_weights_bit_for_bit(model, metric):
    """normalise's scales come from one rollout a plan (transcriptions.cost_terms) that
    gives both terms; each is exactly the bare single-shooting objective at the weights
    (1, 0) and (0, 1), which the scales were taken from before, so the runs are the same."""
    import dataclasses

    import casadi as ca

    from obsanalysis.nmpc.transcriptions import cost_terms, single_shooting
    from obsanalysis.runtime.closed_loop import build

    cfg = make_settings({"nmpc": {"solver": "ipopt"}}, model=model, target="static",
                        metric=metric, alpha=0.5, duration=1.0)
    n = build(resolve(cfg)).nmpc
    bare = dataclasses.replace(n.problem, costs=None)
    nlp = single_shooting(bare)
    f = ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"]])
    terms = cost_terms(bare)
    rng = np.random.default_rng(3)
    lay = n.layout
    for _ in range(5):
        x0 = rng.normal(size=n.nx) * 3
        U = rng.uniform(np.tile(n.u_lo, n.N), np.tile(n.u_hi, n.N))
        p_stage = np.repeat(np.nan_to_num(n.fixed_p if n.fixed_p is not None
                                          else np.zeros(n.np))[:, None], n.N, 1)
        P0 = np.eye(lay.ne) * 0.3 if lay.covariance else None
        J0 = np.eye(lay.nj) * 2.0 if lay.nj else None
        ps = [lay.pack(x0, U[:n.nu], w, p_stage, P0, J0) for w in ((1.0, 0.0), (0.0, 1.0))]
        T, O = (float(t) for t in terms(U, ps[0]))
        assert np.isfinite([T, O]).all()
        assert (T, O) == (float(f(U, ps[0])), float(f(U, ps[1])))
