"""Long horizons: past the dense solvers' size budget ``auto`` picks FATROP on the
stage-ordered NLP, says so, and the build stays small (obsanalysis.nmpc.presets)."""

from __future__ import annotations

import pytest

from obsanalysis.errors import ConfigError
from obsanalysis.nmpc import presets


def test_auto_keeps_the_dense_sqp_within_the_budget():
    assert presets.primary("auto", "O1", 3, N=5, nu=2)[0] == "sqp"  # the default unicycle
    assert presets.primary("auto", "O2", 18, N=10, nu=3)[0] == "sqp-stages"  # the fish
    assert presets.primary("auto", "O1", 3)[0] == "sqp"  # no horizon given: as before


@pytest.mark.parametrize("nx,N,nu,metric,want", [
    (3, 16, 2, "O1", ["fatrop"]),
    (3, 200, 2, "O3", ["fatrop"]),
    (18, 11, 3, "O1", ["fatrop-stages", "fatrop"]),
    (18, 50, 3, "O3", ["ipopt"]),  # no staged solver for O3 on a large model
    (3, 200, 2, "O4", ["ipopt"]),
])
def test_auto_leaves_the_dense_solvers_past_the_budget(nx, N, nu, metric, want):
    assert N * nu > presets.AUTO_DENSE_MAX_VARS
    assert presets.primary("auto", metric, nx, N=N, nu=nu) == want
    assert presets.primary("auto", metric, nx, isolated=True, N=N, nu=nu) == (
        ["ipopt"] if want == ["ipopt"] else list(presets.ISOLATED))


@pytest.mark.parametrize("name", ["sqp", "sqp-stages", "rti"])
def test_a_dense_solver_asked_for_past_its_limit_is_refused(name):
    with pytest.raises(ConfigError, match=r"decision variables, more than 60.*'auto'"):
        presets.primary(name, "O1", 3, N=31, nu=2)
    assert presets.primary(name, "O1", 3, N=30, nu=2) == [name]


def test_the_note_names_the_budget_and_the_pick():
    note = presets.budget_note(50, 2, "fatrop")
    assert "50 stages x 2 inputs = 100 decision variables" in note
    assert "budget of 30" in note and "'fatrop'" in note


@pytest.mark.slow
def test_a_50_stage_unicycle_builds_without_compiling_and_says_so(tmp_path, monkeypatch,
                                                                   capsys):
    from obsanalysis.nmpc import cache
    from obsanalysis.runtime import closed_loop as cl
    from obsanalysis.settings import make_settings

    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path))
    c = make_settings({"nmpc": {"horizon": 10.0, "max_iter": 1000},
                       "simulation": {"duration": 1.0}},
                      model="unicycle")
    built = len(cache.BUILDS)
    summary, _ = cl.simulate(c)
    assert len(cache.BUILDS) == built  # nothing compiled
    assert summary["solver"]["name"] == "fatrop"
    assert "past the dense solvers' build budget" in summary["solver"]["note"]
    assert capsys.readouterr().err.count("note: solver 'auto': 50 stages") == 1
    assert summary["solver"]["ran"] == {"fatrop": 5}  # a cold start needs > 100 iterations


def test_the_iteration_limit_grows_with_the_horizon_unless_set():
    from obsanalysis.settings import (
        ITERATIONS_PER_STAGE,
        default_max_iter,
        from_dict,
        make_settings,
    )

    assert ITERATIONS_PER_STAGE == 5
    assert [default_max_iter(h, 0.2) for h in (0.2, 1.0, 4.0, 4.2, 10.0, 40.0)] == [
        100, 100, 100, 105, 250, 1000]
    assert make_settings().nmpc.max_iter == 100  # the paper's 5 stages: as before
    assert make_settings(model="fish").nmpc.max_iter == 100  # 10 stages of 1 s
    assert make_settings({"nmpc": {"horizon": 40.0}}).nmpc.max_iter == 1000
    assert make_settings({"simulation": {"dt": 0.1}, "nmpc": {"horizon": 10.0}}
                         ).nmpc.max_iter == 500
    assert make_settings({"nmpc": {"horizon": 40.0, "max_iter": 60}}).nmpc.max_iter == 60
    assert make_settings({"nmpc": {"horizon": 40.0}}, max_iter=7).nmpc.max_iter == 7
    # a results file records the limit it ran with: read back, it is that limit
    c = make_settings({"nmpc": {"horizon": 10.0}})
    assert from_dict(c.to_dict()).nmpc.max_iter == 250
    assert from_dict({**c.to_dict(), "nmpc": {**c.to_dict()["nmpc"], "max_iter": 100}}
                     ).nmpc.max_iter == 100
    with pytest.raises(ConfigError, match="horizon"):
        make_settings({"nmpc": {"horizon": "long"}})
