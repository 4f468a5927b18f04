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


def _run(alpha, metric="O2", **nmpc):
    cfg = make_settings({"nmpc": {"solver": "ipopt", **nmpc}}, model=VESSEL, target="static",
                        metric=metric, alpha=alpha, duration=40.0)
    return simulate(resolve(cfg))


def test_alpha_means_something_on_a_true_range_output():
    """The vessel measures the true range sqrt(x^2 + y^2) and a compass, its speed
    unmeasured: with the normalised information form, alpha = 0.1 keeps the vessel out at
    range gathering information and alpha = 0.9 closes in; the raw information form (as
    the paper's raw cost on a true range) makes both the same loop."""
    (s1, a1), (s9, a9) = _run(0.1), _run(0.9)
    assert s1["cost"]["scales"] is not None and s1["cost"]["metric_form"] == "information"
    t1, t9 = a1["track_error"].mean(), a9["track_error"].mean()
    assert t1 > t9 + 3.0, (t1, t9)
    assert s1["solver"]["failures"] == 0 and s9["solver"]["failures"] <= 5
    (_, b1), (_, b9) = _run(0.1, normalise="none"), _run(0.9, normalise="none")
    assert abs(b1["track_error"].mean() - b9["track_error"].mean()) < 0.5


def test_o4_with_memory_runs_on_a_model_file():
    s, a = _run(0.5, metric="O4")
    assert s["cost"]["gramian_prior"] == "filter"
    assert np.isfinite(a["track_error"]).all() and s["solver"]["failures"] <= 5
