"""Extended Kalman filter on a sub-state ``z = x[est]``, from the range and other outputs.

Two filters are built from the same functions (``[ekf] filter``, obsanalysis.settings):

- **position** (the paper's, Sec. II): the tracker measures every state but its position,
  so the filter estimates the planar position ``z = x[position]`` from the range and takes
  the other states ``x_o = x[other]`` from their (noisy) measurements;
- **full**: ``z`` is every state that is not measured exactly, and every output (the range,
  direct measurements of states, any other output of a model file) is fused; ``x_o`` are
  the exactly known states.

Prediction uses the same discretised model as the NMPC; the update is in Joseph form, so
the covariance stays symmetric positive semi-definite:

    z-  = F(x, u, p)[est],             P-  = A P A^T + Q,        A = dF[est]/dz
    S   = H P- H^T + R,                K   = P- H^T S^-1,        H = dh/dz
    z+  = z- + K (y - h(x-)),          P+  = (I - K H) P- (I - K H)^T + K R K^T

The rows of ``y`` that are angles (``angles``: a bearing ``atan2(.)``, a compass) have
their innovation wrapped to (-pi, pi] inside the compiled update (:func:`wrap`): a
bearing that crosses +-pi then moves the estimate by the small angle it turned, not by
2 pi.

The same CasADi Functions are called symbolically inside the NMPC for the metric
O3 = Tr(P) (eq. 14), so the optimiser sees exactly the filter it will run.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .fastcall import FastFunction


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
    position: tuple = (0, 1)  # where the planar position sits in z
    angles: tuple = ()  # rows of y whose innovation is wrapped to (-pi, pi]

    @property
    def n_packed(self) -> int:
        """Entries of the packed upper triangle of ``P`` (:func:`pack`)."""
        ne = len(self.est)
        return ne * (ne + 1) // 2

    def position_trace(self, P):
        """O3 (eq. 14): the trace of the position block of ``P``."""
        return sum(P[i, i] for i in self.position)

    def position_block(self, P: np.ndarray) -> np.ndarray:
        """The position block of a numeric ``P``."""
        i = list(self.position)
        return np.asarray(P)[np.ix_(i, i)]


def pack(P):
    """The upper triangle of a symmetric ``P``, row by row (its mean with ``P^T`` for a
    numeric ``P``): the covariance as stage state of the multiple-shooting NLP."""
    n = P.shape[0]
    if isinstance(P, np.ndarray):
        S = 0.5 * (P + P.T)
        return np.array([S[i, j] for i in range(n) for j in range(i, n)])
    return ca.vertcat(*[P[i, j] for i in range(n) for j in range(i, n)])


def unpack(v, n: int):
    """The symmetric ``n x n`` matrix of a packed upper triangle (:func:`pack`)."""
    P = ca.SX(n, n) if isinstance(v, ca.SX) else ca.MX(n, n)
    k = 0
    for i in range(n):
        for j in range(i, n):
            P[i, j] = v[k]
            if i != j:
                P[j, i] = v[k]
            k += 1
    return P


def wrap(d):
    """A CasADi expression ``d`` wrapped to (-pi, pi]: ``atan2(sin d, cos d)``, with -pi
    sent to pi (smooth everywhere but on the cut itself)."""
    w = ca.atan2(ca.sin(d), ca.cos(d))
    return ca.if_else(w <= -np.pi, w + 2 * np.pi, w)


def ekf_functions(F: ca.Function, h: ca.Function, est, position=None,
                  angles=()) -> EKFFunctions:
    """Build the EKF's predict and update Functions once.

    Parameters
    ----------
    F : casadi.Function
        Discretised step ``F(x, u, p) -> x_next`` (:func:`obsanalysis.runtime.dynamics.rk4_step`).
    h : casadi.Function
        Measurement ``h(x, p) -> y`` (range, and any other rows that depend on ``z``).
    est : sequence of int
        Indices of the estimated states (the planar position, or every state that is not
        measured exactly).
    position : sequence of int, optional
        State indices of the planar position (all in ``est``); default: ``est`` itself.
    angles : sequence of int, optional
        Rows of ``h`` that are angles: their innovation ``y - h`` is wrapped to
        (-pi, pi] (:func:`wrap`). Empty (the default): no row is wrapped, and the
        Functions are those of a filter without angles.
    """
    nx, nu, npar = F.size1_in(0), F.size1_in(1), F.size1_in(2)
    est = tuple(est)
    pos_in_z = tuple(est.index(i) for i in (est if position is None else position))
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
    for i in sorted(set(int(a) for a in angles)):
        if not 0 <= i < ny:
            raise ValueError(f"angle row {i} is not a row of h (0..{ny - 1})")
        innov[i] = wrap(innov[i])
    IKH = ca.SX.eye(ne) - K @ H
    Pu = IKH @ P @ IKH.T + K @ R @ K.T
    update = ca.Function("ekf_update", [z, P, xo, y, p, R],
                         [z + K @ innov, (Pu + Pu.T) / 2, innov, S],
                         ["z", "P", "xo", "y", "p", "R"], ["z_upd", "P_upd", "innovation", "S"])
    return EKFFunctions(predict=predict, update=update, est=est, other=other,
                        position=pos_in_z, angles=tuple(sorted(set(int(a) for a in angles))))


class EKF:
    """A running filter: state estimate ``z``, covariance ``P`` and its history."""

    def __init__(self, fns: EKFFunctions, z0, P0, Q, R):
        self.fns = fns
        # this filter's own buffers (FastFunction: no DM conversions per call)
        self._predict, self._update = FastFunction(fns.predict), FastFunction(fns.update)
        self.z = np.asarray(z0, dtype=float).copy()
        self.P = np.asarray(P0, dtype=float).copy()
        self.Q = np.asarray(Q, dtype=float)
        self.R = np.atleast_2d(np.asarray(R, dtype=float))

    def predict(self, xo, u, p):
        z, P = self._predict(self.z, self.P, xo, u, p, self.Q)
        self.z, self.P = z.ravel(), P

    def update(self, xo, y, p):
        """Fold in measurement ``y``; returns (innovation, S)."""
        z, P, nu, S = self._update(self.z, self.P, xo, y, p, self.R)
        self.z, self.P = z.ravel(), P
        return nu.ravel(), S

    @property
    def healthy(self) -> bool:
        """Finite estimate and a positive-definite covariance."""
        return healthy(self.z, self.P)


def healthy(z, P) -> bool:
    """Whether an estimate ``z`` is finite and its covariance ``P`` positive definite (the
    check every estimator's step ends with)."""
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(P))):
        return False
    return bool(np.all(np.linalg.eigvalsh(P) > 0))


def assemble_estimate(nx: int, est, other, z, P, xo) -> tuple[np.ndarray, np.ndarray]:
    """The full state estimate and its covariance from the filter's ``z``, ``P`` (over
    ``est``) and the states it takes as measured ``xo`` (over ``other``): those are the
    measurements it used, with zero variance."""
    x = np.empty(nx)
    x[list(est)], x[list(other)] = z, xo
    Pf = np.zeros((nx, nx))
    Pf[np.ix_(list(est), list(est))] = P
    return x, Pf


def nees(error, P) -> float:
    """Normalised estimation error squared ``e^T P^-1 e`` (chi-square with dim(e) dof)."""
    e = np.asarray(error, dtype=float)
    try:
        return float(e @ np.linalg.solve(P, e))
    except np.linalg.LinAlgError:
        return float("inf")
