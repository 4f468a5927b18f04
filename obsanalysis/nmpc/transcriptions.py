"""Transcriptions of problem (4) (:mod:`.problem`) into NLPs.

:func:`single_shooting`
    The decision vector is the input plan ``U = (u_0, ..., u_{N-1})``; the states are the
    rollout of ``F``. Constraints: the rate bounds ``u_k - u_{k-1}`` (linear in U); the
    input bounds are bounds on U. Parameters: the :class:`~.problem.Layout` vector. This
    is the canonical form: every solver is called with its arguments.
:class:`MultipleShooting`
    Stage-ordered: ``w = (s_0, u_0, s_1, u_1, ..., s_{N-1}, u_{N-1}, s_N)`` with the
    augmented stage state ``s_k = (x_k, u_{k-1}[, P_k])``; per stage the gap
    ``s_{k+1} - phi(s_k, u_k, p_k) = 0`` and the rate bound ``u_k - u_{k-1}``. ``s_0`` is
    fixed through its bounds (what FATROP's structure detection needs).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .problem import Problem, planned_covariance, tracking_term, weighted_cost


def _rollout(pb: Problem, U, v):
    """Per stage ``k`` of the rollout from ``x0``: ``(x_{k+1}, u_k, O_k)``, the metric as
    problem (4) takes it (O3 the planned covariance's trace, O4 the Gramian's)."""
    x, P, W = v["x0"], (v["P0"] if pb.metric == "O3" else None), None
    for k in range(pb.N):
        uk, pk = U[:, k], v["p_stage"][:, k]
        xn = pb.F(x, uk, pk)
        if pb.metric == "O3":
            P = planned_covariance(pb.ekf, x, xn, P, uk, pk, pb.Q, pb.R)
            O = pb.ekf.position_trace(P)  # of the position block
        elif pb.metric == "O4":  # -lambda_min of the position information up to stage k
            W, O = pb.gramian_metric(W, xn, pk, x0=v["x0"], J0=v.get("J0"))
        else:
            O = pb.stage_metric(xn, uk, pk)
        x = xn
        yield x, uk, O


def single_shooting(pb: Problem) -> dict:
    """Problem (4) in U only: ``{"x", "p", "f", "g"}`` as SX for ``nlpsol``."""
    U = ca.SX.sym("U", pb.nu, pb.N)
    p, v = pb.layout.symbols()
    cost, x = 0, v["x0"]
    for x, uk, O in _rollout(pb, U, v):
        cost = cost + weighted_cost(v["alpha"], x, pb.mf.position, O) + pb.extra(x, uk)
    if pb.costs is not None and pb.costs.terminal > 0:
        i, j = pb.mf.position[:2]
        cost = cost + pb.costs.terminal * (x[i] ** 2 + x[j] ** 2)
    g = ca.vec(ca.horzcat(U[:, 0] - v["u_prev"], U[:, 1:] - U[:, :-1]))
    return {"x": ca.vec(U), "p": p, "f": cost, "g": g}


def cost_terms(pb: Problem) -> ca.Function:
    """``(U, p) -> (T, O)``: the two terms of problem (4)'s cost over a plan, the tracking
    ``sum_k ||tau_e(x_k)||^2`` and the metric ``sum_k O_k``, in one rollout (the weights
    in ``p`` are not read; the stage and terminal costs are left out).

    Where both are finite, each is bit for bit the cost of :func:`single_shooting` without
    those costs at the weights ``(1, 0)`` and ``(0, 1)``: ``1 T_k + 0 O_k`` is ``T_k``.
    """
    U = ca.SX.sym("U", pb.nu, pb.N)
    p, v = pb.layout.symbols()
    T = O_sum = 0
    for x, _, O in _rollout(pb, U, v):
        T, O_sum = T + tracking_term(x, pb.mf.position), O_sum + O
    return ca.Function("cost_terms", [ca.vec(U), p], [T, O_sum])


class MultipleShooting:
    """The stage-ordered NLP of problem (4) and the maps from the single-shooting arguments.

    Attributes
    ----------
    nlp : dict
        ``{"x": w, "p": layout vector, "f", "g"}`` (SX).
    phi, stage_cost : casadi.Function
        :meth:`Problem.augmented`.
    equality : list of bool
        Per constraint: a gap (True) or a rate bound (False).
    iu, ig_rate : numpy.ndarray
        Indices of the inputs in ``w`` and of the rate constraints in ``g``.
    """

    def __init__(self, pb: Problem):
        self.pb = pb
        nx, nu, ns, N = pb.nx, pb.nu, pb.ns, pb.N
        self.nx, self.nu, self.ns, self.N = nx, nu, ns, N
        self.phi, self.stage_cost = pb.augmented()
        p, v = pb.layout.symbols()
        Pm, alpha = v["p_stage"], v["alpha"]
        S = [ca.SX.sym(f"s{k}", ns) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", nu) for k in range(N)]
        w, g, cost = [S[0]], [], 0
        for k in range(N):
            w += [U[k], S[k + 1]]
            g += [S[k + 1] - self.phi(S[k], U[k], Pm[:, k]), U[k] - S[k][nx:nx + nu]]
            cost = cost + self.stage_cost(S[k + 1], Pm[:, k], alpha)
        self.nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}
        self.equality = ([True] * ns + [False] * nu) * N
        # the initial guess: inputs rolled out from s_0 (one call per cold solve)
        s0, Uin = ca.SX.sym("s0", ns), ca.SX.sym("U", nu, N)
        Pr = ca.SX.sym("p_stage", pb.np, N)
        sk, ws = s0, [s0]
        for k in range(N):
            sk = self.phi(sk, Uin[:, k], Pr[:, k])
            ws += [Uin[:, k], sk]
        self.rollout = ca.Function("rollout", [s0, Uin, Pr], [ca.vertcat(*ws)])
        self.stride = st = ns + nu
        self.nw = (N + 1) * ns + N * nu
        self.iu = np.concatenate([k * st + ns + np.arange(nu) for k in range(N)])
        self.ig_rate = self.iu.copy()  # g has the same stage layout as w
        self.lbg = np.tile(np.concatenate([np.zeros(ns), pb.du_lo]), N)
        self.ubg = np.tile(np.concatenate([np.zeros(ns), pb.du]), N)

    def shift(self, a: np.ndarray) -> np.ndarray:
        """Shift a stage-ordered vector by one stage (the last stage repeated)."""
        st, N = self.stride, self.N
        head, tail = a[: N * st], a[N * st:]
        m = head.reshape(N, st)
        return np.concatenate([np.vstack([m[1:], m[-1:]]).ravel(), tail])

    def arguments(self, x0, p, lbx, ubx, warm=None) -> dict:
        """The stage-ordered solver arguments for single-shooting ones.

        ``warm``: ``(w, lam_x, lam_g)`` of the previous solve (shifted by one stage, ``s_0``
        the new state, the inputs the caller's guess), or ``None`` (the input guess rolled
        out from ``s_0``).
        """
        p = np.asarray(p, float).ravel()
        s0 = self.pb.initial_stage(p)
        U = np.asarray(x0, float)
        if warm is None:
            pm = self.pb.layout.unpack(p)["p_stage"]
            w0 = np.asarray(self.rollout(s0, U.reshape(self.N, self.nu).T, pm)).ravel()
        else:
            w0 = self.shift(warm[0])
            w0[: self.ns] = s0
            w0[self.iu] = U
        lbw, ubw = np.full(self.nw, -np.inf), np.full(self.nw, np.inf)
        lbw[: self.ns] = ubw[: self.ns] = s0
        lbw[self.iu], ubw[self.iu] = np.asarray(lbx, float), np.asarray(ubx, float)
        args = {"x0": w0, "p": p, "lbx": lbw, "ubx": ubw, "lbg": self.lbg, "ubg": self.ubg}
        if warm is not None:
            args["lam_x0"], args["lam_g0"] = self.shift(warm[1]), self.shift(warm[2])
        return args
