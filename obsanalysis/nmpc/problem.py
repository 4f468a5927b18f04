"""Problem (4) of the paper, stated once: stage cost, dynamics step, augmentation, bounds,
and the one parameter layout every transcription and solver uses.

    min_U  sum_{k=1..N} alpha ||tau_e(x_k)||^2 + (1 - alpha) O(x_k, u_{k-1})      (4)
    s.t.   x_k = F(x_{k-1}, u_{k-1}, p_{k-1})          (code-generated RK4 of f, eq. 5)
           u_min <= u_k <= u_max,   du_lo dt <= u_k - u_{k-1} <= du_max dt   (u_{-1}: applied input)

O is O1 = -C^-1 or O2 = -det(O_p)^2 (eq. 14, from the closed forms of eq. 16 and 13),
O3 = Tr(P) with the EKF covariance propagated along the plan, or O4 = -lambda_min of the
position's observability Gramian (single shooting only).

O1 here is eq. (16) with ``|det O_p|`` smoothed to ``sqrt(det^2 + DET_EPS^2)`` (and
``Gamma`` to ``sqrt(Gamma^2 + GAMMA_EPS^2)``): ``fabs`` has no derivative at
``det = 0``, which is where every run starts (at rest), and a Newton-type solver sees no
effect of turning there. The reported metrics (``ModelFunctions.metrics``) stay exact.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..codegen import ModelFunctions
from ..runtime.ekf import EKFFunctions, pack, unpack

GRAMIAN_EPS = 1e-12
"""Added under the square root of :func:`lambda_min_2x2` (smooth where W has equal
eigenvalues, e.g. W = 0 at the start of the horizon)."""

DET_EPS = 1e-3
"""Smoothing of ``|det O_p|`` in O1 (m^2/s): ``sqrt(det^2 + DET_EPS^2)``. Changes O1 by at
most ``DET_EPS / ||O_p||_F^2`` (at ``det = 0``; 4e-5 at the unicycle's start) and by
``DET_EPS^2 / (2 |det|)`` relative elsewhere."""

GAMMA_EPS = 1e-6
"""Smoothing of ``Gamma = sqrt(Gamma^2)`` in O1 (eq. 16), zero where O_p has equal
singular values."""

METRICS = ("O1", "O2", "O3", "O4")
STAGE_METRICS = ("O1", "O2")
"""Metrics whose stage term depends on ``(x_k, u_{k-1})`` alone (no state along the plan)."""


def lambda_min_2x2(W):
    """Smallest eigenvalue of a symmetric 2 x 2 matrix W, in closed form:
    ``(a + c)/2 - sqrt(((a - c)/2)^2 + b^2)`` with ``W = [[a, b], [b, c]]``."""
    a, b, c = W[0, 0], W[0, 1], W[1, 1]
    return (a + c) / 2 - ca.sqrt(((a - c) / 2) ** 2 + b**2 + GRAMIAN_EPS)


def gramian_step(W, h, xn, p, x0, position, R):
    """One stage of the position's observability Gramian along a single-shooting plan:
    ``W + G^T R^-1 G`` with ``G = d h(x_k) / d x_0`` restricted to the position columns
    (``H_k Phi_k`` by the chain rule through the plan; O4, E-optimal design as in
    Salaris et al., ICRA 2017)."""
    G = ca.jacobian(h(xn, p), x0)[:, list(position)]
    return W + G.T @ ca.solve(ca.DM(np.atleast_2d(R)), G)


def weighted_cost(alpha, x, position, O):
    """The stage cost of problem (4): ``alpha ||tau_e(x)||^2 + (1 - alpha) O``."""
    i, j = position
    return alpha * (x[i] ** 2 + x[j] ** 2) + (1 - alpha) * O


def smooth_O1(Op):
    """``O1 = -C^-1`` of eq. (16), ``-2 |det| / (||X||^2 + ||V||^2 + Gamma)``, with ``|det|``
    and ``Gamma`` smoothed (:data:`DET_EPS`, :data:`GAMMA_EPS`)."""
    x, y, vx, vy = Op[0, 0], Op[0, 1], Op[1, 0], Op[1, 1]
    det = x * vy - y * vx
    gamma_sq = (x**2 + y**2 - vx**2 - vy**2) ** 2 + 4 * (x * vx + y * vy) ** 2
    return -2 * ca.sqrt(det**2 + DET_EPS**2) / (
        x**2 + y**2 + vx**2 + vy**2 + ca.sqrt(gamma_sq + GAMMA_EPS**2))


def planned_covariance(ekf: EKFFunctions, x, xn, P, u, p, Q, R):
    """O3's covariance one stage along the plan: EKF predict from ``x``, then the range
    update at the predicted ``xn`` with the predicted Jacobian (no measurement needed)."""
    est, other = list(ekf.est), list(ekf.other)
    _, P = ekf.predict(x[est], P, x[other], u, p, Q)
    Rm = np.atleast_2d(R)
    _, P, _, _ = ekf.update(xn[est], P, xn[other], ca.DM.zeros(Rm.shape[0]), p, Rm)
    return P


@dataclass(frozen=True)
class Layout:
    """The NLP parameter vector of problem (4): ``(x0, u_prev, alpha, vec(p_stage)[, vec(P0)])``.

    ``p_stage`` is ``(np, N)`` (model parameters per stage, column-major: stage after
    stage); ``P0`` (O3) the filter's current ``ne x ne`` covariance. Every transcription
    and solver packs and unpacks through this one object.
    """

    nx: int
    nu: int
    np: int
    N: int
    covariance: bool
    ne: int = 2  # size of the filter's state (obsanalysis.runtime.sensors)
    fields: tuple = field(init=False)

    def __post_init__(self):
        sizes = [("x0", self.nx), ("u_prev", self.nu), ("alpha", 1),
                 ("p_stage", self.np * self.N)]
        if self.covariance:
            sizes.append(("P0", self.ne * self.ne))
        out, start = [], 0
        for name, n in sizes:
            out.append((name, slice(start, start + n)))
            start += n
        object.__setattr__(self, "fields", tuple(out))

    @property
    def size(self) -> int:
        return self.fields[-1][1].stop

    def slice(self, name: str) -> slice:
        return dict(self.fields)[name]

    def pack(self, x0, u_prev, alpha, p_stage, P0=None) -> np.ndarray:
        """The numeric parameter vector (``p_stage`` as ``(np, N)``)."""
        parts = [np.asarray(x0, float).ravel(), np.asarray(u_prev, float).ravel(),
                 [float(alpha)], np.asarray(p_stage, float).reshape(self.np, self.N).T.ravel()]
        if self.covariance:
            parts.append(np.asarray(P0, float).T.ravel())
        return np.concatenate(parts)

    def unpack(self, p) -> dict:
        """Named pieces of a parameter vector (numeric or CasADi): ``x0``, ``u_prev``,
        ``alpha``, ``p_stage`` as ``(np, N)`` and, with a covariance, ``P0`` (ne x ne)."""
        out = {name: p[s] for name, s in self.fields}
        if isinstance(p, np.ndarray):
            out["alpha"] = float(out["alpha"][0])
            out["p_stage"] = out["p_stage"].reshape(self.N, self.np).T
            if self.covariance:
                out["P0"] = out["P0"].reshape(self.ne, self.ne).T
        else:
            out["p_stage"] = ca.reshape(out["p_stage"], self.np, self.N)
            if self.covariance:
                out["P0"] = ca.reshape(out["P0"], self.ne, self.ne)
        return out

    def symbols(self):
        """``(p, pieces)``: an SX parameter vector and :meth:`unpack` of it."""
        p = ca.SX.sym("p", self.size)
        return p, self.unpack(p)


@dataclass
class Problem:
    """Problem (4) for one model, metric, horizon and bound structure.

    Parameters
    ----------
    F : casadi.Function
        The prediction step ``F(x, u, p) -> x_next``.
    mf : ModelFunctions
        The model's functions (``Op``, ``O2``, position indices).
    metric : str
        ``"O1"``, ``"O2"``, ``"O3"`` or ``"O4"``.
    N : int
        Horizon in control steps.
    du : numpy.ndarray
        Rate bound per step, ``du_max * dt`` (the upper one: ``u_k - u_{k-1} <= du``).
    ekf, Q, R
        Filter functions and noise covariances (O3: the planned covariance; O4: ``R``).
    h : casadi.Function, optional
        The range measurement (O4).
    du_lo : numpy.ndarray, optional
        The lower rate bound per step (``u_k - u_{k-1} >= du_lo``, at most 0); ``-du`` if
        None (symmetric rate bounds).
    """

    F: ca.Function
    mf: ModelFunctions
    metric: str
    N: int
    du: np.ndarray
    ekf: EKFFunctions | None = None
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    h: ca.Function | None = None
    du_lo: np.ndarray | None = None

    def __post_init__(self):
        mf = self.mf
        if self.du_lo is None:
            self.du_lo = -np.asarray(self.du, float)
        self.nx, self.nu, self.np = mf.nx, mf.nu, mf.np
        o3 = self.metric == "O3"
        self.ne = len(self.ekf.est) if o3 else 0
        self.layout = Layout(mf.nx, mf.nu, mf.np, self.N, o3, self.ne if o3 else 2)
        self.nP = self.ekf.n_packed if o3 else 0  # the upper triangle of P
        self.ns = self.nx + self.nu + self.nP

    def stage_metric(self, x, u, p):
        """O1 (smoothed, :func:`smooth_O1`) or O2 at ``(x_k, u_{k-1})`` (eq. 14)."""
        if self.metric == "O1":
            return smooth_O1(self.mf.Op(x, u, p))
        return self.mf.O2(x, u, p)

    def stage_cost(self) -> ca.Function:
        """``l(x, u, p, alpha)`` of problem (4) for the stage metrics O1 and O2."""
        mf = self.mf
        x, u = ca.SX.sym("x", mf.nx), ca.SX.sym("u", mf.nu)
        p, a = ca.SX.sym("p", mf.np), ca.SX.sym("alpha")
        return ca.Function("stage_cost", [x, u, p, a],
                           [weighted_cost(a, x, mf.position, self.stage_metric(x, u, p))])

    # -- the augmented stage state s_k = (x_k, u_{k-1}[, P_k]) -----------------------------

    def augmented(self) -> tuple[ca.Function, ca.Function]:
        """``phi(s, u, p) -> s_next`` and ``L(s, p, alpha)``: the dynamics and stage cost on
        ``s_k = (x_k, u_{k-1}[, P_k])`` (P as its upper triangle,
        :func:`~obsanalysis.runtime.ekf.pack`),
        so that
        the rate bounds and the cost depend on one stage only."""
        nx, nu = self.nx, self.nu
        s, u, p = ca.SX.sym("s", self.ns), ca.SX.sym("u", nu), ca.SX.sym("p", self.np)
        x = s[:nx]
        xn = self.F(x, u, p)
        parts = [xn, u]
        if self.metric == "O3":
            P = self.covariance_of(s)
            P = planned_covariance(self.ekf, x, xn, P, u, p, self.Q, self.R)
            parts.append(pack(P))
            O = self.ekf.position_trace(self.covariance_of(s))
        else:
            O = self.stage_metric(x, s[nx:nx + nu], p)
        alpha = ca.SX.sym("alpha")
        phi = ca.Function("phi", [s, u, p], [ca.vertcat(*parts)])
        L = ca.Function("L", [s, p, alpha], [weighted_cost(alpha, x, self.mf.position, O)])
        return phi, L

    def covariance_of(self, s):
        """The symmetric ``ne x ne`` covariance carried in an augmented state."""
        return unpack(s[self.nx + self.nu:], self.ne)

    def initial_stage(self, p: np.ndarray) -> np.ndarray:
        """``s_0`` from a numeric parameter vector (the covariance symmetrised)."""
        v = self.layout.unpack(np.asarray(p, float).ravel())
        parts = [v["x0"], v["u_prev"]]
        if self.nP:
            parts.append(pack(v["P0"]))
        return np.concatenate(parts)
