"""benchmarks/bench_acados.py: the problem data it hands the acados child, and its venv.

The fast tests never reach a registry nor acados: the exported problem is rebuilt by the
child's own :class:`Problem` in the project's CasADi and must give our cost at the random
points; the venv set-up refuses a directory it did not make. The slow test runs a short
comparison when the benchmark's venv already exists (it never installs). No timing is
asserted.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from benchmarks import bench_acados


def _child():
    spec = importlib.util.spec_from_file_location("acados_child", bench_acados.CHILD)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def data():
    return bench_acados.problem_data(steps=5, n_checks=4)


def test_problem_data_round_trips_through_json(data):
    back = json.loads(json.dumps(data))
    assert back == data
    assert back["N"] == 5 and back["alpha"] == 0.4 and back["rk4_substeps"] == 1
    assert back["x0"] == [-5.0, -5.0, 0.0] and back["u0"] == [0.0, 0.0]
    assert len(back["checks"]["stage"]) == len(back["checks"]["horizon"]) == 4


def test_child_rebuilds_our_cost_from_the_closed_forms(data):
    child = _child()
    pb = child.Problem(json.loads(json.dumps(data)))
    chk = child.check(pb, data)
    assert chk["passes"], chk["max_rel_diff"]
    assert chk["n_points"] == 8


def test_child_imports_nothing_of_ours():
    src = bench_acados.CHILD.read_text()
    assert "obsanalysis" not in "".join(
        ln for ln in src.splitlines() if ln.lstrip().startswith(("import", "from")))


def test_venv_not_made_here_is_left_alone(tmp_path):
    (tmp_path / "something").write_text("")
    py, why = bench_acados.ensure_venv(tmp_path, install=True)
    assert py is None and "not touched" in why
    assert (tmp_path / "something").exists()


def test_no_install_skips_with_a_reason(tmp_path):
    py, why = bench_acados.ensure_venv(tmp_path / "absent", install=False)
    assert py is None and "--no-install" in why
    assert not (tmp_path / "absent").exists()


@pytest.mark.slow
def test_short_comparison_when_the_venv_exists():
    if not Path(bench_acados.DEFAULT_VENV, bench_acados.MARKER).exists():
        pytest.skip(f"no acados venv at {bench_acados.DEFAULT_VENV} (run the benchmark once)")
    res = bench_acados.run(steps=10, rounds=1, install=False, log=lambda m: None)
    if "paths" not in res:
        pytest.skip(res.get("skipped", "acados unavailable"))
    assert res["cost_check"]["passes"]
    for name in ("ours_sqp", "ours_ipopt", *(f"acados_{v['name']}" for v in
                                              bench_acados.VARIANTS)):
        r = res["paths"][name]
        assert r["step_ms"]["n"] == 10 and r["tracking_error_mean"] > 0
    assert res["paths"]["acados_rti"]["acados_cost_vs_child_max_rel"] <= 1e-9


def test_table_rows_of_the_recorded_results():
    from benchmarks.__main__ import acados_rows

    res = json.loads(Path(bench_acados.__file__).with_name("results_acados.json").read_text())
    rows = acados_rows(res)
    assert {r[1] for r in rows} >= {"ours_sqp", "ours_ipopt", "acados_rti"}
    assert all(len(r) == 7 for r in rows)
    assert acados_rows({"skipped": "no wheel"})[0][1] == "skipped: no wheel"
    assert acados_rows({}) == []
