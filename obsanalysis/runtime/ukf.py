"""Unscented Kalman filter on the EKF's sub-state ``z = x[est]`` (the same layout, Q, R).

Scaled sigma points (Julier 2002; Wan and van der Merwe 2000) of a mean ``z`` and
covariance ``P`` over ``n = dim z``, with ``lambda = alpha^2 (n + kappa) - n`` and
``L L^T = P`` (a Cholesky factor that tolerates a singular ``P``, :func:`chol_psd`):

    chi_0 = z,   chi_i = z + sqrt(n + lambda) L[:, i],   chi_{n+i} = z - sqrt(n + lambda) L[:, i]
    Wm_0 = lambda / (n + lambda),   Wc_0 = Wm_0 + 1 - alpha^2 + beta,
    Wm_i = Wc_i = 1 / (2 (n + lambda))   (i = 1 .. 2n)

Prediction through the discretised model ``F`` (the other states ``x_o`` held as
measured, as in the EKF):

    z-  = sum_i Wm_i F(chi_i)[est],      P-  = sum_i Wc_i (F(chi_i) - z-)(F(chi_i) - z-)^T + Q

Update from the sigma points of ``(z-, P-)`` through ``h``:

    y^  = sum_i Wm_i h(chi_i),   S = sum_i Wc_i (h_i - y^)(h_i - y^)^T + R,
    C   = sum_i Wc_i (chi_i - z-)(h_i - y^)^T,   K = C S^-1,
    z+  = z- + K (y - y^),       P+  = P- - K S K^T

On a linear model both steps are exact, so the UKF equals the Kalman filter to round-off
(tests/test_estimators.py). Angle rows of ``y`` (``angles``) are averaged about the
centre point, ``y^_a = h_0a + sum_i Wm_i wrap(h_ia - h_0a)``, and their deviations and the
innovation ``y - y^`` are wrapped to (-pi, pi] (:func:`obsanalysis.runtime.ekf.wrap`), as
the EKF wraps its innovation. Both steps are CasADi Functions built once, with the EKF's
signatures, and called through :class:`~obsanalysis.runtime.fastcall.FastFunction`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import ConfigError
from .ekf import EKF, _assemble, wrap


@dataclass
class UKFFunctions:
    """``predict(z, P, xo, u, p, Q) -> (z, P)``;
    ``update(z, P, xo, y, p, R) -> (z, P, nu, S, y_pred)``; the layout as the EKF's."""

    predict: ca.Function
    update: ca.Function
    est: tuple
    other: tuple
    position: tuple
    angles: tuple
    weights: tuple  # (Wm, Wc, sqrt(n + lambda))


def sigma_weights(n: int, alpha: float, beta: float, kappa: float):
    """``(Wm, Wc, c)`` of the scaled sigma points of an ``n``-vector, ``c = sqrt(n + lambda)``.

    Raises ConfigError when ``n + lambda = alpha^2 (n + kappa)`` is not positive (the
    points would not span the covariance).
    """
    lam = alpha**2 * (n + kappa) - n
    if not n + lam > 0:
        raise ConfigError(f"estimator.ukf_kappa: n + kappa must be positive for the "
                          f"{n} estimated states, not {n + kappa:g}")
    wm = np.full(2 * n + 1, 1.0 / (2 * (n + lam)))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1.0 - alpha**2 + beta
    return wm, wc, float(np.sqrt(n + lam))


def chol_psd(P, n: int, rel: float = 1e-13):
    """Lower Cholesky factor ``L`` (``L L^T = P``) of a symmetric positive
    semi-definite CasADi matrix: a pivot at most ``rel`` times its diagonal entry (a
    singular direction) gives a zero column instead of a division by zero."""
    L = ca.SX(n, n)
    for j in range(n):
        d = P[j, j]
        for k in range(j):
            d -= L[j, k] ** 2
        ok = d > rel * ca.fabs(P[j, j])
        s = ca.if_else(ok, ca.sqrt(ca.fmax(d, 0)), 0)
        L[j, j] = s
        for i in range(j + 1, n):
            v = P[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = ca.if_else(ok, v / ca.if_else(ok, s, 1), 0)
    return L


def _points(z, P, n, c):
    L = chol_psd(P, n)
    return [z] + [z + c * L[:, i] for i in range(n)] + [z - c * L[:, i] for i in range(n)]


def ukf_functions(F: ca.Function, h: ca.Function, est, position=None, angles=(),
                  alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0) -> UKFFunctions:
    """Build the UKF's predict and update Functions once (arguments as
    :func:`obsanalysis.runtime.ekf.ekf_functions`, with the sigma points' ``alpha``,
    ``beta``, ``kappa``)."""
    nx, nu, npar = F.size1_in(0), F.size1_in(1), F.size1_in(2)
    est = tuple(est)
    pos_in_z = tuple(est.index(i) for i in (est if position is None else position))
    other = tuple(i for i in range(nx) if i not in est)
    ne, ny = len(est), h.size1_out(0)
    ang = tuple(sorted(set(int(a) for a in angles)))
    for i in ang:
        if not 0 <= i < ny:
            raise ValueError(f"angle row {i} is not a row of h (0..{ny - 1})")
    wm, wc, c = sigma_weights(ne, alpha, beta, kappa)
    z, xo = ca.SX.sym("z", ne), ca.SX.sym("xo", nx - ne)
    u, p = ca.SX.sym("u", nu), ca.SX.sym("p", npar)
    P = ca.SX.sym("P", ne, ne)
    Q, R = ca.SX.sym("Q", ne, ne), ca.SX.sym("R", ny, ny)

    chi = _points(z, P, ne, c)
    prop = [F(_assemble(nx, est, other, s, xo), u, p)[list(est)] for s in chi]
    zn = sum(w * v for w, v in zip(wm, prop))
    Pn = sum(w * (v - zn) @ (v - zn).T for w, v in zip(wc, prop)) + Q
    predict = ca.Function("ukf_predict", [z, P, xo, u, p, Q], [zn, (Pn + Pn.T) / 2],
                          ["z", "P", "xo", "u", "p", "Q"], ["z_pred", "P_pred"])

    y = ca.SX.sym("y", ny)
    chi = _points(z, P, ne, c)
    Y = [h(_assemble(nx, est, other, s, xo), p) for s in chi]

    def dev(a, b):  # a - b with the angle rows wrapped
        d = a - b
        for i in ang:
            d[i] = wrap(d[i])
        return d

    yhat = Y[0] + sum(w * dev(v, Y[0]) for w, v in zip(wm, Y))
    dY = [dev(v, yhat) for v in Y]
    S = sum(w * d @ d.T for w, d in zip(wc, dY)) + R
    C = sum(w * (s - z) @ d.T for w, s, d in zip(wc, chi, dY))
    K = C @ ca.inv(S) if ny > 1 else C / S
    innov = dev(y, yhat)
    Pu = P - K @ S @ K.T
    update = ca.Function("ukf_update", [z, P, xo, y, p, R],
                         [z + K @ innov, (Pu + Pu.T) / 2, innov, S, yhat],
                         ["z", "P", "xo", "y", "p", "R"],
                         ["z_upd", "P_upd", "innovation", "S", "y_pred"])
    return UKFFunctions(predict, update, est, other, pos_in_z, ang, (wm, wc, c))


class UKF(EKF):
    """A running UKF: the EKF's interface (:class:`~obsanalysis.runtime.ekf.EKF`), with
    the update's predicted measurement (the sigma-point mean) kept in :attr:`y_pred`."""

    kind = "ukf"

    def __init__(self, fns: UKFFunctions, z0, P0, Q, R):
        super().__init__(fns, z0, P0, Q, R)
        self.y_pred = None

    def update(self, xo, y, p):
        """Fold in measurement ``y``; returns (innovation, S)."""
        z, P, nu, S, yp = self._update(self.z, self.P, xo, y, p, self.R)
        self.z, self.P, self.y_pred = z.ravel(), P, yp.ravel()
        return nu.ravel(), S
