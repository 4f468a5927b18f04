"""Closed-loop runs of the gliding robotic fish (Sec. IV-B; obsanalysis.models.glider).

Fast by default: a 12 s run (12 control steps at the fish's 1 s step) is simulated once
per module and checked for input bounds, rate bounds, the NPZ contract and determinism;
a 6 s run near the target checks the committed turn. Slow-marked tests run the full
300 s default: one checks that the result is physically sensible (approach, depth band,
small estimation error), the others that the glider keeps circling over the second half
(``docs/fish_circling.md``) for three seeds, both metrics and the paper's smallest and
largest alphas.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import sympy as sp

from obsanalysis.cli import main
from obsanalysis.codegen import model_functions
from obsanalysis.errors import ConfigError, ModelError
from obsanalysis.models.fish import (
    DEFAULT_INPUT_LIMITS,
    DEFAULT_INPUT_RATE_LIMITS,
    fish,
    suggested_initial_state,
)
from obsanalysis.models.glider import (
    CIRCLING_LIMITS,
    FISH_RUN_DEFAULTS,
    SUPERVISOR_DEFAULTS,
    DepthSupervisor,
    circling_criteria,
    validate_initial_state,
)
from obsanalysis.runtime.closed_loop import simulate
from obsanalysis.settings import flatten, make_settings
from obsanalysis.study.tables import paper

SHORT = {"model": "fish", "target": "static", "metric": "O1", "alpha": 0.6,
         "duration": 12.0, "seed": 3}
TOL = 1e-9


@pytest.fixture(scope="module")
def short_run():
    return simulate(make_settings(**SHORT))


# -- closed loop ----------------------------------------------------------------------
def test_inputs_obey_bounds_and_rate_bounds(short_run):
    summary, a = short_run
    u = a["u"]
    c = flatten(summary["config"])
    lo, hi, du = np.array(c["u_min"]), np.array(c["u_max"]), np.array(c["du_max"])
    assert u.shape == (12, 3)
    for k, name in enumerate(("u1", "u2", "u3")):
        assert lo[k] >= DEFAULT_INPUT_LIMITS[name][0] - TOL
        assert hi[k] <= DEFAULT_INPUT_LIMITS[name][1] + TOL
        assert du[k] <= DEFAULT_INPUT_RATE_LIMITS[name][1] + TOL
    assert np.all(u >= lo - TOL) and np.all(u <= hi + TOL)
    steps = np.diff(np.vstack([c["u0"], u]), axis=0)
    assert np.all(np.abs(steps) <= du * c["dt"] + TOL)


def test_supervisor_keeps_the_glide_consistent(short_run):
    _, a = short_run
    u = a["u"]
    # 12 s from 2 m deep: still diving, so heavy and nose down within the glide bands
    (m_lo, m_hi), (r_lo, r_hi) = SUPERVISOR_DEFAULTS["m0_glide"], SUPERVISOR_DEFAULTS["rp1_glide"]
    assert np.all(u[:, 0] >= m_lo - TOL) and np.all(u[:, 0] <= m_hi + TOL)
    assert np.all(u[:, 1] >= r_lo - TOL) and np.all(u[:, 1] <= r_hi + TOL)
    assert np.all(np.abs(u[:, 2]) <= FISH_RUN_DEFAULTS["u_max"][2] + TOL)


def test_short_run_is_sane(short_run):
    summary, a = short_run
    X = a["x_true"]
    assert X.shape == (13, 18) and np.all(np.isfinite(X))
    R = X[:, 9:18].reshape(-1, 3, 3)
    assert np.max(np.abs(R @ R.transpose(0, 2, 1) - np.eye(3))) < 1e-9
    assert summary["estimation_error"]["max"] < 1.0
    assert not summary["ekf"]["diverged"]
    assert summary["solver"]["failures"] == 0
    # the recorded config carries the fish defaults and the supervisor settings
    c = flatten(summary["config"])
    assert c["dt"] == FISH_RUN_DEFAULTS["dt"] and c["horizon"] == FISH_RUN_DEFAULTS["horizon"]
    assert c["supervisor"]["z_max"] == SUPERVISOR_DEFAULTS["z_max"]
    assert set(c["state_std"]) == set(FISH_RUN_DEFAULTS["state_std"])


def test_tail_keeps_its_side_near_the_target():
    """Started 1.8 m from the target in a turn to the negative side (tail -0.3 rad), the
    turn is committed at once and the tail keeps that side; with the commitment off the
    NMPC swings the tail to +30 deg from the first step."""
    x0 = list(FISH_RUN_DEFAULTS["x0"])
    x0[0:2] = (-1.5, -1.0)
    base = {**SHORT, "duration": 6.0, "x0": x0, "u0": [0.05, 0.01, -0.3]}
    s, a = simulate(make_settings(**base))
    assert s["solver"]["failures"] == 0
    assert np.all(a["u"][:, 2] <= TOL) and a["u"][:, 2].min() < -0.1
    _, free = simulate(make_settings(**{**base, "supervisor": {"turn_commit_range": 0.0}}))
    assert free["u"][:, 2].max() > 0.1


def test_same_seed_same_run(short_run):
    _, a = short_run
    _, b = simulate(make_settings(**SHORT))
    for key in ("x_true", "x_est", "u", "P", "est_error"):
        np.testing.assert_array_equal(a[key], b[key])


def test_cli_writes_the_npz_contract(tmp_path):
    out = tmp_path / "run"
    code = main(["simulate", "--model", "fish", "--target", "static", "--metric", "O2",
                 "--alpha", "0.4", "--duration", "4", "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["scenario"]["model"] == "fish"
    a = np.load(out / "trajectory.npz")
    K = 4
    shapes = {"t": (K + 1,), "x_true": (K + 1, 18), "x_est": (K + 1, 18),
              "P": (K + 1, 18, 18), "pos_est": (K + 1, 2), "P_pos": (K + 1, 2, 2),
              "u": (K, 3), "target": (K + 1, 2), "tracker": (K + 1, 2),
              "est_error": (K + 1,), "track_error": (K + 1,), "O1": (K + 1,),
              "O2": (K + 1,), "sigma_min": (K + 1,), "nees": (K + 1,), "u_lo": (3,),
              "u_hi": (3,), "solve_ms": (K,), "solver_ok": (K,)}
    for key, shape in shapes.items():
        assert a[key].shape == shape, key


# -- codegen vs SymPy -----------------------------------------------------------------
def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def test_codegen_fish_dynamics_match_sympy():
    model = fish()
    num = model.numeric()
    f_sym = sp.lambdify((num.states, num.inputs), num.f, "numpy", cse=True)
    f_cas = model_functions(model).f
    p = model_functions(model).p_default
    rng = np.random.default_rng(7)
    for _ in range(20):
        x = np.concatenate([rng.normal(0, 5, 3), rng.normal(0, 0.2, 3) + [0.2, 0, 0],
                            rng.normal(0, 0.1, 3), _random_rotation(rng).ravel()])
        u = [rng.uniform(-0.095, 0.095), rng.uniform(-0.02, 0.02), rng.uniform(-0.7, 0.7)]
        a = np.asarray(f_sym(x, u), float).ravel()
        b = np.asarray(f_cas(x, u, p)).ravel()
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-10)


# -- the depth supervisor -------------------------------------------------------------
def _state(z, z_dot):
    """Level glide with the given depth and vertical speed (R = I, v = (0.2, 0, z_dot))."""
    x = np.zeros(18)
    x[2], x[3], x[5] = z, 0.2, z_dot
    x[9:18] = np.eye(3).ravel()
    return x


def _sup(**kw):
    base = {"z_min": 1.0, "z_max": 9.0, "m0_glide": (0.03, 0.05),
            "rp1_glide": (0.005, 0.015), "pump_rate": 0.001, "lead": 1.0}
    return DepthSupervisor(**{**base, **kw})


def test_supervisor_dive_bounds():
    s = _sup()
    lo, hi = s.bounds(0.0, _state(2.0, 0.01), [0.05, 0.01, 0.0])
    np.testing.assert_allclose(lo[:2], [0.03, 0.005])
    np.testing.assert_allclose(hi[:2], [0.05, 0.015])
    assert lo[2] == -math.inf and hi[2] == math.inf


def test_supervisor_switches_early_by_the_depth_still_travelled():
    s = _sup()
    # 0.1 m/s down with m0 = 0.05: (2/3) * 0.1 * 50 s = 3.33 m still to go
    s.bounds(0.0, _state(5.6, 0.1), [0.05, 0.01, 0.0])
    assert s.mode == 1
    lo, hi = s.bounds(1.0, _state(5.7, 0.1), [0.05, 0.01, 0.0])
    assert s.mode == -1
    np.testing.assert_allclose(lo[0], -0.05) and np.testing.assert_allclose(hi[0], -0.03)
    # r_p1 keeps the sign of the current (still heavy) m0 until m0 crosses zero
    np.testing.assert_allclose([lo[1], hi[1]], [0.005, 0.015])
    lo, hi = s.bounds(2.0, _state(8.0, 0.01), [-0.001, 0.005, 0.0])
    np.testing.assert_allclose([lo[1], hi[1]], [-0.015, -0.005])


def test_supervisor_has_hysteresis():
    s = _sup(mode=-1)
    # climbing mode but still sinking near the top of the band: no switch back to dive
    s.bounds(0.0, _state(1.5, 0.05), [0.02, 0.01, 0.0])
    assert s.mode == -1
    # rising towards z_min with enough still to travel: dive again
    s.bounds(1.0, _state(3.0, -0.1), [-0.05, -0.01, 0.0])
    assert s.mode == 1
    # deeper than z_max at once: climb whatever the speed
    s.bounds(2.0, _state(9.5, 0.0), [0.05, 0.01, 0.0])
    assert s.mode == -1


def test_supervisor_sawtooth_with_a_toy_plant():
    """Pump-rate-limited m0 and descent speed ~ sqrt(|m0|): depth stays in the band."""
    s, m0, z, dt, du = _sup(lead=1.2), 0.05, 2.0, 1.0, 0.001
    zs = []
    for k in range(3000):
        z_dot = 0.097 * math.copysign(math.sqrt(abs(m0) / 0.05), m0)
        lo, hi = s.bounds(k * dt, _state(z, z_dot), [m0, 0.01, 0.0])
        # as the closed loop applies it: the NMPC's wish (here the largest |m0| of the
        # mode), then the rate bound, then the supervisor's bounds as far as reachable
        m0 = float(np.clip(0.05 * s.mode, m0 - du, m0 + du))
        m0 = float(np.clip(m0, min(lo[0], m0 + du), max(hi[0], m0 - du)))
        z += z_dot * dt
        zs.append(z)
    zs = np.array(zs)
    assert zs.min() >= 1.0 - 0.05 and zs.max() <= 9.0 + 0.05
    assert zs[1000:].max() - zs[1000:].min() > 3.0  # a real sawtooth, not a hover
    assert np.sum(np.diff(np.sign(np.diff(zs))) != 0) >= 4  # several turnarounds


def test_turn_is_committed_near_the_target_and_freed_far_away():
    s = _sup(turn_commit_range=3.0, turn_release_range=6.0)
    far, near = _state(2.0, 0.01), _state(2.0, 0.01)
    far[:2], near[:2] = (5.0, 0.0), (2.0, 1.0)
    lo, hi = s.bounds(0.0, far, [0.05, 0.01, -0.4])
    assert s.turn == 0 and lo[2] == -math.inf and hi[2] == math.inf
    # within range: the side of the tail in progress (here negative)
    lo, hi = s.bounds(1.0, near, [0.05, 0.01, -0.4])
    assert s.turn == -1 and lo[2] == -math.inf and hi[2] == 0.0
    # kept through the band between the ranges (hysteresis), whatever the tail does
    lo, hi = s.bounds(2.0, far, [0.05, 0.01, 0.3])
    assert s.turn == -1 and hi[2] == 0.0
    far[:2] = (6.5, 0.0)
    lo, hi = s.bounds(3.0, far, [0.05, 0.01, 0.0])
    assert s.turn == 0 and hi[2] == math.inf
    # a centred tail: the yaw rate w_b . e picks the side (R = I: w3)
    near[8] = 0.02
    lo, hi = s.bounds(4.0, near, [0.05, 0.01, 0.0])
    assert s.turn == 1 and lo[2] == 0.0 and hi[2] == math.inf


def test_turn_commitment_off_and_its_errors():
    s = _sup()  # ranges 0: never committed
    lo, hi = s.bounds(0.0, _state(2.0, 0.01), [0.05, 0.01, 0.4])
    assert s.turn == 0 and lo[2] == -math.inf and hi[2] == math.inf
    with pytest.raises(ConfigError, match="turn_release_range"):
        _sup(turn_commit_range=3.0, turn_release_range=2.0)
    with pytest.raises(ConfigError, match="turn_release_range"):
        _sup(turn_commit_range=-1.0)


# -- the circling criteria ------------------------------------------------------------
def _path(t, centre, radius, omega, grow=0.0):
    r = radius + grow * t
    return np.column_stack([centre[0] + r * np.cos(omega * t),
                            centre[1] + r * np.sin(omega * t)])


def test_circling_criteria_accept_a_circle_around_the_target():
    t = np.arange(301.0)
    # off-centre circle enclosing the target, 1.5 turns over the second half
    c = circling_criteria(t, _path(t, (0.5, 0.0), 1.5, -2 * np.pi * 1.5 / 150))
    assert c["ok"] and c["turns"] == pytest.approx(-1.5, abs=0.01)
    assert c["band"] == pytest.approx(2 * 0.5, abs=0.01)
    assert abs(c["drift"]) < 0.2


def test_circling_criteria_reject_drift_no_winding_and_a_wide_band():
    t = np.arange(301.0)
    omega = 2 * np.pi * 1.5 / 150
    spiral = circling_criteria(t, _path(t, (0.0, 0.0), 1.0, omega, grow=0.01))
    assert not spiral["ok"] and spiral["drift"] > CIRCLING_LIMITS["max_drift"]
    # a circle beside the target does not wind around it
    beside = circling_criteria(t, _path(t, (3.0, 0.0), 1.0, omega))
    assert not beside["ok"] and abs(beside["turns"]) < 0.01
    wide = circling_criteria(t, _path(t, (2.5, 0.0), 3.0, omega))
    assert not wide["ok"] and wide["band"] > CIRCLING_LIMITS["max_band"]
    assert circling_criteria(t, _path(t, (2.5, 0.0), 3.0, omega), {"max_band": 6.0})["ok"]


def test_supervisor_from_config_and_its_errors():
    c = make_settings(**{"model": "fish", "supervisor": {"z_max": 6.0}})
    from obsanalysis.runtime.closed_loop import resolve

    c = resolve(c).settings
    s = DepthSupervisor.from_config(c)
    assert s.z_max == 6.0 and s.z_min == SUPERVISOR_DEFAULTS["z_min"] and s.mode == 1
    assert s.pump_rate == pytest.approx(0.001)
    with pytest.raises(ConfigError, match="unknown supervisor key"):
        DepthSupervisor.from_config(c.replace(supervisor={"zmax": 3}))
    with pytest.raises(ConfigError, match="z_min .* below z_max"):
        DepthSupervisor.from_config(c.replace(supervisor={"z_min": 5.0, "z_max": 4.0}))
    with pytest.raises(ConfigError, match="m0_glide"):
        DepthSupervisor.from_config(c.replace(supervisor={"m0_glide": [0.05, 0.01]}))


def test_validate_initial_state():
    x0 = suggested_initial_state()
    validate_initial_state(make_settings(**{"model": "fish", "x0": list(x0)}))
    bad = x0.copy()
    bad[9:18] = (2 * np.eye(3)).ravel()
    with pytest.raises(ModelError, match="not a rotation"):
        validate_initial_state(make_settings(**{"model": "fish", "x0": list(bad)}))
    bad[9:18] = np.diag([1.0, 1.0, -1.0]).ravel()
    with pytest.raises(ModelError, match="det"):
        validate_initial_state(make_settings(**{"model": "fish", "x0": list(bad)}))
    still = x0.copy()
    still[3:6] = 0
    with pytest.raises(ConfigError, match="speed"):
        validate_initial_state(make_settings(**{"model": "fish", "x0": list(still)}))


# -- bad input through the CLI: exit 2, one line, nothing written ----------------------
def _x0_not_rotation():
    x = suggested_initial_state()
    x[9:18] = (1.1 * np.eye(3)).ravel()
    return "[scenario]\nx0 = [" + ", ".join(repr(float(v)) for v in x) + "]\n"


BAD = {
    "bounds": ("[nmpc]\nu_max = [0.2, 0.02, 0.7]\nu_min = [-0.095, -0.02, -0.7]\n", "physical"),
    "rate": ("[nmpc]\ndu_max = [0.01, 0.005, 1.0]\n", "rate bound"),
    "mass": ("[scenario.model_options.parameters]\nm1 = -1\n", "m1 must be positive"),
    "inertia": ("[scenario.model_options.parameters]\nJ2 = 0\n", "J2 must be positive"),
    "rotation": (_x0_not_rotation(), "not a rotation"),
    "supervisor": ("[supervisor]\nz_deep = 3\n", "unknown supervisor key"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_exit_2_and_nothing_written(case, tmp_path, capsys):
    text, message = BAD[case]
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    out = tmp_path / "out"
    code = main(["simulate", "--model", "fish", "--target", "static", "--metric", "O1",
                 "--alpha", "0.5", "--duration", "3", "--config", str(cfg), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


# -- slow: full default runs -------------------------------------------------------------
PAPER_FISH = {t["metric"]: t["alphas"] for t in paper()["tables"] if t["model"] == "fish"}


@pytest.mark.slow
@pytest.mark.parametrize("seed", (0, 1, 2))
@pytest.mark.parametrize("metric, alpha", [(m, a) for m in ("O1", "O2")
                                           for a in (min(PAPER_FISH[m]), max(PAPER_FISH[m]))])
def test_default_run_keeps_circling_in_its_second_half(metric, alpha, seed):
    """Over the second half of a default 300 s static-target run the glider
    winds at least once around the target, within a 4 m band, without drift."""
    _, a = simulate(make_settings(**{"model": "fish", "target": "static", "metric": metric,
                                 "alpha": alpha, "seed": seed}))
    c = circling_criteria(a["t"], a["x_true"][:, :2])
    assert abs(c["turns"]) >= CIRCLING_LIMITS["min_turns"], c
    assert c["band"] <= CIRCLING_LIMITS["max_band"], c
    assert abs(c["drift"]) <= CIRCLING_LIMITS["max_drift"], c


@pytest.mark.slow
def test_full_fish_run_is_physically_sensible():
    s, a = simulate(make_settings(**{"model": "fish", "target": "static", "metric": "O2",
                                 "alpha": 0.4}))
    X = a["x_true"]
    band = SUPERVISOR_DEFAULTS
    assert X[:, 2].min() >= band["z_min"] - 0.5 and X[:, 2].max() <= band["z_max"] + 0.5
    d0 = float(np.hypot(*X[0, :2]))
    assert s["tracking_error"]["min"] < 0.5 * d0          # it approaches the target
    assert s["tracking_error"]["final"] < d0              # and stays near it
    assert s["estimation_error"]["max"] < 1.0 and not s["ekf"]["diverged"]
