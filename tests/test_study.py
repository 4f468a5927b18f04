"""Study, sweep, cache, executors and ensemble statistics."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from obsanalysis import __version__
from obsanalysis.cli import main
from obsanalysis.errors import InputError
from obsanalysis.settings import make_settings
from obsanalysis.stats import mean_ci, t975
from obsanalysis.study.pipeline import run_study, run_sweep
from obsanalysis.study.sweep import sweep_configs
from obsanalysis.study.tables import TABLE_IDS
from obsanalysis.textvalues import parse_grid, parse_tables, parse_weights

SHORT = {"duration": 4.0}


def _config_file(tmp_path, text="[simulation]\nduration = 4.0\n"):
    p = tmp_path / "short.toml"
    p.write_text(text)
    return p


# -- statistics ------------------------------------------------------------------------
def test_t_quantiles_match_known_values():
    assert t975(1) == pytest.approx(12.7062)
    assert t975(10) == pytest.approx(2.2281)
    assert 2.0211 > t975(50) > 2.0003          # interpolated between 40 and 60
    assert t975(10**6) == pytest.approx(1.95996, abs=1e-3)


def test_confidence_interval_covers_known_mean_at_95_percent():
    """Synthetic case with a known answer: N(3, 2^2) samples of size 8."""
    rng = np.random.default_rng(42)
    trials, hits = 4000, 0
    for _ in range(trials):
        m, lo, hi = mean_ci(rng.normal(3.0, 2.0, 8))
        hits += lo <= 3.0 <= hi
    assert abs(hits / trials - 0.95) < 0.015


def test_confidence_interval_closed_form():
    v = [1.0, 2.0, 3.0, 4.0]
    m, lo, hi = mean_ci(v)
    half = t975(3) * np.std(v, ddof=1) / 2
    assert (m, lo, hi) == pytest.approx((2.5, 2.5 - half, 2.5 + half))
    assert mean_ci([5.0]) == (5.0, 5.0, 5.0)
    assert all(math.isnan(x) for x in mean_ci([]))


# -- parsing ---------------------------------------------------------------------------
def test_parse_tables():
    assert parse_tables("all", TABLE_IDS) == list(TABLE_IDS)
    assert parse_tables("I-VI", TABLE_IDS) == ["I", "II", "III", "IV", "V", "VI"]
    assert parse_tables("iii,I", TABLE_IDS) == ["I", "III"]
    for bad, msg in [("IX", "unknown table 'IX'"), ("VI-I", "backwards"), ("", "needs a value"),
                     ("I-II-III", "unknown table")]:
        with pytest.raises(InputError, match=msg):
            parse_tables(bad, TABLE_IDS)


def test_parse_grid_and_weights():
    assert parse_grid("0:1:5", "a", 0, 1) == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert parse_grid("0.1,0.3", "a", 0, 1) == [0.1, 0.3]
    for bad, msg in [("0:1", "start:stop:count"), ("0:1:x", "not an integer"),
                     ("0:2:3", "outside"), ("a,b", "not a number"), ("0.1,,0.2", "empty"),
                     ("0:1:0", "between 1"), ("0.1,0.1", "repeats")]:
        with pytest.raises(InputError, match=msg):
            parse_grid(bad, "alphas", 0, 1)
    assert parse_weights("estimation=4") == {"tracking": 1.0, "estimation": 4.0}
    with pytest.raises(InputError, match="not tracking=W"):
        parse_weights("speed=2")
    with pytest.raises(InputError, match="non-negative"):
        parse_weights("tracking=-1")


def test_sweep_refuses_bad_seed_count():
    with pytest.raises(InputError, match="positive integer"):
        sweep_configs("unicycle", "static", "O1", [0.5], 0, {})


def test_cli_bad_study_input(tmp_path, capsys):
    assert main(["study", "--tables", "IX", "--out", str(tmp_path / "s")]) == 2
    assert "unknown table" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    assert main(["sweep", "--model", "unicycle", "--target", "static", "--metric", "O1",
                 "--alphas", "0:1:x", "--out", str(tmp_path / "w")]) == 2
    assert not (tmp_path / "w").exists()


# -- study: cache, resume, corruption, executors ---------------------------------------
def _numbers(study_path):
    s = json.loads(Path(study_path).read_text())
    return [(t["id"], t["ours"]) for t in s["tables"]]


def test_study_cache_hit_and_corruption(tmp_path, capsys):
    cfg = _config_file(tmp_path)
    p1 = run_study("I", tmp_path / "s", config_path=cfg, jobs=1, progress=False, seeds=1)
    s1 = json.loads(p1.read_text())
    assert s1["cache"]["computed"] == 3 and s1["cache"]["hits"] == 0
    t = s1["tables"][0]
    assert t["paper"]["tracking_error_mean"] == [2.0173, 2.2304, 0.9942]
    assert all(v is not None for v in t["ours"]["estimation_error_mean"])
    assert {c["id"] for c in t["claims"]} == {"C1", "C2"}
    # one seed: no noise estimate, so no verdict; the single realisation is still reported
    assert all(c["verdict"] == "not judged" and c["holds"] is None for c in t["claims"])
    assert all(c["first_seed"] in ("holds", "does not hold") for c in t["claims"])
    # second time: everything from the cache, same numbers
    p2 = run_study("I", tmp_path / "s", config_path=cfg, jobs=1, progress=False, seeds=1)
    s2 = json.loads(p2.read_text())
    assert s2["cache"]["hits"] == 3 and s2["cache"]["computed"] == 0
    assert _numbers(p1) == _numbers(p2)
    # corrupt one entry: detected, reported, recomputed
    run_dir = tmp_path / "s" / t["runs"][0][0]
    (run_dir / "trajectory.npz").write_bytes(b"not a zip")
    p3 = run_study("I", tmp_path / "s", config_path=cfg, jobs=1, progress=False, seeds=1)
    s3 = json.loads(p3.read_text())
    assert s3["cache"]["computed"] == 1 and len(s3["cache"]["corrupt"]) == 1
    assert "corrupted cache entry" in capsys.readouterr().err
    assert _numbers(p3) == _numbers(p1)


def test_study_json_judges_claims_on_the_paired_seeds(tmp_path):
    cfg = _config_file(tmp_path)
    s = json.loads(run_study("I", tmp_path / "s", config_path=cfg, jobs=1, progress=False,
                             seeds=3).read_text())
    t = s["tables"][0]
    ens = t["ensemble"]
    assert s["seeds"] == 3 and ens["seed_list"] == [0, 1, 2]
    for r, per_alpha in ens["per_seed"].items():
        assert [len(v) for v in per_alpha] == [3, 3, 3], r
    div = ens["per_seed"]["diverged"]
    for r in t["ours"]:  # the table beside the paper is seed 0 alone, one realisation
        assert t["ours"][r] == [v[0] for v in ens["per_seed"][r]]
        for i, ((lo, hi), m, vals) in enumerate(zip(ens["ci95"][r], ens["mean"][r],
                                                    ens["per_seed"][r])):
            conv = [v for v, f in zip(vals, div[i]) if not f] or vals  # divergence apart
            assert 0 < lo <= hi and m == pytest.approx(np.mean(conv))
            assert ens["mean_all"][r][i] == pytest.approx(np.mean(vals))
    for i, d in enumerate(ens["divergence"]):
        assert d["runs"] == 3 and d["diverged"] == sum(div[i])
        assert 0 <= d["wilson95"][0] <= d["fraction"] <= d["wilson95"][1] <= 1
    for c in t["claims"]:
        assert c["verdict"] in ("holds", "does not hold", "within noise")
        assert c["robustness"] == len(c["held_in"]) / 3 and c["seeds"] == 3
        assert c["provisional"] and c["label"].startswith(c["verdict"] + " (provisional")
        m = len(c["comparisons"])
        for k in c["comparisons"]:  # each difference recomputed from the per-seed values
            a = ens["per_seed"][k["row"]][t["alphas"].index(k["alpha_a"])]
            b = ens["per_seed"][k["row"]][t["alphas"].index(k["alpha_b"])]
            pairs = [(x, y) for x, y, fa, fb in zip(a, b, div[t["alphas"].index(k["alpha_a"])],
                                                    div[t["alphas"].index(k["alpha_b"])])
                     if not (fa or fb)]  # the seeds converged at both alphas
            assert k["mean"] == pytest.approx(np.mean([x - k["factor"] * y for x, y in pairs]))
            assert k["sign"] == (1 if k["ci95"][0] > 0 else -1 if k["ci95"][1] < 0 else 0)
            assert k["holm"]["family"] == m and 0.05 / m <= k["holm"]["level"] <= 0.05
        # holds: every 95 % interval on the claimed side (C1 and C2 are conjunctions);
        # does not hold: one rejected on the wrong side after Holm
        fails = any(k["holm"]["rejected"] and k["mean"] < 0 for k in c["comparisons"])
        want = "does not hold" if fails else "holds" if all(
            k["sign"] == 1 for k in c["comparisons"]) else "within noise"
        assert c["verdict"] == want
        assert (c["seeds_needed_words"] == "not needed (decided)") == (want != "within noise")


def test_a_one_time_compile_is_announced(tmp_path, monkeypatch, capsys):
    import obsanalysis.nmpc as nmpc
    from obsanalysis.study.pipeline import compile_notice, execute_cached
    from obsanalysis.study.tables import table_configs

    monkeypatch.setattr(nmpc, "cache_dir", lambda: tmp_path / "nmpc")
    configs = sweep_configs("unicycle", "static", "O1", [0.5], 1, {}, duration=0.4)
    assert "compiling the NMPC solver libraries to C once" in compile_notice(configs)
    fish = table_configs({"alphas": [0.5], "model": "fish", "target": "static",
                          "metric": "O1"}, 1, True, {})
    assert "mostly the fish" in compile_notice(fish)
    (tmp_path / "nmpc").mkdir()
    (tmp_path / "nmpc" / "nlp_0.so").write_bytes(b"")
    assert compile_notice(configs) is None
    (tmp_path / "nmpc" / "nlp_0.so").unlink()
    execute_cached(configs, tmp_path / "runs", jobs=1, progress=True)
    err = capsys.readouterr().err
    assert err.index("compiling the NMPC") < err.index("[1/")  # before the build phase


def test_the_build_phase_builds_each_distinct_setup_once_costliest_first(tmp_path,
                                                                         monkeypatch):
    """The fish's builds first, builds that share the stage Hessian (every fish build,
    whatever its step) apart; what the compile cache has (a recorded build whose
    libraries are intact) is not rebuilt. The tasks: the first build of each model, then
    the cheap model's runs before the fish's other builds (a worker runs them while the
    shared library compiles, instead of waiting on its lock)."""
    from obsanalysis.nmpc import cache
    from obsanalysis.runtime import closed_loop as cl
    from obsanalysis.study import builds
    from obsanalysis.study.tables import table_configs

    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path))
    uni = sweep_configs("unicycle", "static", "O1", [0.2, 0.5], 2, {}, duration=0.4)
    fish = [c for m in ("O1", "O2") for c in table_configs(
        {"alphas": [0.5], "model": "fish", "target": "static", "metric": m}, 2, True, {})]
    slow = fish[0].replace(dt=0.2, horizon=1.0)
    plan = builds.build_plan(uni + fish + [slow])
    got = [(c.scenario.model, c.nmpc.metric, c.simulation.dt) for c in plan]
    assert got == [("fish", "O1", fish[0].simulation.dt), ("unicycle", "O1", 0.2),
                   ("fish", "O2", fish[0].simulation.dt), ("fish", "O1", 0.2)]
    runs = [[uni[0], uni[1]], [fish[0]], [slow]]
    order = builds.schedule(plan, runs)
    assert order[:2] == [("build", 0), ("build", 1)]  # the first of each model
    assert order.index(("runs", 0)) < order.index(("build", 2)) < order.index(("runs", 1))
    assert sorted(order) == sorted([("build", i) for i in range(4)]
                                   + [("runs", j) for j in range(3)])
    run = cl.resolve(uni[0])
    key = cl._build_key(run.settings) + cl.__version__
    cache.record_build(key, [])  # a build that compiles nothing
    assert cl.build_ready(uni[0])
    assert [c.scenario.model for c in builds.build_plan(uni)] == []
    so = tmp_path / "nmpc" / "x.so"
    so.write_bytes(b"lib")
    cache.record_build(key, [so.name])
    assert not cl.build_ready(uni[0])  # not sealed: built again


def test_default_seeds_are_eight_for_study_and_report_one_for_sweep():
    from obsanalysis.cli import build_parser
    from obsanalysis.study.tables import DEFAULT_SEEDS, resolve_seeds

    p = build_parser()
    assert p.parse_args(["study", "--out", "x"]).seeds is None
    assert p.parse_args(["report"]).seeds is None
    assert resolve_seeds(None) == DEFAULT_SEEDS >= 8
    assert p.parse_args(["sweep", "--model", "unicycle", "--target", "static", "--metric",
                         "O1", "--out", "x"]).seeds == 1
    for bad in (0, -2, True, 1.5):
        with pytest.raises(InputError, match="positive integer"):
            resolve_seeds(bad)


def test_pool_equals_serial(tmp_path):
    cfg = _config_file(tmp_path)
    serial = run_study("II", tmp_path / "a", config_path=cfg, jobs=1, progress=False,
                       seeds=1)
    pooled = run_study("II", tmp_path / "b", config_path=cfg, jobs=2, progress=False,
                       seeds=1)
    assert _numbers(serial) == _numbers(pooled)


@pytest.mark.slow  # worker processes, a Dask cluster or a connect time-out: 3-5 s each
def test_dask_local_cluster_equals_serial(tmp_path):
    distributed = pytest.importorskip("distributed")
    cfg = _config_file(tmp_path)
    serial = run_study("I", tmp_path / "a", config_path=cfg, jobs=1, progress=False, seeds=1)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        viadask = run_study("I", tmp_path / "b", config_path=cfg, client=client,
                            progress=False, seeds=1)
    assert _numbers(serial) == _numbers(viadask)


@pytest.mark.slow  # worker processes, a Dask cluster or a connect time-out: 3-5 s each
def test_unreachable_scheduler_is_a_clear_error(tmp_path, capsys):
    cfg = _config_file(tmp_path)
    rc = main(["study", "--tables", "I", "--seeds", "1", "--config", str(cfg), "--scheduler",
               "tcp://127.0.0.1:1", "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot reach the Dask scheduler" in err and "Traceback" not in err


@pytest.mark.slow  # worker processes, a Dask cluster or a connect time-out: 3-5 s each
def test_sweep_two_workers_equals_serial(tmp_path):
    kw = dict(model="unicycle", target="static", metric="O2", alphas="0.2,0.6",
              seeds=2, duration=4.0, progress=False)
    a = json.loads(run_sweep(out_dir=tmp_path / "a", jobs=1, **kw).read_text())
    b = json.loads(run_sweep(out_dir=tmp_path / "b", jobs=2, **kw).read_text())
    assert a["points"] == b["points"] and a["divergence_map"] == b["divergence_map"]
    assert [p["runs"] for p in a["points"]] == [2, 2]
    assert a["best"]["alpha"] in (0.2, 0.6)


def test_sweep_divergence_map_grid(tmp_path):
    res = json.loads(run_sweep("unicycle", "static", "O1", "0.5", tmp_path / "m",
                               ranges="3,6", noises="0.05,0.2", duration=4.0, jobs=1,
                               progress=False).read_text())
    cells = {(c["initial_range"], c["range_std"]) for c in res["divergence_map"]}
    assert cells == {(3.0, 0.05), (3.0, 0.2), (6.0, 0.05), (6.0, 0.2)}
    assert all(0.0 <= c["divergence_fraction"] <= 1.0 for c in res["divergence_map"])


def test_killed_sweep_resumes_only_unfinished_runs(tmp_path):
    out = tmp_path / "sw"
    cmd = [sys.executable, "-m", "obsanalysis", "sweep", "--model", "unicycle", "--target",
           "static", "--metric", "O1", "--alphas", "0:1:6", "--duration", "6", "--jobs", "1",
           "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    runs = out / "runs"
    while time.time() < deadline:
        done = list(runs.glob("*/summary.json")) if runs.exists() else []
        if len(done) >= 2 or proc.poll() is not None:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = len(list(runs.glob("*/summary.json")))
    assert 1 <= finished, "the sweep was killed before any run finished"
    res = json.loads(run_sweep("unicycle", "static", "O1", "0:1:6", out, duration=6,
                               jobs=1, progress=False).read_text())
    assert res["cache"]["hits"] == finished
    assert res["cache"]["computed"] == 6 - finished


def _label(config):
    """A worker for the test below: no run, only the configuration's label."""
    return config.label


def test_the_executor_runs_the_worker_it_is_given():
    from obsanalysis.study.executor import execute

    configs = sweep_configs("unicycle", "static", "O1", [0.2, 0.8], 1, {}, duration=2.0)
    out = list(execute(configs, worker=_label, jobs=1))
    assert out == [(0, configs[0].label, None), (1, configs[1].label, None)]
    with pytest.raises(TypeError, match="worker"):
        execute(configs, jobs=1)


def _die_once(config):
    """Worker function for the test below: the first call kills its worker process."""
    from obsanalysis.runtime.closed_loop import simulate

    marker = Path(os.environ["OBS_TEST_DIE_MARKER"])
    try:
        marker.touch(exist_ok=False)
    except FileExistsError:
        return simulate(config)
    os._exit(17)


@pytest.mark.slow  # worker processes, a Dask cluster or a connect time-out: 3-5 s each
def test_dying_worker_loses_only_its_run_which_is_retried(tmp_path, monkeypatch):
    from obsanalysis.study.executor import _pool

    monkeypatch.setenv("OBS_TEST_DIE_MARKER", str(tmp_path / "died"))
    configs = sweep_configs("unicycle", "static", "O1", [0.2, 0.8], 1, {}, duration=2.0)
    out = sorted(_pool(configs, 2, worker=_die_once), key=lambda r: r[0])
    assert (tmp_path / "died").exists()          # a worker really died
    assert [i for i, _, _ in out] == [0, 1]      # every run came back once
    assert all(err is None and res is not None for _, res, err in out)
    serial = [run_one_direct(c) for c in configs]
    assert [r[1][0]["tracking_error"] for r in out] == [s["tracking_error"] for s in serial]


def run_one_direct(config):
    from obsanalysis.runtime.closed_loop import simulate

    return simulate(config)[0]


def test_version_in_cache_key():
    c = sweep_configs("unicycle", "static", "O1", [0.5], 1, {})[0]
    assert c.key(__version__) != c.key(__version__ + "x")
    assert c.key(__version__) == c.replace().key(__version__)


# -- slow: the default ensemble -----------------------------------------------------------
@pytest.mark.slow
def test_default_study_judges_every_unicycle_claim_on_eight_paired_seeds(tmp_path):
    """Tables I-VI at their default duration over the default seeds: every claim gets one
    of the three verdicts, consistent with the signs of its paired differences."""
    s = json.loads(run_study("I-VI", tmp_path / "s", jobs=2, progress=False).read_text())
    assert s["seeds"] >= 8 and not s["failed"]
    for t in s["tables"]:
        assert t["complete"]
        for c in t["claims"]:
            signs = [k["sign"] for k in c["comparisons"]]
            assert c["verdict"] in ("holds", "does not hold", "within noise")
            assert c["seeds"] == s["seeds"] and 0 <= c["robustness"] <= 1
            if c["verdict"] == "holds" and c["id"] != "C6":  # C6 has an "or"
                assert -1 not in signs
            if c["verdict"] == "does not hold":
                assert -1 in signs
        for r, cis in t["ensemble"]["ci95"].items():
            assert all(0 < lo <= hi for lo, hi in cis), r


def test_sweep_intervals_of_error_norms_stay_positive():
    """One seed far off (an estimate that diverged) must not pull the interval of a
    positive mean below zero: the front uses the log-t interval (stats.positive_mean_ci)."""
    from obsanalysis.study.sweep import front

    configs = sweep_configs("unicycle", "static", "O1", [0.5], 3, {})
    records = {c.key(__version__): {"summary": {
        "tracking_error": {"mean": v}, "estimation_error": {"mean": v / 10},
        "ekf": {"diverged": False}}} for c, v in zip(configs, (0.1, 0.12, 5.0))}
    p = front(configs, records, {"tracking": 1.0, "estimation": 1.0})["points"][0]
    for key in ("tracking_ci95", "estimation_ci95"):
        lo, hi = p[key]
        assert 0 < lo < hi
    assert p["tracking_mean"] == pytest.approx((0.1 + 0.12 + 5.0) / 3)


def test_sweep_front_leaves_out_a_point_without_finite_means():
    """An alpha whose runs all lack a tracking error has a NaN mean: it is neither
    Pareto-optimal nor the best point, whatever its place in the grid (stats.pareto_mask,
    stats.weighted_argmin)."""
    from obsanalysis.study.sweep import front

    configs = sweep_configs("unicycle", "static", "O1", [0.0, 0.5, 1.0], 1, {})
    means = (None, 2.0, 1.0)
    records = {c.key(__version__): {"summary": {
        "tracking_error": {"mean": m}, "estimation_error": {"mean": 0.1},
        "ekf": {"diverged": False}}} for c, m in zip(configs, means)}
    got = front(configs, records, {"tracking": 1.0, "estimation": 1.0})
    assert [p["pareto"] for p in got["points"]] == [False, False, True]
    assert got["best"]["alpha"] == 1.0


def test_meanwhile_runs_once_while_runs_are_outstanding_and_not_on_a_full_cache(tmp_path):
    """execute_cached's ``meanwhile`` (the report's derivations during its runs): called
    once, in this process, when the second task finished (on an empty compile cache the
    first tasks are builds, so none or one run is recorded by then, the others waiting);
    not at all when the cache holds every run (nothing to overlap)."""
    from obsanalysis.study.pipeline import execute_cached

    # three metrics: three builds, so three tasks (runs of one build go as one batch)
    configs = [make_settings(model="unicycle", duration=0.4, metric=m) for m in ("O1", "O2", "O3")]
    runs, seen = tmp_path / "runs", []

    def meanwhile():
        seen.append(len(list(runs.glob("*/summary.json"))))

    ex = execute_cached(configs, runs, jobs=1, progress=False, meanwhile=meanwhile)
    # once, while at least two runs wait to be written
    assert ex["computed"] == 3 and len(seen) == 1 and seen[0] <= 1
    again = execute_cached(configs, runs, jobs=1, progress=False,
                           meanwhile=lambda: seen.append("again"))
    assert again["hits"] == 3 and len(seen) == 1


def test_the_report_derives_its_models_while_the_study_runs(tmp_path, monkeypatch):
    """run_report hands the derivations of the tables' models to the study as its
    ``meanwhile``; after the runs the report reads them from the study's report cache
    (derived once)."""
    from obsanalysis.report import render
    from obsanalysis.study import pipeline as P
    from obsanalysis.symbolic import latex

    derived, real_latex = [], latex.latex_of
    monkeypatch.setattr(latex, "latex_of", lambda d: derived.append(d.model.name)
                        or real_latex(d))
    real, order = P.execute_cached, []

    def execute_cached(configs, cache_dir, **kw):
        order.append(kw.get("meanwhile") is not None and not derived)
        out = real(configs, cache_dir, **kw)
        order.append(list(derived))
        return out

    monkeypatch.setattr(P, "execute_cached", execute_cached)
    got = {}
    monkeypatch.setattr(render, "render_report",
                        lambda *a, derivations=None, **kw: got.update(derivations) or {})
    cfg = _config_file(tmp_path, "[simulation]\nduration = 0.6\n")
    P.run_report("I,II", tmp_path / "rep", seeds=1, jobs=1, config_path=cfg, formats="html",
                 progress=False)  # two builds: two tasks
    assert order == [True, ["unicycle"]]  # derived during the study's runs
    assert derived == ["unicycle"] and list(got) == ["unicycle"]  # and not again after
