"""IPOPT on the single-shooting NLP: the robust reference, and its stage-assembled variant.

``make``: IPOPT with CasADi's exact Hessian of the whole rollout, warm-started from the
shifted previous plan and multipliers (``warm_start_init_point``).
``make_stages``: the same NLP and options with the gradient and the exact Hessian supplied
through ``nlpsol``'s ``grad_f`` and ``hess_lag`` options, assembled by
:func:`~obsanalysis.nmpc.derivatives.gauss_newton` (``exact=True``) from per-stage
functions compiled to C and cached. It equals CasADi's Hessian to rounding (tested), so
the iterates are the same; for the 18-state fish the whole-rollout Hessian cannot be
compiled (40-60 MB of C) while these pieces compile in under a minute. O1 and O2 only.
"""

from __future__ import annotations

import casadi as ca

from ..derivatives import gauss_newton
from ..problem import Problem


def options(max_iter: int, tol: float, time_limit: float | None = None) -> dict:
    """``nlpsol`` options of the IPOPT solvers (``time_limit``: IPOPT's ``max_wall_time``,
    checked every iteration)."""
    opts = {
        "expand": True, "print_time": False, "error_on_fail": False, "calc_lam_p": False,
        # a trial point where the rollout is NaN is rejected by the line search (a solve
        # that fails is counted): no CasADi warning on stderr each time
        "show_eval_warnings": False,
        "ipopt": {"print_level": 0, "sb": "yes", "max_iter": int(max_iter), "tol": tol,
                  "warm_start_init_point": "yes", "mu_init": 1e-3,
                  "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6},
    }
    if time_limit is not None:
        opts["ipopt"]["max_wall_time"] = float(time_limit)
    return opts


def make(nlp: dict, opts: dict) -> ca.Function:
    """The robust single-shooting IPOPT solver."""
    return ca.nlpsol("nmpc", "ipopt", nlp, opts)


def make_stages(pb: Problem, nlp: dict, opts: dict) -> tuple[ca.Function, bool]:
    """IPOPT with the stage-assembled exact Hessian; ``(solver, compiled)``."""
    gn = gauss_newton(pb.F, pb.stage_cost(), pb.N, compile_stages=True, exact=True)
    return (ca.nlpsol("nmpc_stages", "ipopt", nlp,
                      dict(opts, grad_f=gn.grad_f, hess_lag=gn.hess_lag)), gn.compiled)


def primary(name: str, build) -> tuple[ca.Function, bool]:
    """``"ipopt-stages"`` as a primary solver (:func:`obsanalysis.nmpc.solvers.primary`)."""
    return make_stages(build.problem, build.nlp, build.ipopt_options)
