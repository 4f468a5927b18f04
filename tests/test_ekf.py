"""RK4 discretisation and the EKF against closed forms (linear systems)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import sympy as sp

from obsanalysis.codegen import model_functions
from obsanalysis.errors import ConfigError
from obsanalysis.model import Model
from obsanalysis.runtime.dynamics import rk4_step
from obsanalysis.runtime.ekf import EKF, ekf_functions, nees


def rk4_matrices(A, h):
    """One RK4 step of xdot = A x + b: x+ = T x + h S b (exact for RK4, b constant)."""
    n = A.shape[0]
    Ah = A * h
    I = np.eye(n)
    T = I + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6 + Ah @ Ah @ Ah @ Ah / 24
    S = I + Ah / 2 + Ah @ Ah / 6 + Ah @ Ah @ Ah / 24
    return T, S


def rk4_linear(A, b, x, dt, substeps):
    T, S = rk4_matrices(A, dt / substeps)
    for _ in range(substeps):
        x = T @ x + dt / substeps * S @ b
    return x


def _linear_f(A, B):
    n, m = B.shape
    x, u, p = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("p", 1)
    return ca.Function("f", [x, u, p], [ca.mtimes(A, x) + ca.mtimes(B, u) + p[0]],
                       ["x", "u", "p"], ["xdot"])


# -- RK4 ------------------------------------------------------------------------------------

@pytest.mark.parametrize("substeps", [1, 4])
def test_rk4_on_linear_system_is_the_rk4_transition_polynomial(substeps):
    rng = np.random.default_rng(1)
    A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 2))
    dt = 0.3
    F = rk4_step(_linear_f(A, B), dt, substeps)
    assert F.name_in() == ["x", "u", "p"] and F.name_out() == ["x_next"]
    T, _ = rk4_matrices(A, dt / substeps)
    Phi = np.linalg.matrix_power(T, substeps)
    for _ in range(5):
        x, u, p = rng.normal(size=3), rng.normal(size=2), rng.normal(size=1)
        got = np.asarray(F(x, u, p)).ravel()
        np.testing.assert_allclose(got, rk4_linear(A, B @ u + p[0], x, dt, substeps),
                                   rtol=1e-12, atol=1e-12)
        # with zero forcing, exactly the transition polynomial (per substep)
        got0 = np.asarray(F(x, np.zeros(2), np.zeros(1))).ravel()
        np.testing.assert_allclose(got0, Phi @ x, rtol=1e-12, atol=1e-12)
    xs = ca.SX.sym("x", 3)
    J = ca.Function("J", [xs], [ca.jacobian(F(xs, np.zeros(2), np.zeros(1)), xs)])
    np.testing.assert_allclose(np.asarray(J(np.zeros(3))), Phi, rtol=1e-12, atol=1e-12)


def test_rk4_is_fourth_order():
    """Against the matrix exponential: error ratio ~ 2^4 when the step halves."""
    A = np.array([[0.0, 1.0], [-1.0, -0.1]])
    x0 = np.array([1.0, 0.0])
    w, V = np.linalg.eig(A)
    exact = (V @ np.diag(np.exp(w * 1.0)) @ np.linalg.solve(V, x0)).real
    errs = []
    for s in (4, 8):
        F = rk4_step(_linear_f(A, np.zeros((2, 1))), 1.0, s)
        errs.append(np.linalg.norm(np.asarray(F(x0, 0, 0)).ravel() - exact))
    assert 12 < errs[0] / errs[1] < 20


@pytest.mark.parametrize("dt, substeps, match", [
    (0.0, 1, "step must be positive"), (-0.2, 1, "step must be positive"),
    (0.2, 0, "substeps"), (0.2, 1.5, "substeps"),
])
def test_rk4_refuses_bad_step(dt, substeps, match):
    with pytest.raises(ConfigError, match=match):
        rk4_step(_linear_f(np.eye(2), np.eye(2)), dt, substeps)


# -- EKF on a linear model = Kalman filter ----------------------------------------------------

A2 = np.array([[-0.1, 0.4], [-0.3, -0.05]])
B2 = np.array([[1.0, 0.2], [0.0, 0.7]])


def _linear_model(rows, with_other: bool) -> Model:
    """xdot = A x + B u - v_ta (v_ta parameters); outputs linear rows C x.

    ``with_other`` puts a third, measured state first (position = (1, 2)), coupled into the
    position dynamics, as the unicycle's heading is.
    """
    x_r, y_r = sp.symbols("x_r y_r", real=True)
    u1, u2 = sp.symbols("u1 u2", real=True)
    vx, vy = sp.symbols("v_xta v_yta", real=True)
    pos = sp.Matrix([x_r, y_r])
    u = sp.Matrix([u1, u2])
    fpos = sp.Matrix(A2.tolist()) * pos + sp.Matrix(B2.tolist()) * u - sp.Matrix([vx, vy])
    if with_other:
        w = sp.Symbol("w", real=True)
        states = (w, x_r, y_r)
        f = sp.Matrix([-0.2 * w + u2, fpos[0] + 0.3 * w, fpos[1] - 0.1 * w])
        position = (1, 2)
    else:
        states, f, position = (x_r, y_r), fpos, (0, 1)
    svec = sp.Matrix(states)
    h = sp.Matrix([sum(c * s for c, s in zip(row, svec)) for row in rows])
    return Model(name="linear", states=states, inputs=(u1, u2), parameters={vx: 0.05, vy: -0.02},
                 f=f, h=h, output_names=tuple(f"y{i}" for i in range(len(rows))),
                 position=position, range_output=0)


def _numpy_kf(model, rows, dt, substeps, z0, P0, Q, R, us, ys, xos, p):
    n = model.n
    est = list(model.position)
    other = [i for i in range(n) if i not in est]
    if other:
        Afull = np.array([[-0.2, 0, 0], [0.3, *A2[0]], [-0.1, *A2[1]]])
        Bfull = np.vstack([[0.0, 1.0], B2])
    else:
        Afull, Bfull = A2, B2
    v = np.zeros(n)
    v[est] = p
    C = np.asarray(rows, float)
    T, _ = rk4_matrices(Afull, dt / substeps)
    Phi = np.linalg.matrix_power(T, substeps)[np.ix_(est, est)]
    z, P = np.array(z0, float), np.array(P0, float)
    out = []
    for u, y, xo in zip(us, ys, xos):
        x = np.zeros(n)
        x[est], x[other] = z, xo
        z = rk4_linear(Afull, Bfull @ u - v, x, dt, substeps)[est]
        P = Phi @ P @ Phi.T + Q
        x[est], x[other] = z, xo
        Hz = C[:, est]
        S = Hz @ P @ Hz.T + R
        K = P @ Hz.T @ np.linalg.inv(S)
        innov = y - C @ x
        z = z + K @ innov
        P = (np.eye(2) - K @ Hz) @ P
        out.append((z.copy(), P.copy(), innov, S))
    return out


@pytest.mark.parametrize("rows, with_other, substeps", [
    ([[0.8, -0.6]], False, 1),
    ([[0.8, -0.6], [0.1, 1.0]], False, 3),          # two outputs: the matrix-inverse gain
    ([[0.5, 1.0, -0.4]], True, 2),                  # a measured state besides the position
])
def test_ekf_on_linear_model_equals_kalman_filter(rows, with_other, substeps):
    model = _linear_model(rows, with_other)
    mf = model_functions(model)
    dt = 0.2
    F = rk4_step(mf.f, dt, substeps)
    fns = ekf_functions(F, mf.h, model.position)
    assert fns.est == tuple(model.position)
    ny = len(rows)
    rng = np.random.default_rng(7)
    Q = np.array([[0.01, 0.002], [0.002, 0.02]])
    R = np.diag(rng.uniform(0.05, 0.2, ny))
    z0, P0 = np.array([1.0, -2.0]), np.array([[0.5, 0.1], [0.1, 0.3]])
    steps = 50
    us = rng.normal(size=(steps, 2))
    ys = rng.normal(size=(steps, ny)) * 2
    xos = rng.normal(size=(steps, model.n - 2))
    p = np.array(mf.p_default)
    ref = _numpy_kf(model, rows, dt, substeps, z0, P0, Q, R, us, ys, xos, p)

    filt = EKF(fns, z0, P0, Q, R)
    for k in range(steps):
        filt.predict(xos[k], us[k], p)
        assert np.array_equal(filt.P, filt.P.T)
        innov, S = filt.update(xos[k], ys[k], p)
        z_ref, P_ref, innov_ref, S_ref = ref[k]
        np.testing.assert_allclose(filt.z, z_ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(filt.P, P_ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(innov, innov_ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(np.atleast_2d(S), S_ref, rtol=1e-10, atol=1e-10)
        assert np.array_equal(filt.P, filt.P.T), "covariance not symmetric"
        assert np.all(np.linalg.eigvalsh(filt.P) > 0), "covariance not positive definite"
        assert filt.healthy
    # the filter converged to a steady state smaller than the prior
    assert np.trace(filt.P) < np.trace(P0)


def test_ekf_functions_have_named_io():
    model = _linear_model([[1.0, 0.0]], False)
    mf = model_functions(model)
    fns = ekf_functions(rk4_step(mf.f, 0.2), mf.h, (0, 1))
    assert fns.predict.name_in() == ["z", "P", "xo", "u", "p", "Q"]
    assert fns.predict.name_out() == ["z_pred", "P_pred"]
    assert fns.update.name_in() == ["z", "P", "xo", "y", "p", "R"]
    assert fns.update.name_out() == ["z_upd", "P_upd", "innovation", "S"]


def test_joseph_form_stays_positive_definite_with_tiny_measurement_noise():
    """Nearly noiseless range-like updates: the Joseph form keeps P symmetric and PD."""
    model = _linear_model([[1.0, 0.0]], False)
    mf = model_functions(model)
    fns = ekf_functions(rk4_step(mf.f, 0.2), mf.h, (0, 1))
    filt = EKF(fns, [0.0, 0.0], np.eye(2) * 1e3, np.eye(2) * 1e-8, [[1e-10]])
    rng = np.random.default_rng(3)
    for _ in range(200):
        filt.predict([], rng.normal(size=2), mf.p_default)
        filt.update([], rng.normal(size=1), mf.p_default)
        assert np.array_equal(filt.P, filt.P.T)
        assert np.all(np.linalg.eigvalsh(filt.P) > 0)


def test_nees_is_the_mahalanobis_square():
    rng = np.random.default_rng(11)
    for _ in range(10):
        L = rng.normal(size=(2, 2))
        P = L @ L.T + 0.1 * np.eye(2)
        e = rng.normal(size=2)
        assert nees(e, P) == pytest.approx(float(e @ np.linalg.inv(P) @ e), rel=1e-12)
    assert nees([1.0, 0.0], np.diag([4.0, 1.0])) == pytest.approx(0.25)
    assert nees([0.0, 0.0], np.eye(2)) == 0.0
    assert nees([1.0, 1.0], np.zeros((2, 2))) == float("inf")


def test_unhealthy_filter_is_detected():
    model = _linear_model([[1.0, 0.0]], False)
    mf = model_functions(model)
    fns = ekf_functions(rk4_step(mf.f, 0.2), mf.h, (0, 1))
    assert not EKF(fns, [np.nan, 0.0], np.eye(2), np.eye(2), [[1.0]]).healthy
    assert not EKF(fns, [0.0, 0.0], np.diag([1.0, -1.0]), np.eye(2), [[1.0]]).healthy
    assert EKF(fns, [0.0, 0.0], np.eye(2), np.eye(2), [[1.0]]).healthy
