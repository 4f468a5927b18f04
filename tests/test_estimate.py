"""What a run estimates and keeps: angle outputs wrapped to (-pi, pi] (marked or atan2),
the filter's own noise model ([filter_noise], [filter_initial_std]), the full estimate
with its covariance, measurements, predictions and innovations in trajectory.npz, and
readers of older run files saying what they lack."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import obsanalysis as oa
from obsanalysis import SCHEMA_VERSION, results
from obsanalysis.cli import main
from obsanalysis.errors import ConfigError, InputError
from obsanalysis.models.plants import plant
from obsanalysis.runtime import closed_loop as cl
from obsanalysis.runtime.ekf import EKF, ekf_functions, wrap
from obsanalysis.runtime.sensors import angle_outputs, wrap_angle
from obsanalysis.settings import make_settings

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
BEACON = str(EXAMPLES / "beacon_bearing_auv.toml")
VESSEL = str(EXAMPLES / "vessel.toml")
IPOPT = {"nmpc": {"solver": "ipopt"}}


# -- wrapping ---------------------------------------------------------------------------

def test_wrap_angle_is_minus_pi_open_pi_closed():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 2 * np.pi, 7.0, -7.0, 1e3])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-10)
    assert w[1] == np.pi and w[2] == np.pi and w[0] == 0.0


def test_compiled_wrap_agrees_with_the_numeric_one():
    d = ca.SX.sym("d")
    f = ca.Function("w", [d], [wrap(d)])
    a = np.concatenate([np.linspace(-20, 20, 401), [np.pi, -np.pi, 3 * np.pi, -3 * np.pi]])
    got = np.array([float(f(v)) for v in a])
    assert np.all(got > -np.pi) and np.all(got <= np.pi)
    # the same angle (at the cut itself, within rounding, either end of it)
    assert np.all(np.abs(wrap_angle(got - wrap_angle(a))) < 1e-12)
    assert float(f(np.pi)) == np.pi and float(f(-np.pi)) == np.pi


def _compass_filter(angles):
    """A heading held still, measured by a compass: z = psi, F = identity, h = psi."""
    x, u, p = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    F = ca.Function("F", [x, u, p], [x])
    h = ca.Function("h", [x, p], [x])
    return ekf_functions(F, h, est=(0,), position=(0,), angles=angles)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_compass_across_pi_needs_the_wrapped_innovation(seed):
    """A heading at pi read by a compass in (-pi, pi]: the noise throws half the readings
    to -pi. With the innovation wrapped the filter stays on the heading; without, it
    is dragged around the circle."""
    rng = np.random.default_rng(seed)
    psi, std = np.pi - 0.005, 0.05
    readings = wrap_angle(psi + rng.normal(0, std, 200))
    assert np.any(readings < 0) and np.any(readings > 0)  # both sides of the cut
    errs = {}
    for angles in ((0,), ()):
        f = EKF(_compass_filter(angles), [psi + 0.05], [[0.1**2]], [[1e-6]], [[std**2]])
        e = []
        for y in readings:
            nu, _ = f.update([], [y], [0.0])
            if angles:
                assert abs(nu[0]) < 0.5  # a wrapped innovation is a small angle
            e.append(float(wrap_angle(f.z[0] - psi)))
            f.predict([], [0.0], [0.0])
        errs[angles] = np.abs(e)
    assert errs[(0,)][-50:].max() < 0.05
    assert errs[()][-50:].mean() > 10 * errs[(0,)][-50:].mean()


def test_ekf_functions_refuse_an_angle_row_out_of_range():
    x, u, p = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    F = ca.Function("F", [x, u, p], [x])
    h = ca.Function("h", [x, p], [x])
    with pytest.raises(ValueError, match="angle row 1"):
        ekf_functions(F, h, est=(0,), position=(0,), angles=(1,))


# -- which outputs are angles ------------------------------------------------------------

def test_atan2_outputs_are_angles_without_being_marked():
    m = oa.load_model(BEACON)
    assert m.angles == ("bearing", "compass")  # compass marked, bearing an atan2
    assert [m.output_names[j] for j in angle_outputs(m)] == ["bearing", "compass"]
    assert angle_outputs(oa.load_model(VESSEL)) == ()  # its compass is not marked
    assert angle_outputs(oa.load_model("unicycle")) == ()


_BEARING_ONLY = """
name = "b"
states = ["x_r", "y_r"]
inputs = ["a"]
position = ["x_r", "y_r"]
range_output = "range"
[dynamics]
x_r = "a"
y_r = "0"
[outputs]
range = "sqrt(x_r**2 + y_r**2)"
bearing = "atan2(y_r, x_r)"
sum = "x_r + y_r"
"""


@pytest.mark.parametrize("line,match", [
    ('angles = ["nope"]', r"angles\[0\]: 'nope' is not an output"),
    ('angles = ["range"]', "the range output 'range' cannot be an angle"),
    ("angles = [1]", r"angles\[0\]: expected an output name, got integer"),
    ('angles = "sum"', "angles: expected an array"),
    ('angles = ["sum", "sum"]', "angles: an output is named twice"),
])
def test_bad_angles_are_refused_in_one_line(tmp_path, line, match):
    f = tmp_path / "m.toml"
    f.write_text(line + "\n" + _BEARING_ONLY)
    with pytest.raises(InputError, match=match) as e:
        oa.load_model(str(f))
    assert "\n" not in str(e.value)


def test_marked_and_atan2_outputs_in_output_order(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text('angles = ["sum"]\n' + _BEARING_ONLY)
    assert oa.load_model(str(f)).angles == ("bearing", "sum")


# -- a range + bearing tracker on the branch cut -----------------------------------------

def _beacon(seed, monkeypatch=None, wrap_innovations=True, duration=20.0):
    if not wrap_innovations:
        monkeypatch.setattr(cl, "_WRAP_INNOVATIONS", False)
        monkeypatch.setattr(cl, "_BUILT", {})  # not the wrapped filter built before
    return oa.simulate(BEACON, target="static", metric="O1", alpha=0.5, seed=seed,
                       duration=duration, settings=IPOPT)


def _bearing_crossings(r) -> int:
    b = r.trajectory["y"][:, r.summary["ekf"]["fused"].index("bearing")]
    return int(np.sum(np.abs(np.diff(b)) > np.pi))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_range_bearing_tracker_on_the_branch_cut_stays_converged(seed):
    r = _beacon(seed)
    s = r.summary
    assert s["ekf"]["angles"] == ["psi", "bearing"]  # the compass row, the bearing row
    assert _bearing_crossings(r) >= 5  # the bearing does cross +-pi, many times
    assert not s["ekf"]["diverged"] and not s["ekf"]["filter_failed"]
    assert s["estimation_error"]["mean"] < 0.1 and s["estimation_error"]["final"] < 0.1
    assert s["estimation_error_by_state"]["psi"]["max"] < 0.1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_without_wrapping_the_same_tracker_diverges(seed, monkeypatch):
    r = _beacon(seed, monkeypatch, wrap_innovations=False)
    assert _bearing_crossings(r) >= 5
    assert r.summary["ekf"]["diverged"]
    assert r.summary["estimation_error"]["mean"] > 2.0


# -- what a run keeps --------------------------------------------------------------------

def test_a_full_filter_run_keeps_its_whole_estimate():
    r = _beacon(0, duration=6.0)
    s, z = r.summary, r.trajectory
    K, n = 30, 4
    fused = s["ekf"]["fused"]
    assert fused == ["range", "z", "psi", "range_stern", "bearing"]
    assert s["ekf"]["states"] == ["x_r", "y_r", "z", "psi"]
    shapes = {"x_est": (K + 1, n), "P": (K + 1, n, n), "pos_est": (K + 1, 2),
              "P_pos": (K + 1, 2, 2), "y": (K + 1, 5), "y_pred": (K + 1, 5),
              "innovations": (K + 1, 5), "nees_full": (K + 1,), "innovation": (K + 1,)}
    for k, shape in shapes.items():
        assert z[k].shape == shape, k
        assert np.all(np.isfinite(z[k])), k
    np.testing.assert_array_equal(z["x_est"][:, :2], z["pos_est"])
    np.testing.assert_array_equal(z["P"][:, :2, :2], z["P_pos"])
    P = z["P"]
    np.testing.assert_allclose(P, np.swapaxes(P, 1, 2), atol=1e-15)
    assert np.all(np.linalg.eigvalsh(P) > 0)  # every state estimated: definite
    # the angle rows read in (-pi, pi] and their innovations are small angles
    ang = [fused.index("psi"), fused.index("bearing")]
    assert np.all(np.abs(z["y"][:, ang]) <= np.pi)
    assert np.all(np.abs(z["innovations"][:, ang]) < 0.5)
    # the innovation is the wrapped difference of the measurement and its prediction
    np.testing.assert_allclose(z["innovations"], _wrapped_rows(z["y"] - z["y_pred"], ang),
                               atol=1e-9)
    # the summary's per-state errors are the arrays' (psi's wrapped)
    e = np.abs(z["x_true"][:, 1] - z["x_est"][:, 1])
    assert s["estimation_error_by_state"]["y_r"]["mean"] == pytest.approx(e.mean())
    assert set(s["estimation_error_by_state"]) == set(s["ekf"]["states"])
    assert s["ekf"]["nees_full_dof"] == 4 and s["ekf"]["nees_full_mean"] > 0


def _wrapped_rows(d, rows):
    d = d.copy()
    d[:, rows] = wrap_angle(d[:, rows])
    return d


# -- the filter's own noise model --------------------------------------------------------

def _sensors(model, **tables):
    # the interpreted IPOPT NLP: the filter's tables do not depend on the planner's solver,
    # and the compiled default would build a C library per model and table (20-70 s each
    # on an empty cache) for a test that reads the filter only
    run = cl.resolve(make_settings({**IPOPT, **({"ekf": tables} if tables else {})},
                                   model=model))
    return cl.build(run).sensors


def test_by_default_the_filter_assumes_the_simulated_noise():
    s = _sensors(VESSEL)
    assert s.noise_model["as_simulated"]
    np.testing.assert_array_equal(np.sqrt(np.diag(s.R)), [0.1, 0.02])  # the file's [noise]
    np.testing.assert_array_equal(np.sqrt(np.diag(s.P0)), [0.3, 0.3, 0.02, 0.05])
    np.testing.assert_array_equal(np.sqrt(np.diag(s.Q)), [0.02, 0.02, 0.0, 0.0])
    # and the settings, hence the cache key, are those of before the option existed
    c = make_settings(model=VESSEL)
    assert c.ekf.filter_noise == {} and c.ekf.filter_initial_std == {}
    assert c.key("x") == _key_without_the_new_fields(c, "x")


def _key_without_the_new_fields(c, version):
    """The key as computed before filter_noise, filter_initial_std and [estimator]
    existed."""
    cfg = c.to_dict()
    for name in ("filter_noise", "filter_initial_std"):
        del cfg["ekf"][name]
    del cfg["estimator"]
    text = json.dumps({"config": cfg, "version": version,
                       "model_source": plant(c.scenario.model).source}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def test_filter_noise_in_a_config_changes_r_q_and_p0_only():
    base = _sensors(VESSEL)
    s = _sensors(VESSEL, filter_noise={"compass": 0.05, "range": 0.2, "v": 0.01},
                 filter_initial_std={"v": 0.4, "x_r": 1.0})
    assert not s.noise_model["as_simulated"]
    np.testing.assert_array_equal(np.sqrt(np.diag(s.R)), [0.2, 0.05])
    np.testing.assert_array_equal(np.sqrt(np.diag(s.Q)), [0.02, 0.02, 0.0, 0.01])
    np.testing.assert_array_equal(np.sqrt(np.diag(s.P0)), [1.0, 0.3, 0.02, 0.4])
    # the world is the same: the same noise of the measurements and the initial estimate
    np.testing.assert_array_equal(base.extra_std, s.extra_std)
    np.testing.assert_array_equal(base.init_std, s.init_std)
    assert s.noise_model["measurement_std"] == {"range": 0.2, "psi": 0.05}
    k0 = make_settings(model=VESSEL).key("x")
    k1 = make_settings({"ekf": {"filter_noise": {"range": 0.2}}}, model=VESSEL).key("x")
    assert k0 != k1


def test_filter_noise_leaves_the_simulated_measurements_alone():
    """Same seed, another filter noise model: the same measurements, another estimate."""
    a = oa.simulate(VESSEL, metric="O1", duration=2.0, settings=IPOPT)
    b = oa.simulate(VESSEL, metric="O1", duration=2.0,
                    settings={**IPOPT, "ekf": {"filter_noise": {"range": 0.3}}})
    np.testing.assert_array_equal(a.trajectory["y"][0], b.trajectory["y"][0])
    assert not np.array_equal(a.trajectory["x_est"][0], b.trajectory["x_est"][0])
    assert b.summary["ekf"]["noise_model"]["measurement_std"]["range"] == 0.3


def test_model_file_filter_tables(tmp_path):
    s = _sensors(BEACON)
    m = s.noise_model
    assert m["measurement_std"] == {"range": 0.1, "z": 0.02, "psi": 0.02,
                                    "range_stern": 0.15, "bearing": 0.03}
    assert m["process_std"]["psi"] == 0.005 and m["initial_std"]["x_r"] == 0.5
    c = make_settings(model=BEACON)
    assert c.ekf.filter_noise == {"range_stern": 0.15, "bearing": 0.03, "psi": 0.005}
    assert c.scenario.est_init_std == 0.3  # the world's initial error is [initial_std]
    # a config replaces the file's table, as it does [noise]'s state_std
    s2 = _sensors(BEACON, filter_noise={"bearing": 0.05})
    assert s2.noise_model["measurement_std"]["range_stern"] == 0.1
    assert s2.noise_model["measurement_std"]["bearing"] == 0.05


@pytest.mark.parametrize("good,bad,match", [
    ("bearing = 0.03\n", "bearing = 0.0\n", "filter_noise.bearing: the std of output"),
    ("bearing = 0.03\n", "nope = 0.03\n", "filter_noise.nope: 'nope' is not one of"),
    ("bearing = 0.03\n", "bearing = -1.0\n", "filter_noise.bearing: expected a finite"),
    ("x_r = 0.5\ny_r = 0.5\n", "x_r = 0.5\nq = 0.5\n", "filter_initial_std.q"),
])
def test_bad_filter_tables_in_a_model_file(tmp_path, good, bad, match):
    text = Path(BEACON).read_text()
    i = text.index("[filter_noise]") if "filter_noise" in match else text.index(
        "[filter_initial_std]")
    assert good in text[i:]
    f = tmp_path / "m.toml"
    f.write_text(text[:i] + text[i:].replace(good, bad, 1))
    with pytest.raises(InputError, match=match):
        oa.load_model(str(f))


@pytest.mark.parametrize("table,match", [
    ('[ekf.filter_noise]\nnope = 0.1\n', "filter_noise.nope: 'nope' is neither an output"),
    ('[ekf.filter_noise]\nrange = 0.0\n', "filter_noise.range: the std of a measurement"),
    ('[ekf.filter_noise]\nrange = -1.0\n', "filter_noise.range must be a non-negative"),
    ('[ekf.filter_initial_std]\nq = 0.1\n', "filter_initial_std names unknown state"),
    ('[filter_noise]\nrange = 0.1\n', "write it under \\[ekf\\]"),
])
def test_bad_filter_tables_in_a_config_exit_2(tmp_path, capsys, table, match):
    cfg = tmp_path / "c.toml"
    cfg.write_text(table)
    rc = main(["simulate", "--model", "unicycle", "--target", "static", "--metric", "O1",
               "--alpha", "0.5", "--duration", "1", "--config", str(cfg),
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert re.search(match, err), err
    assert not (tmp_path / "o").exists()


def test_filter_noise_of_the_catalogue_by_output_and_state():
    s = _sensors("unicycle", filter="full", filter_noise={"heading": 0.05, "psi": 0.001})
    assert s.noise_model["measurement_std"] == {"range": 0.1, "psi": 0.05}
    assert s.noise_model["process_std"]["psi"] == 0.001
    with pytest.raises(ConfigError, match="neither an output"):
        cl.resolve(make_settings({"ekf": {"filter_noise": {"bogus": 1.0}}}, model="unicycle"))


# -- older run files ---------------------------------------------------------------------

def test_an_older_run_file_says_what_it_lacks(tmp_path):
    r = oa.simulate("unicycle", metric="O1", duration=0.4)
    r.save(tmp_path / "run")
    p = tmp_path / "run" / "summary.json"
    s = json.loads(p.read_text())
    s["schema_version"] = 1
    s["content_hash"] = results._content_hash(s)
    p.write_text(json.dumps(s))
    with pytest.raises(results.OlderSchema) as e:
        results.read_run(tmp_path / "run")
    msg = str(e.value)
    assert "\n" not in msg and "schema-1" in msg and f"reads schema {SCHEMA_VERSION}" in msg
    assert "x_est" in msg and "y_pred" in msg and "run it again" in msg
    # a newer or nonsense version is simply not this schema
    s["schema_version"] = SCHEMA_VERSION + 1
    s["content_hash"] = results._content_hash(s)
    p.write_text(json.dumps(s))
    with pytest.raises(results.CorruptResult, match=f"not a schema-{SCHEMA_VERSION}") as e:
        results.read_run(tmp_path / "run")
    assert not isinstance(e.value, results.OlderSchema)


def test_an_old_trajectory_without_the_full_estimate_is_named(tmp_path):
    r = oa.simulate("unicycle", metric="O1", duration=0.4)
    arrays = {k: v for k, v in r.trajectory.items() if k not in ("pos_est", "P_pos", "y")}
    with pytest.raises(InputError, match="arrays pos_est, P_pos, y are missing"):
        results.write_run(tmp_path / "run", r.summary, arrays)  # today's writer refuses it
    # an older writer's file, hashes and all
    d = tmp_path / "run"
    d.mkdir()
    data = results._npz_bytes(arrays)
    files = {results.TRAJECTORY: results.sha256(data)}
    summary = results.finite_json({**r.summary, "files": files})
    summary["content_hash"] = results._content_hash(summary)
    (d / results.TRAJECTORY).write_bytes(data)
    (d / results.SUMMARY).write_text(json.dumps(summary))
    with pytest.raises(results.CorruptResult,
                       match="arrays pos_est, P_pos, y are missing") as e:
        results.read_run(tmp_path / "run")
    assert "\n" not in str(e.value)
