"""`obsanalysis simulate`: the files it writes, and every bad input refused cleanly."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

from obsanalysis import SCHEMA_VERSION
from obsanalysis.cli import main
from obsanalysis.settings import flatten

NPZ_KEYS = {"t", "x_true", "x_est", "P", "pos_est", "P_pos", "y", "y_pred", "innovations",
            "u", "target", "tracker", "est_error", "track_error", "O1", "O2", "sigma_min",
            "nees", "u_lo", "u_hi", "solve_ms", "solver_ok"}


def args(out, *extra, metric="O1", alpha="0.5", model="unicycle", target="static",
         duration="4"):
    a = ["simulate", "--model", model, "--target", target, "--metric", metric,
         "--alpha", alpha, "--out", str(out)]
    if duration is not None:
        a += ["--duration", duration]
    return a + list(extra)


def check_run_dir(out, *, metric, alpha, target, seed, duration):
    summary = json.loads((out / "summary.json").read_text())
    assert summary["schema_version"] == SCHEMA_VERSION
    for key in ("package_version", "key", "config", "estimation_error", "tracking_error",
                "solver", "ekf", "wall_time_s"):
        assert key in summary, key
    assert set(summary["estimation_error"]) >= {"max", "mean", "final"}
    assert set(summary["tracking_error"]) >= {"min", "mean", "final"}
    assert set(summary["solver"]) >= {"median_ms", "p95_ms", "failures", "mean_iterations",
                                      "n_solves", "name"}
    assert set(summary["ekf"]) >= {"diverged", "divergence_time", "nees_mean", "nees_max"}
    c = flatten(summary["config"])
    assert (c["model"], c["metric"], c["alpha"], c["target"], c["seed"], c["duration"]) == (
        "unicycle", metric, alpha, target, seed, duration)
    with np.load(out / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    assert NPZ_KEYS <= set(arrays)
    K = int(round(duration / c["dt"]))
    assert arrays["t"].shape == (K + 1,) and arrays["u"].shape == (K, 2)
    assert arrays["x_true"].shape == (K + 1, 3) and arrays["P"].shape == (K + 1, 3, 3)
    assert arrays["pos_est"].shape == (K + 1, 2) and arrays["P_pos"].shape == (K + 1, 2, 2)
    assert summary["estimation_error"]["max"] == pytest.approx(arrays["est_error"].max())
    # nothing left behind by the atomic writes
    assert sorted(p.name for p in out.iterdir()) == ["summary.json", "trajectory.npz"]
    return summary, arrays


def test_simulate_writes_summary_and_trajectory(tmp_path, capsys):
    out = tmp_path / "run" / "nested"
    rc = main(args(out, "--seed", "3", metric="O2", alpha="0.4", target="moving"))
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "unicycle moving O2 alpha=0.4" in cap.out and str(out) in cap.out
    check_run_dir(out, metric="O2", alpha=0.4, target="moving", seed=3, duration=4.0)


def test_simulate_with_config_file(tmp_path, capsys):
    conf = tmp_path / "run.toml"
    conf.write_text("[scenario]\nseed = 7\nrange_std = 0.05\n"
                    "[nmpc]\nhorizon = 0.6\nu_max = [0.25, 0.5]\n")
    out = tmp_path / "out"
    rc = main(args(out, "--config", str(conf), metric="O3", alpha="0.05"))
    assert rc == 0, capsys.readouterr().err
    summary, arrays = check_run_dir(out, metric="O3", alpha=0.05, target="static", seed=7,
                                    duration=4.0)
    cfg = summary["config"]
    assert cfg["nmpc"]["horizon"] == 0.6 and cfg["scenario"]["range_std"] == 0.05
    np.testing.assert_array_equal(arrays["u_hi"], [0.25, 0.5])
    assert np.all(arrays["u"] <= arrays["u_hi"] + 1e-9)


def test_command_line_overrides_the_config_file(tmp_path, capsys):
    conf = tmp_path / "run.toml"
    conf.write_text('[scenario]\nseed = 7\n[simulation]\nduration = 30.0\n'
                    '[nmpc]\nalpha = 0.9\nmetric = "O2"\n')
    out = tmp_path / "out"
    assert main(args(out, "--config", str(conf), "--seed", "1")) == 0, capsys.readouterr().err
    check_run_dir(out, metric="O1", alpha=0.5, target="static", seed=1, duration=4.0)


@pytest.mark.skipif(shutil.which("obsanalysis") is None, reason="console script not installed")
def test_console_script(tmp_path):
    out = tmp_path / "cli"
    r = subprocess.run([shutil.which("obsanalysis"), *args(out, metric="O1", alpha="1",
                                                           duration="3")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    check_run_dir(out, metric="O1", alpha=1.0, target="static", seed=0, duration=3.0)
    bad = subprocess.run([shutil.which("obsanalysis"), *args(tmp_path / "bad", metric="O9")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "Traceback" not in bad.stderr
    assert "O9" in bad.stderr
    assert not (tmp_path / "bad").exists()


# -- bad input: exit code 2, one line, no traceback, nothing written ---------------------------

def refused(capsys, argv, out, match):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1 and err.endswith("\n"), err
    assert lines[0].startswith("error:"), err
    assert match.lower() in err.lower(), err
    assert not out.exists(), "output directory created for a refused run"


@pytest.mark.parametrize("kw, match", [
    ({"metric": "O9"}, "unknown metric"),
    ({"metric": "o1"}, "unknown metric"),
    ({"model": "bicycle"}, "unknown model"),
    ({"target": "orbiting"}, "unknown target"),
    ({"alpha": "1.5"}, "alpha"),
    ({"alpha": "-0.1"}, "alpha"),
    ({"alpha": "nan"}, "alpha"),
    ({"alpha": "high"}, "alpha"),
    ({"duration": "0"}, "duration"),
    ({"duration": "-5"}, "duration"),
    ({"duration": "inf"}, "duration"),
    ({"duration": "0.1"}, "shorter than one step"),
])
def test_bad_options_are_refused(tmp_path, capsys, kw, match):
    out = tmp_path / "out"
    refused(capsys, args(out, **kw), out, match)


@pytest.mark.parametrize("extra, match", [
    (["--seed", "-1"], "seed"),
    (["--seed", "1.5"], "seed"),
    (["--bogus"], "unrecognized arguments"),
])
def test_bad_extra_options_are_refused(tmp_path, capsys, extra, match):
    out = tmp_path / "out"
    refused(capsys, args(out, *extra), out, match)


@pytest.mark.parametrize("text, match", [
    ("[nmpc]\nhorizon = 0.5\n", "not a multiple of the step"),
    ("[simulation]\ndt = 0.3\n[nmpc]\nhorizon = 1.0\n", "not a multiple of the step"),
    ("[simulation]\ndt = 0.0\n", "dt must be a positive"),
    ("[simulation]\ndt = -0.2\n", "dt must be a positive"),
    ("[nmpc]\nhorizon = [\n", "not valid TOML"),
    ("[scenario]\nseed = = 3\n", "not valid TOML"),
    ("foo = 1\n", "unknown configuration key"),
    ("[noise]\nrange = 0.1\n", "unknown configuration key"),
    ("[scenario]\nseed = -4\n", "seed"),
    ('[scenario]\nseed = "x"\n', "seed"),
    ("[nmpc]\nu_max = [0.5, 0.5]\n", "physical limits"),
    ("[nmpc]\nu_min = [-0.1, -0.5]\n", "physical limits"),
    ("[nmpc]\ndu_max = [1.0, 0.1]\n", "exceeds its limit"),
    ("[nmpc]\ndu_max = [0.0, 0.1]\n", "du_max"),
    ("[nmpc]\nu_max = [0.2]\n", "u_max needs 2 entries"),
    ('[nmpc]\nu_max = ["a", 0.2]\n', "u_max must be a list of numbers"),
    ("[scenario]\nx0 = [1.0, 2.0]\n", "x0 needs 3 entries"),
    ("[scenario]\nu0 = [0.5, 0.0]\n", "u0"),
    ("[scenario]\nrange_std = 0.0\n", "range_std"),
    ("[simulation]\nplant_substeps = 0\n", "plant_substeps"),
    ("[nmpc]\nmax_iter = 2.5\n", "max_iter"),
    ('[nmpc]\nsolver = "snopt"\n', "unknown solver"),
    ("[scenario]\nstate_std = { zeta = 0.1 }\n", "unknown state"),
])
def test_bad_config_files_are_refused(tmp_path, capsys, text, match):
    conf = tmp_path / "bad.toml"
    conf.write_text(text)
    out = tmp_path / "out"
    refused(capsys, args(out, "--config", str(conf)), out, match)


def test_missing_config_file_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    refused(capsys, args(out, "--config", str(tmp_path / "nope.toml")), out,
            "config file not found")


def test_unwritable_output_directory_is_refused(tmp_path, capsys):
    # tests run as root, so a read-only directory would still be writable: put the output
    # under a regular file instead
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    out = blocker / "run"
    refused(capsys, args(out), out, "not a directory")
    assert blocker.read_text() == "not a directory"


def test_output_path_that_is_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "summary"
    out.write_text("x")
    rc = main(args(out))
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and err.count("\n") == 1
    assert out.read_text() == "x"
