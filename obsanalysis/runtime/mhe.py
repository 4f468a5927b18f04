"""Moving-horizon estimation on the EKF's sub-state ``z = x[est]``, arrival cost from an EKF.

At step ``k`` the window holds the last ``L = min(k + 1, W)`` measurements ``y_s .. y_k``
(``s = k - L + 1``). With the process noise factored as ``Q = G G^T`` (``G``: the
eigenvectors of ``Q`` with a positive eigenvalue, scaled by its square root, so a state
without process noise follows the model exactly), the unknowns are the first node and
the normalised noises, ``theta = (z_s, omega_s .. omega_{k-1})``, and the nodes follow by
single shooting: ::

    z_{j+1} = F(z_j, x_o,j, u_j, p_j)[est] + G omega_j

The estimate minimises the least-squares cost ::

    V(theta) = |P_s^-1/2 (z_s - zbar_s)|^2 + sum_j |omega_j|^2
               + sum_{j=s..k} |R^-1/2 wrap(y_j - h(z_j, x_o,j))|^2

whose arrival term ``(zbar_s, P_s)`` is the prediction of an EKF run alongside on the same
measurements (its prior at step ``s``, before it folds in ``y_s``: the do-mpc request,
"arrival cost from an EKF"). That EKF is restarted from the MHE's estimate and covariance
after every converged solve, so its prediction ``zbar_{k+1} = F(z_k)``,
``P_{k+1} = A P_k A^T + Q`` is linearised along the MHE's estimates rather than its own
(the filtering update of the arrival cost, Rao, Rawlings and Lee 2001): an EKF left to
run on its own would hand its divergence to the MHE through the arrival term (measured:
on the unicycle's O3 seed that diverges, the MHE with an independent EKF's arrival cost
diverged with it). On a linear Gaussian model ``V`` is the negative
log-posterior of ``z_s .. z_k`` given ``y_s .. y_k`` and the Kalman filter's prior at
``s``, so the MHE's ``z_k`` is the Kalman filter's estimate and its covariance

    P_k = D (J^T J)^-1 D^T,     J = dr/dtheta,   D = dz_k/dtheta

the Kalman filter's ``P_k|k``, to round-off (tests/test_estimators.py); on a nonlinear
model ``P_k`` is the Gauss-Newton (Laplace) covariance of the estimate: the "covariance"
the records, the NEES and the NMPC's O3 use (``J^T J``, not the exact Hessian: positive
semi-definite everywhere).

Solvers (``[estimator] mhe_solver``): ``newton`` (default) runs Newton steps
``d = -H^-1 J^T r`` on the exact Hessian ``H`` of ``V / 2`` where it is positive definite
and Gauss-Newton steps (``H ~ J^T J``) where it is not, ``theta <- theta + t d`` with a
backtracking (Armijo) step ``t``, on one CasADi Function of ``(r, J, H, z_k, D)`` and one
of ``V`` per window length (the full window's generated as C, compiled and cached like the
NMPC's, :func:`obsanalysis.nmpc.cache.compiled_functions`), until the step's squared
length in posterior standard deviations, ``d^T J^T J d``, is at most ``mhe_tol`` (1e-6: a
thousandth of a standard deviation). Where the cost is not smooth the line search finds no
descent and the step falls back to the EKF: on the unicycle, at the steps where the
tracker passes within about one range-noise std of the target (the range's cone at 0;
measured: every fallback of a 60 s O3 run at a true range below 0.11 m). Gauss-Newton
alone converges only linearly where the window's residuals are large against its
curvature (a range-only window along the unobservable direction:
measured, 20 steps did not suffice at some unicycle steps); Newton's converges in 2-5.
``ipopt`` solves ``min V / 2`` with CasADi's ``nlpsol``. Either is
warm-started from the previous window (its first node moved one step along the window's
own trajectory, its noises shifted, a zero noise appended) and bounded by
``mhe_max_iter`` iterations and ``mhe_time_limit`` seconds. A solve that does not
converge within its bounds, or returns anything not finite, is a failure: the step uses
the EKF's estimate and covariance instead, and the failure is counted
(:attr:`MHE.stats`, the run summary's ``estimator``).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .ekf import EKF, EKFFunctions, _assemble, healthy, wrap
from .fastcall import FastFunction

EIG_FLOOR = 1e-12
"""Eigenvalues of the arrival covariance below this fraction of its largest are raised to
it: a singular ``P_s`` becomes a very stiff (not an infinite) arrival weight."""


def inv_sqrt(M: np.ndarray) -> np.ndarray:
    """A symmetric ``W`` with ``W^T W = M^-1`` (eigenvalues floored at :data:`EIG_FLOOR`
    of the largest, so a singular ``M`` gives a finite, stiff weight)."""
    M = 0.5 * (np.asarray(M, float) + np.asarray(M, float).T)
    lam, V = np.linalg.eigh(M)
    top = max(float(lam.max()), np.finfo(float).tiny)
    lam = np.maximum(lam, EIG_FLOOR * top)
    return (V / np.sqrt(lam)) @ V.T


def noise_factor(Q: np.ndarray, rel: float = 1e-14) -> np.ndarray:
    """``G`` (``ne x nw``) with ``G G^T = Q`` over the eigenvalues of ``Q`` above ``rel``
    times the largest (``nw = 0`` for ``Q = 0``)."""
    Q = 0.5 * (np.asarray(Q, float) + np.asarray(Q, float).T)
    lam, V = np.linalg.eigh(Q)
    keep = lam > rel * max(float(lam.max()), 0.0) if lam.size and lam.max() > 0 else \
        np.zeros(lam.size, bool)
    return V[:, keep] * np.sqrt(lam[keep])


@dataclass
class MHEFunctions:
    """The window's residual Functions, built per window length on first use.

    ``window(L)`` gives ``full(theta, zbar, Wa, G, Xo, U, Pp, Pm, Y, Wr) -> (r, J, H, z_k,
    D, Z)`` (``H`` the exact Hessian of ``|r|^2 / 2``) and ``cost(...) -> |r|^2``: ``theta``
    as in the module docstring, ``Wa`` / ``Wr`` the
    arrival / measurement weights (``W^T W = P^-1``, ``R^-1``), ``Xo`` (``n_o x L``) the
    measured other states, ``U`` (``nu x L-1``) the inputs, ``Pp`` (``np x L-1``) the
    prediction parameters, ``Pm`` (``np x L``) the measurement parameters, ``Y``
    (``ny x L``) the measurements; ``Z`` (``ne x L``) the nodes.
    """

    F: ca.Function
    h: ca.Function
    est: tuple
    other: tuple
    position: tuple
    angles: tuple
    nw: int
    _built: dict = field(default_factory=dict)
    _compiled: dict = field(default_factory=dict)

    def _build(self, L: int):
        F, h, est, other = self.F, self.h, list(self.est), list(self.other)
        nx, nu, npar = F.size1_in(0), F.size1_in(1), F.size1_in(2)
        ne, ny, nw = len(est), h.size1_out(0), self.nw
        theta = ca.SX.sym("theta", ne + (L - 1) * nw)
        zbar, Wa = ca.SX.sym("zbar", ne), ca.SX.sym("Wa", ne, ne)
        G = ca.SX.sym("G", ne, nw)
        Xo, U = ca.SX.sym("Xo", nx - ne, L), ca.SX.sym("U", nu, L - 1)
        Pp, Pm = ca.SX.sym("Pp", npar, L - 1), ca.SX.sym("Pm", npar, L)
        Y, Wr = ca.SX.sym("Y", ny, L), ca.SX.sym("Wr", ny, ny)
        z = theta[:ne]
        res, nodes = [Wa @ (z - zbar)], []
        for j in range(L):
            nodes.append(z)
            d = Y[:, j] - h(_assemble(nx, est, other, z, Xo[:, j]), Pm[:, j])
            for i in self.angles:
                d[i] = wrap(d[i])
            res.append(Wr @ d)
            if j < L - 1:
                om = theta[ne + j * nw: ne + (j + 1) * nw]
                res.append(om)
                z = F(_assemble(nx, est, other, z, Xo[:, j]), U[:, j], Pp[:, j])[est] + G @ om
        r = ca.vertcat(*res)
        args = [theta, zbar, Wa, G, Xo, U, Pp, Pm, Y, Wr]
        names = ["theta", "zbar", "Wa", "G", "Xo", "U", "Pp", "Pm", "Y", "Wr"]
        zk = nodes[-1]
        # dense outputs: FastFunction's buffered call (a sparse one converts every call);
        # with the exact Hessian of |r|^2 / 2 (Newton's step) in the same call
        full = ca.Function(f"mhe_window_{L}", args,
                           [r, ca.densify(ca.jacobian(r, theta)),
                            ca.densify(ca.hessian(0.5 * ca.sumsqr(r), theta)[0]), zk,
                            ca.densify(ca.jacobian(zk, theta)), ca.horzcat(*nodes)],
                           names, ["r", "J", "H", "z", "D", "Z"])
        cost = ca.Function(f"mhe_cost_{L}", args, [ca.sumsqr(r)], names, ["f"])  # line search
        return full, cost, theta, args, r

    def window(self, L: int):
        """``(full, cost, nlp parts)`` of window length ``L`` (built once)."""
        if L not in self._built:
            self._built[L] = self._build(L)
        return self._built[L]

    def compiled(self, L: int):
        """``(full, cost)`` of window length ``L`` generated as C, compiled and cached on
        disk (:func:`obsanalysis.nmpc.cache.compiled_functions`, as the NMPC's), or the
        interpreted Functions when there is no C compiler."""
        if L not in self._compiled:
            from ..nmpc.cache import compiled_functions

            full, cost, *_ = self.window(L)
            ext = compiled_functions([full, cost])
            self._compiled[L] = (full, cost) if ext is None else \
                (ext[full.name()], ext[cost.name()])
        return self._compiled[L]


def mhe_functions(F: ca.Function, h: ca.Function, est, Q, position=None,
                  angles=()) -> MHEFunctions:
    """The MHE's Functions (built lazily per window length) for the layout of
    :func:`obsanalysis.runtime.ekf.ekf_functions` and process noise ``Q`` (its rank
    fixes the number of noise unknowns per step)."""
    nx = F.size1_in(0)
    est = tuple(est)
    pos = tuple(est.index(i) for i in (est if position is None else position))
    other = tuple(i for i in range(nx) if i not in est)
    ny = h.size1_out(0)
    ang = tuple(sorted(set(int(a) for a in angles)))
    for i in ang:
        if not 0 <= i < ny:
            raise ValueError(f"angle row {i} is not a row of h (0..{ny - 1})")
    return MHEFunctions(F, h, est, other, pos, ang, noise_factor(Q).shape[1])


STATUSES = ("converged", "iteration_limit", "time_limit", "no_descent", "not_finite",
            "solver_failed")
"""Outcome of one MHE solve; every one but ``converged`` falls back to the EKF."""


class MHE:
    """A running MHE with the EKF's interface (``update``, ``predict``, ``z``, ``P``,
    ``healthy``) and an EKF beside it (:attr:`ekf`) for the arrival cost and fallback.

    Parameters
    ----------
    fns : MHEFunctions
    ekf_fns : EKFFunctions
        The EKF run alongside (the same layout).
    z0, P0, Q, R : array_like
        Initial estimate and covariance, process and measurement noise (as the EKF's).
    window : int
        ``W``, measurements in the window.
    solver : {"newton", "ipopt"}
    max_iter, tol, time_limit :
        Bounds of each solve: iterations, the last step's ``d^T J^T J d`` (Gauss-Newton) or
        IPOPT's ``tol``,
        seconds.
    """

    kind = "mhe"

    def __init__(self, fns: MHEFunctions, ekf_fns: EKFFunctions, z0, P0, Q, R, window=10,
                 solver="newton", max_iter=20, tol=1e-6, time_limit=1.0):
        self.fns, self.W = fns, int(window)
        self.ekf = EKF(ekf_fns, z0, P0, Q, R)
        self._predict, self._update = FastFunction(ekf_fns.predict), FastFunction(ekf_fns.update)
        self.z = np.asarray(z0, float).copy()
        self.P = np.asarray(P0, float).copy()
        self.Q, self.R = np.asarray(Q, float), np.atleast_2d(np.asarray(R, float))
        self.G = noise_factor(self.Q)
        self.Wr = inv_sqrt(self.R)
        self.solver, self.max_iter, self.tol, self.time_limit = solver, max_iter, tol, time_limit
        self._meas = deque(maxlen=self.W)    # (xo, y, p, zbar, Pbar) per measurement
        self._trans = deque(maxlen=max(self.W - 1, 1))  # (u, p) between measurements
        self._theta, self._Z = None, None
        self._fast: dict = {}
        self._nlp: dict = {}
        self.status = None
        self.stats = {s: 0 for s in STATUSES} | {"iterations": 0, "solves": 0}

    # -- the filter interface --------------------------------------------------------
    def predict(self, xo, u, p):
        """Move the estimate one step (the MHE's own prediction, ``A P A^T + Q``, is what
        the next step's innovation is measured against) and the EKF beside it."""
        self.ekf.predict(xo, u, p)
        self._trans.append((np.asarray(u, float).copy(), np.asarray(p, float).copy()))
        z, P = self._predict(self.z, self.P, xo, u, p, self.Q)
        self.z, self.P = z.ravel(), P

    def update(self, xo, y, p):
        """Fold in measurement ``y``: solve the window; returns the innovation of the
        MHE's prediction and its covariance ``S``."""
        _, _, nu, S = self._update(self.z, self.P, xo, y, p, self.R)
        zbar, Pbar = self.ekf.z.copy(), self.ekf.P.copy()  # the EKF's prior at this step
        self.ekf.update(xo, y, p)
        if len(self._meas) == self.W:  # the oldest measurement leaves the window
            self._shift()
        self._meas.append((np.asarray(xo, float).copy(), np.asarray(y, float).copy(),
                           np.asarray(p, float).copy(), zbar, Pbar))
        L = len(self._meas)
        if len(self._trans) > L - 1:
            self._trans.popleft()
        self._solve(L)
        return nu.ravel(), S

    @property
    def healthy(self) -> bool:
        """Finite estimate and a positive-definite covariance."""
        return healthy(self.z, self.P)

    # -- the window ------------------------------------------------------------------
    def _shift(self):
        """Warm start of the window that drops its first measurement: the first node
        moves one step along the previous solution's trajectory, the noises shift."""
        if self._theta is not None and self._Z is not None and self._Z.shape[1] > 1:
            ne, nw = len(self.fns.est), self.fns.nw
            th = self._theta
            self._theta = np.concatenate([self._Z[:, 1], th[ne + nw:]])
        else:
            self._theta = None

    def _args(self, L: int):
        meas, trans = list(self._meas), list(self._trans)[-(L - 1):] if L > 1 else []
        zbar, Pbar = meas[0][3], meas[0][4]
        Xo = np.column_stack([m[0] for m in meas]) if meas[0][0].size else \
            np.zeros((0, L))
        Y = np.column_stack([m[1] for m in meas])
        Pm = np.column_stack([m[2] for m in meas])
        nu_, npar = self.fns.F.size1_in(1), self.fns.F.size1_in(2)
        U = np.column_stack([t[0] for t in trans]) if trans else np.zeros((nu_, 0))
        Pp = np.column_stack([t[1] for t in trans]) if trans else np.zeros((npar, 0))
        return [zbar, inv_sqrt(Pbar), self.G, Xo, U, Pp, Pm, Y, self.Wr]

    def _start(self, L: int) -> np.ndarray:
        ne, nw = len(self.fns.est), self.fns.nw
        n = ne + (L - 1) * nw
        th = self._theta
        if th is None or th.size > n:
            th = np.concatenate([self._meas[0][3], np.zeros(n - ne)])
        return np.concatenate([th, np.zeros(n - th.size)])  # a new zero noise at the end

    def _solve(self, L: int):
        self._eval(L)  # built once per window length, outside the time bound
        if self.solver == "ipopt":
            self._ipopt_solver(L)
        t0 = time.perf_counter()
        args = self._args(L)
        theta = self._start(L)
        out = None
        try:
            if self.solver == "ipopt":
                status, theta, it = self._ipopt(L, theta, args)
                out = self._fast[L](theta, *args) if status == "converged" else None
            else:
                status, theta, it, out = self._newton(L, theta, args, t0)
        except (RuntimeError, np.linalg.LinAlgError):
            status, it, out = "solver_failed", 0, None
        if status == "converged":
            _, J, _, zk, D, Z = out
            Pk = D @ np.linalg.solve(J.T @ J, D.T)  # Gauss-Newton (Laplace) covariance
            Pk = 0.5 * (Pk + Pk.T)
            if not (np.all(np.isfinite(zk)) and np.all(np.isfinite(Pk))):
                status = "not_finite"
        self.status = status
        self.stats[status] += 1
        self.stats["solves"] += 1
        self.stats["iterations"] += int(it)
        if status == "converged":
            self.z, self.P, self._theta, self._Z = zk.ravel(), Pk, theta, Z
            # the EKF beside goes on from this estimate: its next prediction is the arrival
            # prior of the window that starts there (the filtering update of the arrival cost)
            self.ekf.z, self.ekf.P = self.z.copy(), self.P.copy()
        else:  # the EKF's estimate; the next window starts from it again
            self.z, self.P, self._theta, self._Z = self.ekf.z.copy(), self.ekf.P.copy(), \
                None, None

    def _eval(self, L: int) -> FastFunction:
        if L not in self._fast:
            # the steady window (L = W) is compiled; the first W - 1 steps are interpreted
            full, cost = self.fns.compiled(L) if L == self.W else self.fns.window(L)[:2]
            self._fast[L] = FastFunction(full)
            self._fast[-L] = FastFunction(cost)
        return self._fast[L]

    def _newton(self, L, theta, args, t0):
        """Newton steps on the exact Hessian where it is positive definite, Gauss-Newton
        steps (``J^T J``) where it is not, each with an Armijo backtracking step;
        ``(status, theta, iterations, full(theta))``."""
        full, cost = self._fast[L], self._fast[-L]
        full.bind(*args)
        cost.bind(*args)
        for it in range(1, self.max_iter + 1):
            out = full.first(theta)
            r, J, H = out[0].ravel(), out[1], out[2]
            if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
                return "not_finite", theta, it, None
            g, JJ = J.T @ r, J.T @ J
            try:
                d = -np.linalg.solve(H, g)
                np.linalg.cholesky(H)
            except np.linalg.LinAlgError:
                d = -np.linalg.solve(JJ, g)
            if d @ JJ @ d <= self.tol:  # the step in posterior standard deviations, squared
                return "converged", theta, it, out
            f0, t, slope = r @ r, 1.0, 2.0 * (g @ d)
            if not slope < 0:  # not a descent direction (cannot happen with JJ)
                d = -np.linalg.solve(JJ, g)
                slope = 2.0 * (g @ d)
            while True:
                fc = float(cost.first(theta + t * d)[0][0, 0])
                if np.isfinite(fc) and fc <= f0 + 1e-4 * t * slope:
                    break
                t *= 0.5
                if t < 1e-6:
                    return ("no_descent" if np.isfinite(fc) else "not_finite"), theta, it, None
            theta = theta + t * d
            if time.perf_counter() - t0 > self.time_limit:
                return "time_limit", theta, it, None
        return "iteration_limit", theta, self.max_iter, None

    def _ipopt_solver(self, L: int):
        """The ``nlpsol`` IPOPT solver of window length ``L`` (built once)."""
        if L not in self._nlp:
            _, _, th, sym, r = self.fns.window(L)
            pars = ca.vertcat(*[ca.vec(a) for a in sym[1:]])
            self._nlp[L] = ca.nlpsol(f"mhe_ipopt_{L}", "ipopt",
                                     {"x": th, "p": pars, "f": 0.5 * ca.sumsqr(r)},
                                     {"print_time": False, "ipopt.print_level": 0,
                                      "ipopt.sb": "yes", "ipopt.max_iter": self.max_iter,
                                      "ipopt.tol": self.tol,
                                      "ipopt.max_wall_time": self.time_limit,
                                      "ipopt.hessian_approximation": "exact"})
        return self._nlp[L]

    def _ipopt(self, L, theta, args):
        """IPOPT through ``nlpsol`` on ``min |r|^2 / 2``; ``(status, theta, iterations)``."""
        solver = self._ipopt_solver(L)
        p = np.concatenate([np.ravel(a, order="F") for a in args])
        sol = solver(x0=theta, p=p)
        st = solver.stats()
        it = int(st.get("iter_count", 0))
        if st.get("success"):
            return "converged", np.asarray(sol["x"], float).ravel(), it
        rs = str(st.get("return_status", ""))
        status = "time_limit" if "Time" in rs or "CPU" in rs else \
            "iteration_limit" if "Iterations" in rs else "solver_failed"
        return status, theta, it

    def record(self) -> dict:
        """What a run's summary keeps of this MHE (``estimator``): the solves, their
        outcomes and the EKF fallbacks."""
        s, n = self.stats, max(self.stats["solves"], 1)
        fallbacks = s["solves"] - s["converged"]
        return {"window": self.W, "solver": self.solver, "solves": s["solves"],
                "converged": s["converged"], "fallbacks": fallbacks,
                "fallback_fraction": fallbacks / n,
                "outcomes": {k: s[k] for k in STATUSES},
                "mean_iterations": s["iterations"] / n}
