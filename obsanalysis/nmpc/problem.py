"""Problem (4) of the paper, stated once: stage cost, dynamics step, augmentation, bounds,
and the one parameter layout every transcription and solver uses::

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


def gramian_step(W, h, xn, p, x0, columns, R):
    """One stage of the observability Gramian along a single-shooting plan:
    ``W + G^T R^-1 G`` with ``G = d h(x_k) / d x_0`` restricted to ``columns`` (the
    position, or every estimated state; ``H_k Phi_k`` by the chain rule through the plan;
    O4, E-optimal design as in Salaris et al., ICRA 2017)."""
    G = ca.jacobian(h(xn, p), x0)[:, list(columns)]
    return W + G.T @ ca.solve(ca.DM(np.atleast_2d(R)), G)


def weighted_cost(alpha, x, position, O):
    """The stage cost of problem (4): ``alpha ||tau_e(x)||^2 + (1 - alpha) O``.

    With a 2-vector ``alpha = (w_T, w_O)`` (a normalised cost, :class:`Layout` ``na = 2``)
    the weights are given: ``w_T ||tau_e(x)||^2 + w_O O``, where the controller sets
    ``w_T = alpha / s_T`` and ``w_O = (1 - alpha) / s_O`` with the scales of the first
    plan (:func:`obsanalysis.nmpc.controller.NMPC.normalisation`).
    """
    if alpha.numel() == 2:
        return alpha[0] * tracking_term(x, position) + alpha[1] * O
    return alpha * tracking_term(x, position) + (1 - alpha) * O


def tracking_term(x, position):
    """``||tau_e(x)||^2``: the squared planar distance to the target of problem (4)."""
    i, j = position
    return x[i] ** 2 + x[j] ** 2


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
class StageCosts:
    """What problem (4) gains for a vehicle of one's own: soft state limits, a keep-out
    distance, an input-effort weight and a terminal weight.

    The limits are soft: a violation ``v = max(0, g(x))`` of ``g(x) <= 0`` costs
    ``rho (v + v^2)`` at every stage (an exact penalty for ``rho`` above the constraint's
    multiplier, so a plan always exists and the constraint holds where it can), with the
    ``max`` smoothed as ``(g + sqrt(g^2 + eps^2)) / 2`` (:data:`PENALTY_EPS`) for the
    Newton-type solvers. It enters every transcription through the stage cost, so every
    solver enforces it.

    Attributes
    ----------
    limits : tuple of (int, float or None, float or None)
        ``(state index, lower, upper)``; None: no bound on that side.
    min_range : float
        Keep-out distance to the target (m): ``||tau_e|| >= min_range``; 0: none.
    effort : float
        Weight of ``||u_k||^2`` in every stage.
    terminal : float
        Weight of the last stage's ``||tau_e(x_N)||^2`` (single shooting).
    rho : float
        Penalty weight of a unit violation.
    """

    limits: tuple = ()
    min_range: float = 0.0
    effort: float = 0.0
    terminal: float = 0.0
    rho: float = 1e4

    @property
    def active(self) -> bool:
        return bool(self.limits or self.min_range > 0 or self.effort > 0 or self.terminal > 0)

    def violations(self, x, position):
        """``g(x)`` of every constraint, ``g <= 0`` when it holds (SX or numpy rows)."""
        out = []
        for i, lo, hi in self.limits:
            if lo is not None:
                out.append(lo - x[i])
            if hi is not None:
                out.append(x[i] - hi)
        if self.min_range > 0:
            i, j = position[:2]
            out.append(self.min_range - (x[i] ** 2 + x[j] ** 2 + 1e-12) ** 0.5)
        return out

    def stage(self, x, u, position):
        """The penalty of the violations at ``x`` plus the input effort of ``u``."""
        cost = 0
        for g in self.violations(x, position):
            v = (g + ca.sqrt(g**2 + PENALTY_EPS**2)) / 2
            cost = cost + self.rho * (v + v**2)
        if self.effort > 0:
            cost = cost + self.effort * ca.sumsqr(u)
        return cost


PENALTY_EPS = 1e-4
"""Smoothing of ``max(0, g)`` in the penalty of :class:`StageCosts` (its value at g = 0 is
``eps / 2``: a plan that keeps every limit pays at most ``rho eps`` a stage)."""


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
    na: int = 1  # 1: alpha; 2: the weights (w_T, w_O) of a normalised cost
    nj: int = 0  # O4 with a prior: the prior information J0 (nj x nj)
    fields: tuple = field(init=False)

    def __post_init__(self):
        sizes = [("x0", self.nx), ("u_prev", self.nu), ("alpha", self.na),
                 ("p_stage", self.np * self.N)]
        if self.covariance:
            sizes.append(("P0", self.ne * self.ne))
        if self.nj:
            sizes.append(("J0", self.nj * self.nj))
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

    def pack(self, x0, u_prev, alpha, p_stage, P0=None, J0=None) -> np.ndarray:
        """The numeric parameter vector (``p_stage`` as ``(np, N)``; ``alpha`` a float, or
        the pair of weights when ``na = 2``)."""
        a = np.asarray(alpha, float).ravel()
        if a.size != self.na:
            raise ValueError(f"alpha needs {self.na} entries here, not {a.size}")
        parts = [np.asarray(x0, float).ravel(), np.asarray(u_prev, float).ravel(),
                 a, np.asarray(p_stage, float).reshape(self.np, self.N).T.ravel()]
        if self.covariance:
            parts.append(np.asarray(P0, float).T.ravel())
        if self.nj:
            parts.append(np.asarray(J0, float).T.ravel())
        return np.concatenate(parts)

    def unpack(self, p) -> dict:
        """Named pieces of a parameter vector (numeric or CasADi): ``x0``, ``u_prev``,
        ``alpha``, ``p_stage`` as ``(np, N)`` and, with a covariance, ``P0`` (ne x ne)."""
        out = {name: p[s] for name, s in self.fields}
        if isinstance(p, np.ndarray):
            if self.na == 1:
                out["alpha"] = float(out["alpha"][0])
            out["p_stage"] = out["p_stage"].reshape(self.N, self.np).T
            if self.covariance:
                out["P0"] = out["P0"].reshape(self.ne, self.ne).T
            if self.nj:
                out["J0"] = out["J0"].reshape(self.nj, self.nj).T
        else:
            out["p_stage"] = ca.reshape(out["p_stage"], self.np, self.N)
            if self.covariance:
                out["P0"] = ca.reshape(out["P0"], self.ne, self.ne)
            if self.nj:
                out["J0"] = ca.reshape(out["J0"], self.nj, self.nj)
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
        The fused measurements (O4).
    info : casadi.Function, optional
        ``metric_form = "information"``: the position information's metrics
        ``info(x, u, p) -> [O1, O2, ...]`` (:func:`~obsanalysis.nmpc.information.
        information_metrics`), which O1 and O2 then use; O4 then takes its Gramian over
        every estimated state and the Schur complement onto the position. None: the
        paper's O_p.
    normalised : bool
        The cost's weights are parameters (``Layout.na = 2``), set per run from the first
        plan's scales (``[nmpc] normalise``).
    prior : {"none", "filter"}
        O4: the Gramian starts from zero over the plan (``"none"``), or from the filter's
        current information (``"filter"``: O4 with memory, the parameter ``J0``).
    du_lo : numpy.ndarray, optional
        The lower rate bound per step (``u_k - u_{k-1} >= du_lo``, at most 0); ``-du`` if
        None (symmetric rate bounds).
    step : tuple, optional
        ``(F_dt, dt)``: ``F`` with the step length as its last parameter and that length
        (``F_dt(x, u, [p; dt]) = F(x, u, p)``): the stage Hessian is then compiled once
        for every ``dt`` (:func:`~.solvers.sqp.make_stages`).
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
    info: ca.Function | None = None
    normalised: bool = False
    prior: str = "none"
    costs: StageCosts | None = None
    du_lo: np.ndarray | None = None
    step: tuple | None = None

    def extra(self, x, u):
        """The state limits' penalty at ``x_k`` and the effort of ``u_{k-1}`` (0 without
        :class:`StageCosts`)."""
        if self.costs is None or not self.costs.active:
            return 0
        return self.costs.stage(x, u, self.mf.position)

    def __post_init__(self):
        mf = self.mf
        if self.du_lo is None:
            self.du_lo = -np.asarray(self.du, float)
        self.nx, self.nu, self.np = mf.nx, mf.nu, mf.np
        o3 = self.metric == "O3"
        self.ne = len(self.ekf.est) if o3 else 0
        nj = 0
        if self.metric == "O4" and self.prior == "filter":
            nj = len(self.ekf.est) if self.info is not None else 2
        self.layout = Layout(mf.nx, mf.nu, mf.np, self.N, o3, self.ne if o3 else 2,
                             na=2 if self.normalised else 1, nj=nj)
        self.nP = self.ekf.n_packed if o3 else 0  # the upper triangle of P
        self.ns = self.nx + self.nu + self.nP

    def stage_metric(self, x, u, p):
        """O1 (smoothed, :func:`smooth_O1`) or O2 at ``(x_k, u_{k-1})`` (eq. 14); of the
        position information from every fused output with ``info``."""
        if self.info is not None:
            return self.info(x, u, p)[0 if self.metric == "O1" else 1]
        if self.metric == "O1":
            return smooth_O1(self.mf.Op(x, u, p))
        return self.mf.O2(x, u, p)

    def gramian_metric(self, W, xn, p, x0, J0=None):
        """O4 one stage on: ``(W, O)`` with ``W`` the Gramian so far (None at the start)
        and ``O = -lambda_min`` of the position information (E-optimal design).

        The paper's form (``info`` None) takes the Gramian of the position columns and
        ``J0`` (2 x 2) the inverse of the filter's position covariance; the information
        form takes every estimated state's columns, ``J0 = P^-1`` over them, and the
        Schur complement onto the position (:mod:`~obsanalysis.nmpc.information`).
        """
        from .information import schur

        if self.info is None:
            if W is None:
                W = J0 if J0 is not None else ca.SX.zeros(2, 2)
            W = gramian_step(W, self.h, xn, p, x0, self.mf.position, self.R)
            return W, -lambda_min_2x2(W)
        est, ipos = list(self.ekf.est), list(self.ekf.position)[:2]
        if W is None:
            W = J0 if J0 is not None else ca.SX.zeros(len(est), len(est))
        W = gramian_step(W, self.h, xn, p, x0, est, self.R)
        rest = [i for i in range(len(est)) if i not in ipos]
        return W, -lambda_min_2x2(schur(W, ipos, rest))

    def stage_cost(self) -> ca.Function:
        """``l(x, u, p, alpha)`` of problem (4) for the stage metrics O1 and O2."""
        mf = self.mf
        x, u = ca.SX.sym("x", mf.nx), ca.SX.sym("u", mf.nu)
        p, a = ca.SX.sym("p", mf.np), ca.SX.sym("alpha", self.layout.na)
        return ca.Function("stage_cost", [x, u, p, a],
                           [weighted_cost(a, x, mf.position, self.stage_metric(x, u, p))
                            + self.extra(x, u)])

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
        alpha = ca.SX.sym("alpha", self.layout.na)
        phi = ca.Function("phi", [s, u, p], [ca.vertcat(*parts)])
        L = ca.Function("L", [s, p, alpha], [weighted_cost(alpha, x, self.mf.position, O)
                                             + self.extra(x, s[nx:nx + nu])])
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
