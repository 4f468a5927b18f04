"""The NMPC of problem (4), built once per (model, metric) and warm-started every step.

    min_U  sum_{k=1..N} alpha ||tau_e(x_k)||^2 + (1 - alpha) O(x_k, u_{k-1})
    s.t.   x_k = F(x_{k-1}, u_{k-1}, p_{k-1})          (code-generated RK4 of f)
           u_min <= u_k <= u_max,   |u_k - u_{k-1}| <= du_max dt   (u_{-1}: applied input)

O is O1 = -C^-1 or O2 = -det(O_p)^2 from the closed forms (eq. 14), or O3 = Tr(P) with the
EKF covariance propagated along the plan (predict + range update with the predicted
Jacobian). Alpha, the initial state, the previous input, the per-stage model parameters
(target velocity) and, for O3, the current covariance are NLP parameters, so one solver
serves the whole run and every alpha.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .codegen import ModelFunctions
from .ekf import EKFFunctions


@dataclass
class SolveResult:
    """One NMPC solve: the input to apply, the plan, and how the solver fared."""

    u: np.ndarray
    plan: np.ndarray
    ok: bool
    iterations: int
    solve_ms: float
    status: str


class NMPC:
    """Problem (4) as a CasADi NLP with parameters; :meth:`solve` per control step."""

    def __init__(self, F: ca.Function, mf: ModelFunctions, metric: str, N: int, dt: float,
                 u_lo, u_hi, du_max, ekf: EKFFunctions | None = None, Q=None, R=None,
                 max_iter: int = 100, tol: float = 1e-6):
        nx, nu, npar = mf.nx, mf.nu, mf.np
        self.nx, self.nu, self.np, self.N, self.dt = nx, nu, npar, N, dt
        self.metric = metric
        self.u_lo, self.u_hi = np.asarray(u_lo, float), np.asarray(u_hi, float)
        self.du = np.asarray(du_max, float) * dt
        i, j = mf.position

        U = ca.SX.sym("U", nu, N)
        x0, up, alpha = ca.SX.sym("x0", nx), ca.SX.sym("u_prev", nu), ca.SX.sym("alpha")
        Pm = ca.SX.sym("p_stage", npar, N)
        params = [x0, up, alpha, ca.vec(Pm)]
        if metric == "O3":
            ne = len(ekf.est)
            P0 = ca.SX.sym("P0", ne, ne)
            params.append(ca.vec(P0))
            P = P0
            Rm = np.atleast_2d(R)
        cost, x = 0, x0
        for k in range(N):
            uk, pk = U[:, k], Pm[:, k]
            if metric == "O3":
                xo = x[list(ekf.other)]
                _, P = ekf.predict(x[list(ekf.est)], P, xo, uk, pk, Q)
            x = F(x, uk, pk)
            if metric == "O3":
                xo = x[list(ekf.other)]
                _, P, _, _ = ekf.update(x[list(ekf.est)], P, xo, ca.DM.zeros(Rm.shape[0]), pk, Rm)
                O = ca.trace(P)
            elif metric == "O1":
                O = mf.O1(x, uk, pk)
            else:
                O = mf.O2(x, uk, pk)
            cost = cost + alpha * (x[i] ** 2 + x[j] ** 2) + (1 - alpha) * O
        g = ca.vec(ca.horzcat(U[:, 0] - up, U[:, 1:] - U[:, :-1]))
        nlp = {"x": ca.vec(U), "p": ca.vertcat(*params), "f": cost, "g": g}
        opts = {
            "expand": True, "print_time": False, "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": int(max_iter), "tol": tol,
                      "warm_start_init_point": "yes", "mu_init": 1e-3,
                      "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6},
        }
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self.lbx = np.tile(self.u_lo, N)
        self.ubx = np.tile(self.u_hi, N)
        self.lbg = np.tile(-self.du, N)
        self.ubg = np.tile(self.du, N)
        self._plan = None
        self._lam_x = np.zeros(nu * N)
        self._lam_g = np.zeros(nu * N)

    def reset(self):
        """Forget the warm start (a new run begins)."""
        self._plan = None
        self._lam_x[:] = 0
        self._lam_g[:] = 0

    def _shift(self, a: np.ndarray) -> np.ndarray:
        m = a.reshape(self.N, self.nu)
        return np.vstack([m[1:], m[-1:]]).ravel()

    def feasible_fallback(self, u_prev) -> np.ndarray:
        """The shifted previous plan clipped to the bounds and rate bounds, stage by stage."""
        plan = (self._shift(self._plan) if self._plan is not None
                else np.tile(u_prev, self.N)).reshape(self.N, self.nu)
        prev = np.asarray(u_prev, float)
        for k in range(self.N):
            lo, hi = self.lbx[: self.nu], self.ubx[: self.nu]
            plan[k] = np.clip(np.clip(plan[k], prev - self.du, prev + self.du), lo, hi)
            prev = plan[k]
        return plan

    def solve(self, x0, u_prev, alpha: float, p_stage, P0=None, u_lo=None,
              u_hi=None) -> SolveResult:
        """Solve from state ``x0`` with the applied input ``u_prev``; never raises on failure.

        ``p_stage`` is ``(np, N)``: model parameters per stage (the target velocity).
        ``u_lo``/``u_hi`` tighten the input bounds for this solve (e.g. a depth supervisor).
        """
        u_prev = np.asarray(u_prev, float)
        lo = self.u_lo if u_lo is None else np.maximum(self.u_lo, u_lo)
        hi = self.u_hi if u_hi is None else np.minimum(self.u_hi, u_hi)
        # never tighter than what the rate bounds let the first input reach (feasibility)
        lo, hi = np.minimum(lo, u_prev + self.du), np.maximum(hi, u_prev - self.du)
        self.lbx, self.ubx = np.tile(lo, self.N), np.tile(hi, self.N)
        if self._plan is None:
            guess = np.tile(np.clip(u_prev, lo, hi), self.N)
        else:
            guess = np.clip(self._shift(self._plan), self.lbx, self.ubx)
        pvals = [np.asarray(x0, float), u_prev, [alpha], np.asarray(p_stage, float).T.ravel()]
        if self.metric == "O3":
            pvals.append(np.asarray(P0, float).T.ravel())
        t0 = time.perf_counter()
        try:
            sol = self.solver(x0=guess, p=np.concatenate(pvals), lbx=self.lbx, ubx=self.ubx,
                              lbg=self.lbg, ubg=self.ubg, lam_x0=self._shift(self._lam_x),
                              lam_g0=self._shift(self._lam_g))
            stats = self.solver.stats()
            ok, status = bool(stats.get("success")), str(stats.get("return_status"))
            iters = int(stats.get("iter_count", 0))
            w = np.asarray(sol["x"]).ravel()
            ok = ok and bool(np.all(np.isfinite(w)))
        except RuntimeError as e:  # CasADi raises on evaluation errors (NaN in the model)
            ok, status, iters, w = False, f"exception: {e}", 0, None
        ms = (time.perf_counter() - t0) * 1e3
        if ok:
            self._plan = w
            self._lam_x = np.asarray(sol["lam_x"]).ravel()
            self._lam_g = np.asarray(sol["lam_g"]).ravel()
            plan = w.reshape(self.N, self.nu)
        else:
            plan = self.feasible_fallback(u_prev)
            self._plan = plan.ravel()
            self._lam_x[:] = 0
            self._lam_g[:] = 0
        return SolveResult(u=plan[0].copy(), plan=plan, ok=ok, iterations=iters, solve_ms=ms,
                           status=status)
