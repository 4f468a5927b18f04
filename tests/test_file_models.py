"""A user's own model file through the closed loop: the shipped examples run
with every metric, static and moving target, and files that lack a closed-loop key are
refused with a line naming it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import obsanalysis as oa
from obsanalysis.cli import main
from obsanalysis.errors import InputError
from obsanalysis.settings import make_settings

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
FILES = ["auv_dvl.toml", "beacon_bearing_auv.toml", "diff_drive_compass.toml",
         "survey_auv_two_transponders.toml", "vehicle_3d_depth.toml", "vessel.toml"]


# The fast tier drives every example with the interpreted IPOPT path: the compiled
# default (SQP, or FATROP for O3) builds a C library per model and metric, 10-100 s each on
# an empty cache. The slow tier runs the same checks with the default solver.
IPOPT = {"nmpc": {"solver": "ipopt"}}

# Model files default to the scale-free cost (metric_form = "information", normalise =
# "each_plan"): alpha 0.5 then weighs the two terms' reachable variations equally, and a
# vehicle may trade its approach for information (the vessel circles at alpha 0.5 and
# 1e-2 alike). The checks that it approaches run at a tracking-heavy alpha.
TRACKING_ALPHA = 0.9


def _check_closed_loop(path, metric, target, settings=None, duration=12.0):
    r = oa.simulate(path, target=target, metric=metric, alpha=TRACKING_ALPHA,
                    duration=duration, settings=settings)
    s, z = r.summary, r.trajectory
    assert s["solver"]["failures"] == 0
    assert not s["ekf"]["diverged"] and not s["ekf"]["filter_failed"]
    # the filter is consistent: its NEES stays below the 99.9 % bound
    assert not s["ekf"]["inconsistent"] and s["ekf"]["fraction_above_bound"] < 0.05
    # the estimate stays near the truth (initial error about 0.3 m)
    assert s["estimation_error"]["mean"] < 0.5
    # inputs respect their limits
    assert np.all(z["u"] >= z["u_lo"] - 1e-9) and np.all(z["u"] <= z["u_hi"] + 1e-9)
    # it approaches the target
    assert z["track_error"][-1] < z["track_error"][0]
    return s


METRICS, TARGETS = ["O1", "O2", "O3", "O4"], ["static", "moving"]


def _half_matrix():
    """Every (file, metric, target) of the examples; the fast tier's half is a checkerboard
    (every file with every metric, and with both targets; every metric with both), the
    other half runs in the slow tier (as does the whole matrix with the default solver)."""
    for t, target in enumerate(TARGETS):
        for m, metric in enumerate(METRICS):
            for f, name in enumerate(FILES):
                yield pytest.param(name, metric, target, id=f"{target}-{metric}-{name}",
                                   marks=[pytest.mark.slow] if (f + m + t) % 2 else [])


@pytest.mark.parametrize("name, metric, target", list(_half_matrix()))
def test_example_runs_closed_loop(name, metric, target):
    # 6 s (30 steps) of the 48 loops: the same checks as the slow tier's 12 s, in half the time
    s = _check_closed_loop(str(EXAMPLES / name), metric, target, IPOPT, duration=6.0)
    assert s["solver"]["name"] == "ipopt"


@pytest.mark.slow
@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("metric", ["O1", "O2", "O3", "O4"])
@pytest.mark.parametrize("target", ["static", "moving"])
def test_example_runs_closed_loop_with_the_default_solver(name, metric, target):
    _check_closed_loop(str(EXAMPLES / name), metric, target)


@pytest.mark.parametrize("name", FILES)
def test_example_approaches_the_target(name):
    # the slowest example halves its distance after 20 s (the survey AUV after 9 s)
    r = oa.simulate(str(EXAMPLES / name), target="static", metric="O2",
                    alpha=TRACKING_ALPHA, duration=25.0, settings=IPOPT)
    e = r.trajectory["track_error"]
    assert e.min() < 0.5 * e[0]


def test_file_model_defaults_come_from_the_file():
    c = make_settings(**{"model": str(EXAMPLES / "vehicle_3d_depth.toml")})
    assert c.scenario.x0 == (6.0, -3.0, 4.0, 2.5)
    assert c.scenario.range_std == 0.1 and c.scenario.state_std == {"z": 0.02, "psi": 0.01}
    assert c.scenario.est_init_std == 0.3 and c.simulation.duration == 60.0


def test_editing_the_file_changes_the_cache_key(tmp_path):
    f = tmp_path / "m.toml"
    text = (EXAMPLES / "diff_drive_compass.toml").read_text()
    f.write_text(text)
    k1 = make_settings(**{"model": str(f)}).key("x")
    f.write_text(text.replace("track = 0.3", "track = 0.35"))
    k2 = make_settings(**{"model": str(f)}).key("x")
    assert k1 != k2


MISSING = [
    ("position", 'position = ["x_r", "y_r"]\n', "simulate needs position"),
    ("range_output", 'range_output = "range"\n', "simulate needs range_output"),
    ("target_velocity", 'target_velocity = ["v_xta", "v_yta"]\n',
     "simulate needs target_velocity"),
    ("noise", "compass = 0.02\n", "simulate needs [noise] compass"),
    ("initial_state", "theta = 0.5\n", "simulate needs [initial_state] theta"),
    ("input_rate_limits", "w_r = [-3.0, 3.0]\n", "simulate needs [input_rate_limits] w_r"),
]


@pytest.mark.parametrize("key,line,match", MISSING, ids=[m[0] for m in MISSING])
def test_missing_closed_loop_key_is_named(tmp_path, capsys, key, line, match):
    text = (EXAMPLES / "diff_drive_compass.toml").read_text()
    assert line in text
    f = tmp_path / "m.toml"
    f.write_text(text.replace(line, "", 1))
    out = tmp_path / "o"
    rc = main(["simulate", "--model", str(f), "--target", "static", "--metric", "O1",
               "--alpha", "0.5", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and match in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_derive_needs_none_of_the_closed_loop_keys(tmp_path):
    """One file without every key that only simulate needs still derives."""
    text = (EXAMPLES / "diff_drive_compass.toml").read_text()
    for key, line, _ in MISSING:
        if key not in ("position", "range_output"):
            text = text.replace(line, "", 1)
    f = tmp_path / "m.toml"
    f.write_text(text)
    assert main(["derive", str(f), "--format", "json", "--out", str(tmp_path / "d.json")]) == 0


def _auv_without_dvl_y(tmp_path):
    text = (EXAMPLES / "auv_dvl.toml").read_text()
    f = tmp_path / "m.toml"
    f.write_text(text.replace('dvl_y = "v_y"\n', "").replace("dvl_y = 0.01\n", "")
                 .replace("y_r = 0.3\n", "y_r = 0.3\nv_y = 0.02\n"))
    return f


def test_unmeasured_state_needs_the_full_filter(tmp_path, capsys):
    f = _auv_without_dvl_y(tmp_path)
    cfg = tmp_path / "c.toml"
    cfg.write_text('[ekf]\nfilter = "position"\n')
    rc = main(["simulate", "--model", str(f), "--target", "static", "--metric", "O2",
               "--alpha", "0.5", "--config", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "no output measures v_y (use filter = 'full')" in err
    assert err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_full_filter_estimates_an_unmeasured_state(tmp_path):
    """v_y is not measured: the full filter estimates it from the range and the dynamics."""
    r = oa.simulate(str(_auv_without_dvl_y(tmp_path)), target="static", metric="O3",
                    alpha=TRACKING_ALPHA, duration=30.0, settings=IPOPT)
    e = r.summary["ekf"]
    assert e["filter"] == "full" and e["states"] == ["x_r", "y_r", "v_x", "v_y"]
    assert e["fused"] == ["range", "v_x"]  # v_x by its DVL output
    assert not e["diverged"] and not e["filter_failed"]
    assert r.summary["estimation_error"]["mean"] < 0.5
    assert r.trajectory["track_error"][-1] < r.trajectory["track_error"][0]


@pytest.mark.parametrize("good,bad,match", [
    ("range = 0.1\n", "range = -0.1\n", "noise.range"),
    ("x_r = -6.0\n", "x_r = nan\n", "initial_state.x_r"),
    ("x_r = 0.3\n", "x_r = inf\n", "initial_std.x_r"),
    ('target_velocity = ["v_xta", "v_yta"]', 'target_velocity = ["v_xta", "nope"]',
     "target_velocity"),
])
def test_bad_closed_loop_values(tmp_path, good, bad, match):
    text = (EXAMPLES / "auv_dvl.toml").read_text()
    assert good in text
    f = tmp_path / "m.toml"
    f.write_text(text.replace(good, bad, 1))
    with pytest.raises(InputError, match=match):
        oa.load_model(str(f))


def test_full_filter_fuses_a_direct_measurement_of_a_position_state(tmp_path):
    """Every declared output is fused: also one that measures a position state itself (a
    position fix of x_r), which the position filter would not use."""
    text = (EXAMPLES / "auv_dvl.toml").read_text()
    f = tmp_path / "m.toml"
    f.write_text(text.replace('dvl_y = "v_y"\n', 'dvl_y = "v_y"\nfix_x = "x_r"\n')
                 .replace("dvl_y = 0.01\n", "dvl_y = 0.01\nfix_x = 0.05\n"))
    # interpreted IPOPT: the filter's layout is the check, the edited model's SQP library
    # would be compiled for this test alone
    r = oa.simulate(str(f), target="static", metric="O2", alpha=0.5, duration=6.0,
                    settings=IPOPT)
    assert r.summary["ekf"]["fused"] == ["range", "v_x", "v_y", "fix_x"]
    assert not r.summary["ekf"]["diverged"]


# -- the survey AUV: two transponders, a relative bearing, a depth band, a keep-out -----

SURVEY = str(EXAMPLES / "survey_auv_two_transponders.toml")


def test_survey_auv_keeps_its_depth_band_and_keep_out_distance():
    """Every sensor is fused and counted by the planner (information form); heading and
    speed are estimated; the depth band and the speed limit hold on the true states to a
    centimetre, the keep-out distance to 15 cm (soft limits; the vehicle coasts, and the
    1 s horizon sees little of its stopping distance)."""
    r = oa.simulate(SURVEY, target="static", metric="O2", alpha=0.5, duration=30.0,
                    settings=IPOPT)
    s, z = r.summary, r.trajectory
    e = s["ekf"]
    assert e["states"] == ["x_r", "y_r", "z", "psi", "v"]
    assert e["fused"] == ["range", "z", "range_tow", "bearing"]  # direct ones first
    assert set(e["angles"]) == {"bearing"}
    assert s["cost"]["metric_form"] == "information" and s["cost"]["normalise"] == "each_plan"
    assert set(s["constraints"]["violations"]) == {"z", "v", "min_range"}
    v = s["constraints"]["violations"]
    assert v["z"] < 0.01 and v["v"] < 0.01 and v["min_range"] < 0.15
    x = z["x_true"]
    assert x[:, 2].min() > 1.0 - 0.01 and x[:, 4].min() > -0.01 and x[:, 4].max() < 0.61
    assert np.linalg.norm(x[:, :2], axis=1).min() > 2.0 - 0.15
    assert not e["diverged"] and s["estimation_error"]["mean"] < 0.5


# -- a range output declared half-squared (range_form) ----------------------------------

def _half_squared(tmp_path, name="vehicle_3d_depth.toml"):
    text = (EXAMPLES / name).read_text()
    line = 'range_output = "range"\n'
    assert line in text
    f = tmp_path / "hs.toml"
    f.write_text(text.replace(line, line + 'range_form = "half_squared"\n', 1))
    return f


def test_range_form_half_squared_is_the_papers_range(tmp_path):
    import sympy as sp

    m = oa.load_model(str(_half_squared(tmp_path)))
    x, y, zz = m.states[:3]
    assert sp.simplify(m.h[0] - (x**2 + y**2 + zz**2) / 2) == 0
    assert m.closed_loop["range_form"] == "half_squared"
    # the load option overrides the file, both ways, with the catalogue's names
    as_written = oa.load_model(str(_half_squared(tmp_path)), range_output="range")
    assert sp.simplify(as_written.h[0] - sp.sqrt(x**2 + y**2 + zz**2)) == 0
    hs = oa.load_model(str(EXAMPLES / "vehicle_3d_depth.toml"), range_output="half_squared")
    assert sp.simplify(hs.h[0] - m.h[0]) == 0


def test_derive_range_output_applies_to_a_model_file(tmp_path, capsys):
    assert main(["derive", str(EXAMPLES / "vehicle_3d_depth.toml"), "--order", "1",
                 "--range-output", "half_squared"]) == 0
    out = capsys.readouterr().out
    assert "range: x_r**2/2 + y_r**2/2 + z**2/2" in out


def test_a_half_squared_file_plans_as_the_paper_and_measures_the_range(tmp_path):
    """The planner sees r^2/2 with the paper's defaults (paper form, raw cost), so the
    paper's alphas apply; the sensor and the filter still measure the slant range."""
    r = oa.simulate(str(_half_squared(tmp_path)), target="static", metric="O2", alpha=0.5,
                    duration=6.0, settings=IPOPT)
    s, z = r.summary, r.trajectory
    assert s["cost"]["metric_form"] == "paper" and s["cost"]["normalise"] == "none"
    assert s["cost"]["scales"] is None
    rng = np.linalg.norm(z["x_true"][:, :3], axis=1)  # about 7.8 m; r^2/2 about 30
    assert abs(np.median(z["y"][:, 0]) - np.median(rng)) < 0.5
    assert not s["ekf"]["diverged"] and s["estimation_error"]["mean"] < 0.5


@pytest.mark.parametrize("line,match", [
    ('range_form = "squared"\n', "range_form: expected one of 'as_written', 'half_squared'"),
    ("range_form = 2\n", "range_form"),
])
def test_bad_range_form_is_refused(tmp_path, line, match):
    text = (EXAMPLES / "vehicle_3d_depth.toml").read_text()
    f = tmp_path / "m.toml"
    f.write_text(line + text)
    with pytest.raises(InputError, match=match):
        oa.load_model(str(f))


def test_range_form_needs_a_range_output(tmp_path):
    text = (EXAMPLES / "vehicle_3d_depth.toml").read_text()
    f = tmp_path / "m.toml"
    f.write_text('range_form = "half_squared"\n' + text.replace('range_output = "range"\n', ""))
    with pytest.raises(InputError, match="range_form: needs a range_output"):
        oa.load_model(str(f))


def test_a_model_file_takes_no_other_model_option():
    with pytest.raises(InputError, match=r"model_options \(foo\) apply to catalogue models "
                                         r"only.*it takes range_output"):
        oa.load_model(str(EXAMPLES / "vehicle_3d_depth.toml"), foo=1)
    with pytest.raises(InputError, match="range_output option: expected 'half_squared' or "
                                         "'range', not 'cubed'"):
        oa.load_model(str(EXAMPLES / "vehicle_3d_depth.toml"), range_output="cubed")
