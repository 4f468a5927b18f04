"""The Python API exported from ``obsanalysis``: result objects, not paths."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import obsanalysis as oa
from obsanalysis.errors import ConfigError, InputError
from obsanalysis.results import read_run


def test_import_is_light():
    """``import obsanalysis`` loads neither SymPy nor CasADi (they load on call)."""
    code = ("import sys, obsanalysis; "
            "print(any(m in sys.modules for m in ('sympy', 'casadi')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"


def test_load_model_catalogue_and_file():
    m = oa.load_model("unicycle")
    assert m.state_names == ["x_r", "y_r", "psi"]
    f = oa.load_model("examples/unicycle.toml")
    assert f.n == 3


def test_simulate_returns_summary_and_trajectory(tmp_path):
    r = oa.simulate("unicycle", target="moving", metric="O2", alpha=0.4, seed=1,
                    duration=2.0, settings={"scenario": {"range_std": 0.05}})
    c = r.settings
    assert (c.scenario.target, c.nmpc.metric, c.nmpc.alpha, c.scenario.seed,
            c.scenario.range_std) == ("moving", "O2", 0.4, 1, 0.05)
    again = oa.simulate("unicycle", target="moving", metric="O2", alpha=0.4, seed=1,
                        duration=2.0, settings=r.settings)
    assert again.summary["tracking_error"] == r.summary["tracking_error"]
    K = 10
    assert r.trajectory["x_true"].shape == (K + 1, 3) and r.trajectory["u"].shape == (K, 2)
    assert r.summary["tracking_error"]["mean"] == pytest.approx(
        float(np.mean(r.trajectory["track_error"])))
    assert r.summary["solver"]["requested"] == "auto"
    assert r.summary["solver"]["name"] != "auto"  # the solver that actually ran
    d = r.save(tmp_path / "run")
    s, z = read_run(d, r.summary["key"])
    assert s["tracking_error"] == r.summary["tracking_error"]
    np.testing.assert_array_equal(z["x_true"], r.trajectory["x_true"])


def test_simulate_refuses_bad_settings():
    with pytest.raises(ConfigError, match="range_std must be at most"):
        oa.simulate("unicycle", duration=1.0, settings={"scenario": {"range_std": 1e9}})


def test_study_and_report_objects(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[simulation]\nduration = 1.0\n")
    s = oa.run_study("I", tmp_path / "study", config_path=cfg, jobs=1)
    assert isinstance(s, oa.StudyResult) and s.path.name == "study.json"
    assert [t["id"] for t in s.tables] == ["I"] and not s.failed
    assert {c["id"] for c in s.claims} >= {"C1", "C2"}
    t = s.table("I")  # a DataFrame with pandas, else plain rows
    rows = t.to_dict("records") if hasattr(t, "to_dict") else t
    assert [r["alpha"] for r in rows] == [float(a) for a in s.tables[0]["alphas"]]
    assert all(r["table"] == "I" and "divergence_fraction" in r for r in rows)
    with pytest.raises(InputError, match="no table 'IX'") as e:
        s.table("IX")
    assert e.value.param == "name"
    # HTML, no exports, no figure pool: the exports are tests/test_report_caches.py's
    rep = oa.render_report(s, tmp_path / "report", formats=("html",), exports=False, jobs=1)
    assert rep.pdf is None and rep.html.read_text(encoding="utf-8").startswith("<!DOCTYPE")


def test_derive_returns_a_derivation():
    d = oa.derive("unicycle", order=3)
    assert d.generic_rank == 3 and d.O.shape == (8, 3)
    assert d.to_dict()["generic_rank"] == 3
    m = oa.load_model("examples/unicycle.toml")
    assert oa.derive(m, order=3).generic_rank == 3
    import obsanalysis.symbolic.derivation  # noqa: F401 - the module does not shadow the function

    assert callable(oa.derive) and oa.derive.__module__ == "obsanalysis.api"
