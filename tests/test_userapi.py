"""The Python API as a user's script meets it: models as objects and paths,
settings that repeat a run, failures that are not swallowed, errors in parameter names,
threads, the working directory, and a script without a ``__main__`` guard."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

import obsanalysis as oa
from obsanalysis.errors import InputError, RunsFailed

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
TIMING = {"solve_ms", "estimator_ms"}  # wall-clock times: the only arrays runs may differ in


def _same_run(a, b) -> None:
    assert set(a.trajectory) == set(b.trajectory)
    for k in a.trajectory:
        if k not in TIMING:
            np.testing.assert_array_equal(a.trajectory[k], b.trajectory[k], err_msg=k)
    # "key" is the cache key of the request (r.settings is the resolved request, its
    # blanks filled), so it may differ while everything the run computed is the same
    for k in ("config", "estimation_error", "estimation_error_by_state",
              "tracking_error", "ekf", "cost", "constraints"):
        assert a.summary[k] == b.summary[k], k


@pytest.fixture(scope="module")
def moving_run():
    """A moving / O2 / alpha 0.3 / seed 4 run: none of simulate()'s defaults."""
    return oa.simulate("unicycle", target="moving", metric="O2", alpha=0.3, seed=4,
                       duration=2.0)


def test_settings_repeat_a_run_exactly(moving_run):
    r = moving_run
    again = oa.simulate(settings=r.settings)
    c = again.settings
    assert (c.scenario.target, c.nmpc.metric, c.nmpc.alpha, c.scenario.seed,
            c.simulation.duration) == ("moving", "O2", 0.3, 4, 2.0)
    _same_run(r, again)
    # an argument given on top still overrides the settings
    other = oa.run_settings(settings=r.settings, alpha=0.7)
    assert other.nmpc.alpha == 0.7 and other.nmpc.metric == "O2"


def test_typed_accessors_and_plot(moving_run):
    r = moving_run
    assert r.tracking_error.mean == r.summary["tracking_error"]["mean"]
    assert r.tracking_error.max is None  # not recorded for the tracking error
    assert r.estimation_error.max == r.summary["estimation_error"]["max"]
    assert r.solver == r.summary["solver"]["name"] and r.failures == 0
    assert r.states == ["x_r", "y_r", "psi"] and r.diverged in (True, False)
    fig = r.plot()
    titles = {ax.get_title() for ax in fig.axes}
    assert {"path", "errors"} <= titles and len(fig.axes) >= 4
    with pytest.raises(InputError, match="what must be some of path") as e:
        r.plot("speed")
    assert e.value.param == "what"


def test_model_objects_and_paths_are_resolved(tmp_path, monkeypatch):
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "vessel.toml").write_text((EXAMPLES / "vessel.toml").read_text())
    (tmp_path / "vessel.toml").write_text((EXAMPLES / "unicycle.toml").read_text())
    monkeypatch.chdir(tmp_path)
    # a Path keeps its directory, resolved against the working directory at the call
    c = oa.run_settings(Path("sub/vessel.toml"))
    assert c.scenario.model == str((sub / "vessel.toml").resolve())
    assert oa.run_settings("sub/vessel.toml").scenario.model == c.scenario.model
    # a Model read from a file is that file, not a catalogue name
    m = oa.load_model(EXAMPLES / "auv_dvl.toml")
    assert oa.model_argument(m) == str((EXAMPLES / "auv_dvl.toml").resolve())
    assert oa.run_settings(m).scenario.model == str((EXAMPLES / "auv_dvl.toml").resolve())
    # a catalogue Model with its defaults is its name
    assert oa.model_argument(oa.load_model("unicycle")) == "unicycle"


def test_a_model_whose_file_changed_runs_as_loaded(tmp_path, monkeypatch):
    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path / "cache"))
    f = tmp_path / "vessel.toml"
    f.write_text((EXAMPLES / "vessel.toml").read_text())
    m = oa.load_model(f)
    f.write_text((EXAMPLES / "unicycle.toml").read_text())  # the file is another now
    spec = Path(oa.model_argument(m))
    assert spec != f.resolve() and spec.read_text() == (EXAMPLES / "vessel.toml").read_text()
    assert oa.load_model(spec).state_names == m.state_names


def test_models_that_cannot_be_recorded_are_refused():
    import dataclasses

    m = oa.load_model(EXAMPLES / "vessel.toml")
    changed = dataclasses.replace(m, description="edited in Python")
    changed = dataclasses.replace(changed, f=tuple(2 * e for e in m.f))
    with pytest.raises(InputError, match="changed after it was read") as e:
        oa.model_argument(changed)
    assert e.value.param == "model"
    with pytest.raises(InputError, match="model must be a Model, a catalogue name") as e:
        oa.simulate(42)
    assert e.value.param == "model"


def test_api_errors_name_parameters_and_the_cli_maps_them(tmp_path):
    from obsanalysis.commands.options import flag_message

    with pytest.raises(InputError, match=r"^jobs must be at least 1") as e:
        oa.run_study("I", tmp_path / "s", jobs=0)
    assert e.value.param == "jobs" and "--" not in str(e.value)
    assert flag_message(e.value).startswith("--jobs must be at least 1")
    with pytest.raises(InputError, match=r"^give settings or config_path, not both"):
        oa.run_sweep("unicycle", out_dir=tmp_path / "w", settings={}, config_path="c.toml")
    assert not (tmp_path / "s").exists() and not (tmp_path / "w").exists()


def test_a_sweep_whose_runs_all_fail_raises(tmp_path, monkeypatch):
    """Every run failing is an exception (with the runs and why), not a result."""
    from obsanalysis.study import pipeline

    def failing(configs, cache_dir, **kw):
        keys = [c.key(oa.__version__) for c in configs]
        return {"records": {}, "keys": keys, "corrupt": [], "computed": 0, "hits": 0,
                "elapsed_s": 0.0, "failed": [{"key": k, "run": c.label, "error": "boom"}
                                             for c, k in zip(configs, keys)]}

    monkeypatch.setattr(pipeline, "execute_cached", failing)
    with pytest.raises(RunsFailed, match=r"all 2 runs of the sweep failed .*: boom") as e:
        oa.run_sweep("unicycle", "static", "O1", [0.2, 0.8], tmp_path / "w", duration=1.0)
    assert len(e.value.failed) == 2 and e.value.path == tmp_path / "w" / "sweep.json"


def test_runs_in_threads_equal_serial_runs(moving_run):
    """Two simulate calls in threads give exactly the runs they give one after another."""
    a_ref = moving_run
    # the same model, target and metric: one built NMPC and filter would serve both
    b_ref = oa.simulate("unicycle", target="moving", metric="O2", alpha=0.6, seed=2,
                        duration=2.0)
    out: dict = {}

    def go(name, **kw):
        out[name] = oa.simulate("unicycle", duration=2.0, **kw)

    ts = [threading.Thread(target=go, args=("a",), kwargs=dict(
              target="moving", metric="O2", alpha=0.3, seed=4)),
          threading.Thread(target=go, args=("b",), kwargs=dict(
              target="moving", metric="O2", alpha=0.6, seed=2))]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    _same_run(out["a"], a_ref)
    _same_run(out["b"], b_ref)


def test_library_code_never_changes_the_working_directory(tmp_path, monkeypatch):
    """A compile writes its C through a prefix: os.chdir is never called."""
    import shutil

    import casadi as ca

    from obsanalysis.nmpc.cache import compiled_functions

    if shutil.which(os.environ.get("CC", "gcc")) is None and shutil.which("cc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path / "cache"))

    def refuse(*a):
        raise AssertionError("os.chdir called")

    monkeypatch.setattr(os, "chdir", refuse)
    x = ca.SX.sym("x", 2)
    fn = ca.Function("userapi_probe", [x], [ca.sin(x) * 3])
    got = compiled_functions([fn])
    assert got is not None
    np.testing.assert_allclose(np.asarray(got["userapi_probe"]([0.5, 1.0])).ravel(),
                               3 * np.sin([0.5, 1.0]))
    assert list((tmp_path / "cache" / "nmpc").glob("userapi_probe_*.so"))


def test_save_is_where_the_caller_meant(moving_run, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    d = moving_run.save("run")
    assert d == tmp_path / "run" and d.is_absolute() and (d / "summary.json").is_file()


def _script(tmp_path: Path, body: str) -> subprocess.CompletedProcess:
    f = tmp_path / "user_script.py"
    f.write_text(textwrap.dedent(body).lstrip("\n"))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, str(f)], capture_output=True, text=True,
                          cwd=tmp_path, env=env, timeout=300)


def test_a_script_without_a_main_guard_is_told_so(tmp_path):
    """Worker processes from an unguarded top-level call: refused in one line before any
    process starts (no run, no sweep directory), not a sweep of failed runs."""
    p = _script(tmp_path, """
        import obsanalysis as oa
        print("imported")
        w = oa.run_sweep("unicycle", "static", "O1", [0.2, 0.8], "sweep", jobs=2,
                         duration=1.0)
        print(w.points)
    """)
    assert p.returncode != 0
    assert p.stdout.count("imported") == 1
    last = p.stderr.strip().splitlines()[-1]
    assert "InputError: jobs: 2 worker processes cannot start from" in last
    assert "user_script.py line 3" in last and "if __name__ ==" in last
    assert not (tmp_path / "sweep").exists()


def test_a_script_read_from_stdin_is_told_so(tmp_path):
    """``python - < script``: spawned workers have no file to import the script from (each
    would die before its first run); refused in one line before any process starts."""
    src = textwrap.dedent("""
        import obsanalysis as oa
        if __name__ == "__main__":
            oa.run_sweep("unicycle", "static", "O1", [0.2, 0.8], "sweep", jobs=2, duration=1.0)
    """).lstrip("\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-"], input=src, capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=300)
    assert p.returncode != 0
    last = p.stderr.strip().splitlines()[-1]
    assert "InputError: jobs: 2 worker processes cannot start from a script read from " \
        "<stdin>" in last and "pass jobs=1" in last
    assert not (tmp_path / "sweep").exists()


def test_the_guard_is_read_from_the_script():
    from obsanalysis.study.executor import is_guarded, unguarded_call

    src = ("import x\nif __name__ == '__main__':\n    run()\nrun()\n"
           "if '__main__' == __name__:\n    go(\n      1)\nelse:\n    go()\n"
           "if __name__ != '__main__':\n    go()\n")
    assert [is_guarded(src, n) for n in range(1, 12)] == [
        False, False, True, False, False, True, True, False, False, False, False]
    # called from a test module (not the script being run): nothing to refuse
    assert unguarded_call() is None


def test_settings_given_to_a_study_or_sweep_are_the_settings_run(tmp_path):
    """run_study/run_sweep(settings=...) hand the pipeline a TOML file of exactly them
    (removed afterwards)."""
    from obsanalysis import api
    from obsanalysis.settings import load_config_file, make_settings

    s = oa.run_settings(EXAMPLES / "vessel.toml", target="moving", metric="O4", alpha=0.3,
                        seed=3, settings={"nmpc": {"horizon": 2.0},
                                          "scenario": {"initial_std": {"x_r": 0.2}}})
    with api._settings_file({"settings": s, "jobs": 1}) as opts:
        path = Path(opts["config_path"])
        assert opts["jobs"] == 1 and "settings" not in opts
        again = make_settings(load_config_file(path))
    assert not path.exists()
    assert again.to_dict() == s.to_dict()


def test_a_model_read_with_options_runs_with_them():
    from obsanalysis import api

    m = oa.load_model(EXAMPLES / "auv_dvl.toml", range_output="half_squared")
    assert oa.model_argument(m) == str((EXAMPLES / "auv_dvl.toml").resolve())
    c = oa.run_settings(m)
    assert c.scenario.model_options == {"range_output": "half_squared"}
    assert api._with_model_options(m, {"jobs": 1}) == {
        "jobs": 1, "settings": {"scenario": {"model_options": {"range_output": "half_squared"}}}}
    with pytest.raises(InputError, match="not with config_path") as e:
        api._with_model_options(m, {"config_path": "c.toml"})
    assert e.value.params == ("model", "config_path")
    plain = oa.load_model(EXAMPLES / "auv_dvl.toml")
    assert oa.run_settings(plain).scenario.model_options == {}
