"""Extended Kalman filter on the relative position, from range (plus measured states).

The tracker measures every state but its position (Sec. II), so the filter estimates the
position sub-state ``z = x[est]`` and takes the other states ``x_o = x[other]`` from their
(noisy) measurements. Prediction uses the same discretised model as the NMPC; the update
is in Joseph form, so the covariance stays symmetric positive semi-definite:

    z-  = F(x, u, p)[est],             P-  = A P A^T + Q,        A = dF[est]/dz
    S   = H P- H^T + R,                K   = P- H^T S^-1,        H = dh/dz
    z+  = z- + K (y - h(x-)),          P+  = (I - K H) P- (I - K H)^T + K R K^T

The same CasADi Functions are called symbolically inside the NMPC for the metric
O3 = Tr(P) (eq. 14), so the optimiser sees exactly the filter it will run.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


def _assemble(nx: int, est, other, z, xo):
    x = ca.SX(nx, 1)
    for k, i in enumerate(est):
        x[i] = z[k]
    for k, i in enumerate(other):
        x[i] = xo[k]
    return x


@dataclass
class EKFFunctions:
    """``predict(z, P, xo, u, p, Q) -> (z, P)``; ``update(z, P, xo, y, p, R) -> (z, P, nu, S)``."""

    predict: ca.Function
    update: ca.Function
    est: tuple
    other: tuple


def ekf_functions(F: ca.Function, h: ca.Function, est) -> EKFFunctions:
    """Build the EKF's predict and update Functions once.

    Parameters
    ----------
    F : casadi.Function
        Discretised step ``F(x, u, p) -> x_next`` (:func:`obsanalysis.dynamics.rk4_step`).
    h : casadi.Function
        Measurement ``h(x, p) -> y`` (range, and any other rows that depend on ``z``).
    est : sequence of int
        Indices of the estimated states (the planar position).
    """
    nx, nu, npar = F.size1_in(0), F.size1_in(1), F.size1_in(2)
    est = tuple(est)
    other = tuple(i for i in range(nx) if i not in est)
    ne, ny = len(est), h.size1_out(0)
    z, xo = ca.SX.sym("z", ne), ca.SX.sym("xo", nx - ne)
    u, p = ca.SX.sym("u", nu), ca.SX.sym("p", npar)
    P = ca.SX.sym("P", ne, ne)
    Q, R = ca.SX.sym("Q", ne, ne), ca.SX.sym("R", ny, ny)
    x = _assemble(nx, est, other, z, xo)

    zn = F(x, u, p)[list(est)]
    A = ca.jacobian(zn, z)
    Pn = A @ P @ A.T + Q
    predict = ca.Function("ekf_predict", [z, P, xo, u, p, Q], [zn, (Pn + Pn.T) / 2],
                          ["z", "P", "xo", "u", "p", "Q"], ["z_pred", "P_pred"])

    y = ca.SX.sym("y", ny)
    yhat = h(x, p)
    H = ca.jacobian(yhat, z)
    S = H @ P @ H.T + R
    K = P @ H.T @ ca.inv(S) if ny > 1 else P @ H.T / S
    innov = y - yhat
    IKH = ca.SX.eye(ne) - K @ H
    Pu = IKH @ P @ IKH.T + K @ R @ K.T
    update = ca.Function("ekf_update", [z, P, xo, y, p, R],
                         [z + K @ innov, (Pu + Pu.T) / 2, innov, S],
                         ["z", "P", "xo", "y", "p", "R"], ["z_upd", "P_upd", "innovation", "S"])
    return EKFFunctions(predict=predict, update=update, est=est, other=other)


class EKF:
    """A running filter: state estimate ``z``, covariance ``P`` and its history."""

    def __init__(self, fns: EKFFunctions, z0, P0, Q, R):
        self.fns = fns
        self.z = np.asarray(z0, dtype=float).copy()
        self.P = np.asarray(P0, dtype=float).copy()
        self.Q = np.asarray(Q, dtype=float)
        self.R = np.atleast_2d(np.asarray(R, dtype=float))

    def predict(self, xo, u, p):
        z, P = self.fns.predict(self.z, self.P, xo, u, p, self.Q)
        self.z, self.P = np.asarray(z).ravel(), np.asarray(P)

    def update(self, xo, y, p):
        """Fold in measurement ``y``; returns (innovation, S)."""
        z, P, nu, S = self.fns.update(self.z, self.P, xo, y, p, self.R)
        self.z, self.P = np.asarray(z).ravel(), np.asarray(P)
        return np.asarray(nu).ravel(), np.asarray(S)

    @property
    def healthy(self) -> bool:
        """Finite estimate and a positive-definite covariance."""
        if not (np.all(np.isfinite(self.z)) and np.all(np.isfinite(self.P))):
            return False
        return bool(np.all(np.linalg.eigvalsh(self.P) > 0))


def nees(error, P) -> float:
    """Normalised estimation error squared ``e^T P^-1 e`` (chi-square with dim(e) dof)."""
    e = np.asarray(error, dtype=float)
    try:
        return float(e @ np.linalg.solve(P, e))
    except np.linalg.LinAlgError:
        return float("inf")
