"""FATROP on the stage-ordered NLP (:class:`~obsanalysis.nmpc.transcriptions.MultipleShooting`).

FATROP's Riccati-based interior point exploits the stage structure (``structure_detection
= "auto"``; the gap rows read ``s_{k+1} - phi(s_k, u_k)``). The initial guess is the
previous solution (states and inputs) shifted by one stage with ``s_0`` the new state (the
first solve rolls the input guess out); the multipliers are the shifted previous ones.

Two ways to get the NLP's derivatives:

``staged=False``
    CasADi's, of the expanded NLP; with ``compile_nlp`` the NLP functions are compiled to
    C once and cached (:func:`~obsanalysis.nmpc.cache.compiled_nlp`; interpreted without a
    C compiler). For small models.
``staged=True`` (``"fatrop-stages"``, needs a C compiler)
    :func:`~obsanalysis.nmpc.derivatives.staged_nlp_library`: the constraint Jacobian and
    Lagrangian Hessian assembled from per-stage functions, compiled with
    :data:`~obsanalysis.nmpc.derivatives.STAGED_FLAGS`; constant parameters folded in.
    Every derivative entry is finite (FATROP 1.1.8 raises its inertia regularisation
    without limit on a NaN and never returns). With ``timeout`` each solve runs in a child
    process killed past that many seconds (:mod:`obsanalysis.nmpc.isolated`; the transfer
    to the child and back costs time every step, so it is off by default).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ...errors import ConfigError
from ..cache import compiled_nlp
from ..derivatives import _fold, staged_nlp_library
from ..isolated import IsolatedSolver
from ..transcriptions import MultipleShooting

STAGED_MU_INIT = 1e-5
"""FATROP's initial barrier parameter with ``staged``: the warm start is the shifted
previous solution, already close to the new one, so a small barrier parameter saves
iterations (on the fish: fewer FATROP iterations a step at 1e-5 than at 1e-3 or 1e-4)."""


class FatropSolver:
    """FATROP behind the single-shooting interface (see :mod:`obsanalysis.nmpc.solvers`)."""

    def __init__(self, ms: MultipleShooting, max_iter: int, tol: float, *, staged=False,
                 compile_nlp=False, fixed_p=None, timeout=None, ipopt: dict | None = None):
        """``ipopt``: the robust IPOPT's ``nlpsol`` options (:func:`.ipopt.options`)
        instead of FATROP, on the same stage-ordered NLP (the IPOPT retry of long
        horizons, :mod:`obsanalysis.nmpc.presets`; its build is linear in the stages)."""
        self.ms = ms
        mu_init = STAGED_MU_INIT if staged else 1e-3
        opts = {"expand": True, "print_time": False, "error_on_fail": False,
                "show_eval_warnings": False,  # NaN trial points: rejected, counted
                "calc_lam_p": False,  # unused; computing it costs a third of a solve
                "structure_detection": "auto", "equality": ms.equality,
                "fatrop": {"print_level": 0, "max_iter": int(max_iter), "tol": tol,
                           "mu_init": mu_init, "bound_push": 1e-6}}
        plugin = "fatrop"
        if ipopt is not None:
            plugin, staged, compile_nlp, timeout = "ipopt", False, False, None
            opts = dict(ipopt)
        self.compiled, self.isolated = False, None
        nlp = ms.nlp
        if staged:
            phi, L = ms.phi, ms.stage_cost
            if fixed_p is not None:  # fold the constant parameters into the stage functions
                phi, L = _fold(phi, 2, fixed_p), _fold(L, 1, fixed_p)
            pb = ms.pb
            so = staged_nlp_library(phi, L, pb.N, pb.nx, pb.nu, pb.np)
            if so is None:
                raise ConfigError("the stage-assembled FATROP NLP needs a C compiler")
            lib_opts = {k: v for k, v in opts.items() if k != "expand"}
            # trial points where the RK4 step overflows are rejected by FATROP's line
            # search (a solve that fails goes to IPOPT and is counted): no warning each
            lib_opts["show_eval_warnings"] = False
            self._make = ("nmpc_fatrop_staged", "fatrop", str(so), lib_opts)
            solver = ca.nlpsol(*self._make)
            self.compiled = True
            if timeout is not None:
                self.isolated = IsolatedSolver(*self._make, timeout)
        else:
            self._make = (f"nmpc_{plugin}_ms", plugin, nlp, opts)
            solver = ca.nlpsol(*self._make)
            if compile_nlp:
                so = compiled_nlp(solver)
                if so is not None:
                    self._make = ("nmpc_fatrop_c", "fatrop", str(so),
                                  {k: v for k, v in opts.items() if k != "expand"})
                    solver = ca.nlpsol(*self._make)
                    self.compiled = True
        self.solver = solver if self.isolated is None else self.isolated
        # finite gradient and constraint Jacobian at the start (the solver's own functions)
        wv, pv = ca.MX.sym("w", nlp["x"].numel()), ca.MX.sym("p", nlp["p"].numel())
        jac = solver.get_function("nlp_jac_g")(wv, pv)[1]
        grad = solver.get_function("nlp_grad_f")(wv, pv)
        grad = grad[-1] if isinstance(grad, (tuple, list)) else grad  # IPOPT's: (f, grad)
        self.check = ca.Function("check", [wv, pv], [ca.sum1(grad) + ca.sum1(ca.sum2(jac))])
        self._stats: dict = {}
        self.forget()

    def forget(self):
        """Drop the warm start (a new run, or the previous step failed)."""
        self._warm = None

    def renew(self):
        """A new run: no warm start and a new FATROP instance (its memory carries state
        from one solve to the next: a run must not depend on the runs before it)."""
        self.forget()
        if self.isolated is None:
            self.solver = ca.nlpsol(*self._make)

    def stats(self) -> dict:
        return self._stats

    def __call__(self, *, x0, p, lbx, ubx, lbg=None, ubg=None, lam_x0=None, lam_g0=None):
        ms = self.ms
        args = ms.arguments(x0, p, lbx, ubx, self._warm)
        self._stats = {"success": False, "iter_count": 0,
                       "return_status": "not started: non-finite start"}
        # FATROP must never start where the functions or their derivatives are not finite
        # (it does not recover from that); IPOPT does, so such a start goes to IPOPT.
        if not (np.all(np.isfinite(args["x0"]))
                and np.isfinite(float(self.check(args["x0"], args["p"])))):
            self.forget()
            raise RuntimeError(self._stats["return_status"])
        try:
            sol = self.solver(**args)
        except RuntimeError:
            self.forget()
            raise
        st = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        ok = bool(st.get("success")) and bool(np.all(np.isfinite(w)))
        self._stats = {"success": ok, "return_status": str(st.get("return_status")),
                       "iter_count": int(st.get("iter_count", 0))}
        if not ok:
            self.forget()
            return {"x": w[ms.iu], "lam_x": np.zeros(ms.iu.size),
                    "lam_g": np.zeros(ms.iu.size)}
        lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
        self._warm = (w, lam_x, lam_g)
        return {"x": w[ms.iu], "lam_x": lam_x[ms.iu], "lam_g": lam_g[ms.ig_rate]}


def primary(name: str, build) -> tuple[FatropSolver, bool]:
    """``"fatrop"`` or ``"fatrop-stages"`` (``staged``) as a primary solver
    (:func:`obsanalysis.nmpc.solvers.primary`); ``"auto"`` compiles the NLP of the
    unstaged one."""
    fs = FatropSolver(MultipleShooting(build.problem), build.max_iter, build.tol,
                      staged=name == "fatrop-stages", compile_nlp=build.auto,
                      fixed_p=build.fixed_p, timeout=build.timeout)
    return fs, fs.compiled
