"""The estimators beside the EKF: a UKF and an MHE, against closed forms.

On a linear model with Gaussian noise the UKF is exact, so it equals the Kalman filter to
round-off; the MHE with the Kalman filter's prior as its arrival cost minimises the
negative log-posterior of its window, so its last node and Gauss-Newton covariance are
the Kalman filter's filtered estimate and covariance. Then the adversarial cases: a
singular covariance, an angle output on the branch cut, MHE solves that fail (and fall
back to the EKF), and the estimators through the closed loop and the settings.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import obsanalysis as oa
from obsanalysis.errors import ConfigError
from obsanalysis.runtime.ekf import EKF, ekf_functions
from obsanalysis.runtime.mhe import MHE, inv_sqrt, mhe_functions, noise_factor
from obsanalysis.runtime.ukf import UKF, chol_psd, sigma_weights, ukf_functions
from obsanalysis.settings import make_settings

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
IPOPT = {"nmpc": {"solver": "ipopt"}}


def _linear(seed=0, nx=4, ny=2):
    """``x+ = A x + B u + p``, ``y = C x``: a random linear model (the states 0..2
    estimated, state 3 taken as measured)."""
    rng = np.random.default_rng(seed)
    A = np.eye(nx) + 0.1 * rng.normal(size=(nx, nx))
    B, C = rng.normal(size=(nx, 1)), rng.normal(size=(ny, nx))
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    F = ca.Function("F", [x, u, p], [A @ x + B @ u + p])
    h = ca.Function("h", [x, p], [C @ x])
    return F, h, rng


class _KF:
    """The Kalman filter in closed form, written out on the matrices (no CasADi): the
    oracle. States ``est`` estimated, the rest known (``xo``)."""

    def __init__(self, A, B, C, est, z, P, Q, R):
        self.other = [i for i in range(A.shape[0]) if i not in est]
        self.A, self.Ao = A[np.ix_(est, est)], A[np.ix_(est, self.other)]
        self.B, self.C, self.Co = B[est], C[:, est], C[:, self.other]
        self.z, self.P, self.Q, self.R = np.array(z, float), np.array(P, float), Q, R

    def update(self, xo, y):
        S = self.C @ self.P @ self.C.T + self.R
        K = self.P @ self.C.T @ np.linalg.inv(S)
        self.z = self.z + K @ (y - self.C @ self.z - self.Co @ xo)
        self.P = self.P - K @ S @ K.T

    def predict(self, xo, u, p):
        self.z = self.A @ self.z + self.Ao @ xo + self.B @ u + p
        self.P = self.A @ self.P @ self.A.T + self.Q


def _matrices(F, h, nx):
    x0, u0, p0 = np.zeros(nx), np.zeros(1), np.zeros(1)
    A = np.column_stack([np.asarray(F(np.eye(nx)[:, i], u0, p0)).ravel() for i in range(nx)])
    B = np.asarray(F(x0, np.ones(1), p0)).reshape(nx, 1)
    C = np.column_stack([np.asarray(h(np.eye(nx)[:, i], p0)).ravel() for i in range(nx)])
    return A, B, C


def _drive(filters, kf, rng, steps=40):
    """Run every filter and the oracle on the same random inputs; the largest
    differences of ``z`` and ``P`` after each update, relative to their size."""
    dz = dP = 0.0
    for _ in range(steps):
        xo, y = rng.normal(size=1), rng.normal(size=2)
        p, u = rng.normal(size=1), rng.normal(size=1)
        kf.update(xo, y)
        for f in filters:
            f.update(xo, y, p)
            dz = max(dz, np.max(np.abs(f.z - kf.z)) / (1 + np.max(np.abs(kf.z))))
            dP = max(dP, np.max(np.abs(f.P - kf.P)) / np.max(np.abs(kf.P)))
        kf.predict(xo, u, p)
        for f in filters:
            f.predict(xo, u, p)
    return dz, dP


# -- UKF ---------------------------------------------------------------------------------

@pytest.mark.parametrize("alpha,beta,kappa", [(1.0, 2.0, 0.0), (0.1, 2.0, 0.0),
                                              (0.5, 0.0, 1.0), (1.0, 2.0, -2.0)])
def test_ukf_equals_the_kalman_filter_on_a_linear_gaussian_model(alpha, beta, kappa):
    F, h, rng = _linear(1)
    A, B, C = _matrices(F, h, 4)
    est = [0, 1, 2]
    Q, R = np.diag([0.1, 0.2, 0.3]) ** 2, np.diag([0.5, 0.4]) ** 2
    P0 = np.array([[0.7, 0.1, 0.0], [0.1, 0.5, 0.2], [0.0, 0.2, 0.9]])
    ukf = UKF(ukf_functions(F, h, est, alpha=alpha, beta=beta, kappa=kappa),
              np.zeros(3), P0, Q, R)
    dz, dP = _drive([ukf], _KF(A, B, C, est, np.zeros(3), P0, Q, R), rng)
    assert dz < 1e-10 and dP < 1e-10


def test_sigma_weights_sum_to_one_and_reproduce_the_covariance():
    for n, (a, b, k) in [(2, (1.0, 2.0, 0.0)), (5, (1e-3, 2.0, 0.0)), (3, (0.5, 2.0, 1.0))]:
        wm, wc, c = sigma_weights(n, a, b, k)
        assert wm.size == 2 * n + 1 and abs(wm.sum() - 1) < 1e-9
        assert abs(c**2 - a**2 * (n + k)) < 1e-9 * c**2
        assert abs(wc[0] - wm[0] - (1 - a**2 + b)) < 1e-9


def test_ukf_refuses_sigma_points_that_do_not_span_in_one_line():
    F, h, _ = _linear()
    with pytest.raises(ConfigError, match=r"^estimator\.ukf_kappa: .*3 estimated states"):
        ukf_functions(F, h, [0, 1, 2], kappa=-3.0)


def test_a_singular_covariance_gives_finite_sigma_points_and_the_kalman_filter():
    """A state known exactly at the start (a zero row and column of P0, and no process
    noise on it): the PSD Cholesky gives a zero column, the UKF stays the Kalman
    filter, and nothing is NaN."""
    P = ca.SX.sym("P", 3, 3)
    L = ca.Function("L", [P], [chol_psd(P, 3)])
    S = np.array([[4.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 9.0]])  # rank 2
    Lv = np.asarray(L(S))
    assert np.all(np.isfinite(Lv)) and np.allclose(Lv @ Lv.T, S, atol=1e-12)
    assert np.allclose(Lv[:, 1], 0.0)  # the dependent direction
    F, h, rng = _linear(2)
    A, B, C = _matrices(F, h, 4)
    est = [0, 1, 2]
    Q, R = np.diag([0.1, 0.2, 0.0]) ** 2, np.diag([0.5, 0.4]) ** 2
    P0 = np.diag([0.7, 0.5, 0.0])
    ukf = UKF(ukf_functions(F, h, est), np.zeros(3), P0, Q, R)
    mhe = MHE(mhe_functions(F, h, est, Q), ekf_functions(F, h, est), np.zeros(3), P0, Q, R,
              window=4)
    kf = _KF(A, B, C, est, np.zeros(3), P0, Q, R)
    dz, dP = _drive([ukf], kf, rng, steps=10)
    assert np.all(np.isfinite(ukf.z)) and np.all(np.isfinite(ukf.P))
    assert dz < 1e-9 and dP < 1e-9
    # the MHE takes the singular prior as a stiff (floored) arrival weight: finite, and
    # the Kalman filter's estimate within the floor's effect
    kf = _KF(A, B, C, est, np.zeros(3), P0, Q, R)
    dz, _ = _drive([mhe], kf, np.random.default_rng(3), steps=10)
    assert np.all(np.isfinite(mhe.z)) and dz < 1e-4 and mhe.stats["converged"] == 10


# -- MHE ---------------------------------------------------------------------------------

@pytest.mark.parametrize("solver", ["newton", "ipopt"])
@pytest.mark.parametrize("window", [1, 5])
def test_mhe_with_the_kalman_prior_equals_the_kalman_filter(solver, window):
    """Growing window (steps 0..W-1), then sliding; a state without process noise
    (Q singular) follows the model exactly."""
    F, h, rng = _linear(4)
    A, B, C = _matrices(F, h, 4)
    est = [0, 1, 2]
    Q, R = np.diag([0.1, 0.2, 0.0]) ** 2, np.diag([0.5, 0.4]) ** 2
    P0 = np.eye(3) * 0.7
    mhe = MHE(mhe_functions(F, h, est, Q), ekf_functions(F, h, est), np.zeros(3), P0, Q, R,
              window=window, solver=solver, tol=1e-12 if solver == "ipopt" else 1e-9,
              time_limit=60.0)  # a loaded machine must not turn a solve into a fallback
    dz, dP = _drive([mhe], _KF(A, B, C, est, np.zeros(3), P0, Q, R), rng, steps=25)
    assert dz < 1e-8 and dP < 1e-10
    assert mhe.stats["converged"] == mhe.stats["solves"] == 25


def test_noise_factor_and_arrival_weight():
    Q = np.diag([4.0, 0.0, 1.0])
    G = noise_factor(Q)
    assert G.shape == (3, 2) and np.allclose(G @ G.T, Q)
    assert noise_factor(np.zeros((2, 2))).shape == (2, 0)
    M = np.array([[2.0, 0.5], [0.5, 1.0]])
    W = inv_sqrt(M)
    assert np.allclose(W.T @ W, np.linalg.inv(M))


def _range_only(nx=2):
    """A point at ``z`` (still), a beacon at the origin, range only: nonlinear."""
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    F = ca.Function("F", [x, u, p], [x + 0.1 * ca.vertcat(u, -u)])
    h = ca.Function("h", [x, p], [ca.vertcat(ca.norm_2(x), x[0] + x[1])])
    return F, h


@pytest.mark.parametrize("solver", ["newton", "ipopt"])
def test_an_mhe_solve_that_fails_falls_back_to_the_ekf(solver):
    """One iteration allowed, from a start far from the window's optimum: the solve
    cannot converge, so the step takes the EKF's estimate and the outcome is counted."""
    F, h = _range_only()
    Q, R, P0 = np.eye(2) * 1e-4, np.diag([0.01, 0.01]), np.eye(2) * 4.0
    ekf = ekf_functions(F, h, [0, 1])
    mhe = MHE(mhe_functions(F, h, [0, 1], Q), ekf, np.array([1.0, -1.0]), P0, Q, R,
              window=5, solver=solver, max_iter=1)
    rng = np.random.default_rng(0)
    truth = np.array([3.0, 4.0])
    for _ in range(4):
        y = np.array([5.0, 7.0]) + rng.normal(0, 0.1, 2)
        mhe.update(np.zeros(0), y, np.zeros(1))
        assert mhe.status != "converged"
        assert np.array_equal(mhe.z, mhe.ekf.z) and np.array_equal(mhe.P, mhe.ekf.P)
        mhe.predict(np.zeros(0), np.zeros(1), np.zeros(1))
    rec = mhe.record()
    assert rec["fallbacks"] == rec["solves"] == 4 and rec["converged"] == 0
    assert rec["outcomes"]["iteration_limit"] == 4
    # with its bounds the same problem converges, and the window beats the lone EKF
    good = MHE(mhe_functions(F, h, [0, 1], Q), ekf, np.array([1.0, -1.0]), P0, Q, R,
               window=5, solver=solver, time_limit=60.0)
    lone = EKF(ekf, np.array([1.0, -1.0]), P0, Q, R)
    rng = np.random.default_rng(0)
    for _ in range(4):
        y = np.array([5.0, 7.0]) + rng.normal(0, 0.1, 2)
        for f in (good, lone):
            f.update(np.zeros(0), y, np.zeros(1))
            f.predict(np.zeros(0), np.zeros(1), np.zeros(1))
    assert good.stats["converged"] == 4
    assert np.linalg.norm(good.z - truth) < np.linalg.norm(lone.z - truth)


def test_an_mhe_solve_past_its_time_limit_falls_back():
    F, h = _range_only()
    Q, R, P0 = np.eye(2) * 1e-4, np.diag([0.01, 0.01]), np.eye(2) * 4.0
    mhe = MHE(mhe_functions(F, h, [0, 1], Q), ekf_functions(F, h, [0, 1]),
              np.array([1.0, -1.0]), P0, Q, R, window=3, time_limit=1e-9)
    mhe.update(np.zeros(0), np.array([5.0, 7.0]), np.zeros(1))
    assert mhe.status == "time_limit" and np.array_equal(mhe.z, mhe.ekf.z)


# -- angles on the branch cut ------------------------------------------------------------

def _bearing(angles):
    """A point held still, measured by its bearing ``atan2(x1, x0)`` and its ``x0``."""
    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    F = ca.Function("F", [x, u, p], [x])
    h = ca.Function("h", [x, p], [ca.vertcat(ca.atan2(x[1], x[0]), x[0])])
    return F, h


@pytest.mark.parametrize("kind", ["ukf", "mhe"])
def test_a_bearing_across_the_branch_cut_moves_the_estimate_by_what_it_turned(kind):
    """The point sits at bearing pi - 0.002, the estimate at -pi + 0.002 (just across
    the cut): wrapped, the update turns the estimate by ~0.004 rad; unwrapped, the
    innovation would be ~2 pi and throws the estimate far off (checked, so the test can
    fail)."""
    z0 = np.array([-10.0, -0.02])  # bearing -pi + 0.002
    y = np.array([np.pi - 0.002, -10.0])  # the truth (-10, +0.02), measured
    Q, R, P0 = np.eye(2) * 1e-6, np.diag([0.01, 0.05]) ** 2, np.eye(2) * 0.05**2

    def run(angles):
        F, h = _bearing(angles)
        if kind == "ukf":
            f = UKF(ukf_functions(F, h, [0, 1], angles=angles), z0, P0, Q, R)
        else:
            f = MHE(mhe_functions(F, h, [0, 1], Q, angles=angles),
                    ekf_functions(F, h, [0, 1], angles=angles), z0, P0, Q, R, window=3)
        for _ in range(3):
            nu, _ = f.update(np.zeros(0), y, np.zeros(1))
            f.predict(np.zeros(0), np.zeros(1), np.zeros(1))
        return f, nu

    f, nu = run((0,))
    assert abs(nu[0]) < 0.01  # the innovation of a bearing that turned a little
    assert np.linalg.norm(f.z - np.array([-10.0, 0.02])) < 0.05
    bad, nu_bad = run(())
    assert np.linalg.norm(bad.z - np.array([-10.0, 0.02])) > 0.1 or abs(nu_bad[0]) > 1


# -- closed loop, settings -----------------------------------------------------------------

@pytest.fixture(scope="module")
def unicycle_runs():
    out = {}
    for kind in ("ekf", "ukf", "mhe"):
        out[kind] = oa.simulate("unicycle", target="moving", metric="O3", alpha=0.5, seed=1,
                                duration=6.0, settings={"estimator": {"kind": kind}})
    return out


def test_each_estimator_runs_the_loop_and_records_the_same_fields(unicycle_runs):
    base = unicycle_runs["ekf"]
    for kind, r in unicycle_runs.items():
        s, a = r.summary, r.trajectory
        ms = s["estimator"]["median_ms"]
        assert s["estimator"]["kind"] == kind
        # the EKF's run takes the compiled step, where the filter is not timed apart
        assert ms is None if kind == "ekf" else ms > 0
        assert set(a) == set(base.trajectory)
        K1 = a["t"].size
        for k in ("x_est", "P", "nees_full", "y", "y_pred", "innovations", "estimator_ok"):
            assert a[k].shape == base.trajectory[k].shape and a[k].shape[0] == K1
        assert np.all(np.isfinite(a["nees"])) and np.all(np.isfinite(a["x_est"]))
        Pz = a["P"][:, :2, :2]
        assert np.all(np.linalg.eigvalsh(Pz) > 0)  # a covariance (the MHE's: Gauss-Newton)
        assert s["estimation_error"]["max"] < 1.0  # all three track the unicycle
        # the same measurements in every run (noise from the seed): the first step's
        if kind != "ekf":
            assert np.array_equal(a["y"][0], base.trajectory["y"][0])
            assert not np.array_equal(a["x_est"], base.trajectory["x_est"])
    m = unicycle_runs["mhe"].summary["estimator"]
    assert m["window"] == 10 and m["solves"] == unicycle_runs["mhe"].trajectory["t"].size
    assert m["fallbacks"] == int((~unicycle_runs["mhe"].trajectory["estimator_ok"]).sum())


def test_the_ukf_and_mhe_run_a_model_file_with_an_angle_output():
    # a 3-step MHE window: the default 10 steps' C library of this 5-output model takes
    # 8 s to compile on an empty cache, 3 steps' 1 s, and the 20-step run fills either
    for kind, more in (("ukf", {}), ("mhe", {"mhe_window": 3})):
        r = oa.simulate(str(EXAMPLES / "beacon_bearing_auv.toml"), target="static",
                        metric="O1", alpha=0.5, seed=3, duration=4.0,
                        settings={**IPOPT, "estimator": {"kind": kind, **more}})
        assert r.summary["estimator"]["kind"] == kind
        assert r.summary["ekf"]["angles"] and not r.summary["ekf"]["filter_failed"]
        assert np.all(np.isfinite(r.trajectory["x_est"]))
        ang = [r.summary["ekf"]["fused"].index(n) for n in r.summary["ekf"]["angles"]]
        assert np.all(np.abs(r.trajectory["innovations"][:, ang]) <= np.pi)


@pytest.mark.parametrize("table,match", [
    ({"kind": "pf"}, r"^estimator\.kind: unknown estimator 'pf'"),
    ({"mhe_window": 0}, r"^estimator\.mhe_window must be an integer"),
    ({"mhe_solver": "acados"}, r"^estimator\.mhe_solver: unknown solver"),
    ({"ukf_alpha": 0.0}, r"^estimator\.ukf_alpha must be a positive number"),
    ({"mhe_time_limit": -1.0}, r"^estimator\.mhe_time_limit must be a positive"),
    ({"window": 10}, r"\[estimator\] has no key 'window': it belongs under \[divergence\]"),
])
def test_bad_estimator_settings_are_refused_in_one_line(table, match):
    with pytest.raises(ConfigError, match=match) as e:
        make_settings({"estimator": table})
    assert "\n" not in str(e.value)


def test_the_default_estimator_keeps_the_cache_key_and_another_changes_it():
    a, b = make_settings(), make_settings({"estimator": {"kind": "ekf"}})
    c = make_settings({"estimator": {"kind": "ukf"}})
    assert a.key("v") == b.key("v") != c.key("v")
    assert "estimator" in a.to_dict() and a.estimator.kind == "ekf"


def test_replaying_a_run_with_its_own_ekf_gives_its_estimates_bit_for_bit(unicycle_runs):
    """The replay feeds the recorded measurements in the loop's order: with the EKF it
    must reproduce the run's estimates exactly, or it is not the same measurements."""
    from obsanalysis.runtime.closed_loop import resolve
    from obsanalysis.runtime.replay import replay
    from obsanalysis.settings import from_dict

    r = unicycle_runs["ekf"]
    run = resolve(from_dict(r.summary["config"]))
    out = replay(run, r.trajectory, run.settings.estimator)
    assert np.array_equal(out["x_est"], r.trajectory["x_est"])
    assert np.array_equal(out["nees"], r.trajectory["nees"])
    assert out["summary"]["ekf"]["diverged"] == r.summary["ekf"]["diverged"]
    ukf = replay(run, r.trajectory, run.settings.replace(kind="ukf").estimator)
    assert ukf["summary"]["estimator"]["kind"] == "ukf"
    assert not np.array_equal(ukf["x_est"], r.trajectory["x_est"])
    assert np.max(np.abs(ukf["x_est"] - r.trajectory["x_est"])) < 0.2


def test_a_sweep_runs_the_estimator_its_config_names(tmp_path):
    cfg = tmp_path / "ukf.toml"
    cfg.write_text('[estimator]\nkind = "ukf"\n', encoding="utf-8")
    sw = oa.run_sweep("unicycle", "static", "O1", [0.5], tmp_path / "sw", seeds=1,
                      duration=2.0, config_path=str(cfg))
    runs = list((tmp_path / "sw").rglob("summary.json"))
    assert sw.data["points"] and runs
    import json

    assert {json.loads(p.read_text())["estimator"]["kind"] for p in runs} == {"ukf"}
