"""O4 = -lambda_min of the position's observability Gramian over the horizon, against a
hand computation on the unicycle (finite-difference state transition matrices)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from obsanalysis.errors import ConfigError
from obsanalysis.nmpc import lambda_min_2x2
from obsanalysis.runtime import closed_loop
from obsanalysis.settings import make_settings


def test_lambda_min_closed_form():
    rng = np.random.default_rng(0)
    for _ in range(20):
        A = rng.normal(size=(2, 2))
        W = A @ A.T
        got = float(lambda_min_2x2(ca.DM(W)))
        assert got == pytest.approx(np.linalg.eigvalsh(W)[0], abs=1e-6)


def test_o4_objective_matches_a_hand_computation():
    # the plan's Gramian alone (gramian_prior = "none"; the default adds the filter's
    # information, tested in tests/test_information.py)
    c = make_settings({"nmpc": {"gramian_prior": "none"}},
                      **{"model": "unicycle", "metric": "O4", "alpha": 0.0, "duration": 1.0})
    run = closed_loop.resolve(c)
    rc = run.settings
    b = closed_loop.build(run)
    nmpc, F = b.nmpc, b.F_pred
    assert nmpc.solver_name == "ipopt"
    N, R = nmpc.N, rc.scenario.range_std**2
    x0 = np.array([-4.0, 3.0, 0.4])
    U = np.array([[0.2, 0.25, 0.3, 0.3, 0.28], [0.3, -0.2, 0.1, 0.0, -0.4]])  # (nu, N)
    p = np.zeros(nmpc.np)
    pm = np.tile(p[:, None], (1, N))

    def rollout(x):
        xs = []
        for k in range(N):
            x = np.asarray(F(x, U[:, k], p)).ravel()
            xs.append(x)
        return xs

    eps, W, want = 1e-6, np.zeros((2, 2)), 0.0
    base = rollout(x0)
    cols = []
    for j in (0, 1):  # Phi_k[:, j] = d x_k / d x0_j by central differences
        d = np.zeros(3)
        d[j] = eps
        plus, minus = rollout(x0 + d), rollout(x0 - d)
        cols.append([(a - m) / (2 * eps) for a, m in zip(plus, minus)])
    for k in range(N):
        xk = base[k]
        r = np.hypot(xk[0], xk[1])
        H = np.array([xk[0] / r, xk[1] / r, 0.0])  # d range / d x
        Phi = np.stack([cols[0][k], cols[1][k]], axis=1)  # (3, 2)
        G = H @ Phi
        W = W + np.outer(G, G) / R
        want += -np.linalg.eigvalsh(W)[0]
    pvals = np.concatenate([x0, [0.0, 0.0], [0.0], pm.T.ravel()])
    got = float(nmpc.ipopt.get_function("nlp_f")(U.T.ravel(), pvals))
    assert got == pytest.approx(want, rel=1e-5)


def test_o4_runs_and_refuses_other_solvers():
    c = make_settings(**{"model": "unicycle", "metric": "O4", "alpha": 0.5, "duration": 4.0,
                     "target": "moving"})
    summary, arrays = closed_loop.simulate(c)
    assert summary["solver"]["name"] == "ipopt" and summary["solver"]["failures"] == 0
    assert not summary["ekf"]["diverged"]
    with pytest.raises(ConfigError, match="O4"):
        closed_loop.build(closed_loop.resolve(c.replace(solver="fatrop")))
