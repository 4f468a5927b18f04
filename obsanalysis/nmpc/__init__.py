"""The NMPC of problem (4), built once per (model, metric) and warm-started every step.

Read in this order:

``problem``
    problem (4) once: stage cost, dynamics, the (x, u_prev[, P]) augmentation, the
    parameter layout (pack/unpack)
``transcriptions``
    single shooting (the canonical NLP in U) and stage-ordered multiple shooting
``derivatives``
    stage-assembled gradients, Jacobians and Hessians; the Hessian convexification of
    the SQP
``cache``
    the compile cache (keyed, sealed, rebuilt when damaged, pruned)
``solvers/``
    one module per solver: ``ipopt``, ``fatrop``, ``sqp``
``presets``
    the ``solver = "..."`` names and what ``"auto"`` picks
``controller``
    :class:`NMPC`: warm start and the ordered attempts (primary solver, IPOPT, shifted
    plan)
``watchdog``, ``isolated``
    the solve guards: a time limit on every solve (a watchdog thread), and a solver run
    in a child process that is killed past ``solver_timeout``
"""

from .cache import cache_dir, compiled_functions, compiled_nlp, library_intact
from .controller import NMPC, SHIFTED_PLAN, SolveResult
from .derivatives import DERIVATIVE_BOUND, GaussNewton, _finite, _fold, gauss_newton
from .problem import Layout, Problem, lambda_min_2x2

__all__ = ["NMPC", "SHIFTED_PLAN", "SolveResult", "Layout", "Problem", "cache_dir",
           "compiled_functions", "compiled_nlp", "library_intact", "gauss_newton",
           "GaussNewton", "lambda_min_2x2", "DERIVATIVE_BOUND", "_finite", "_fold"]
