"""What the compiled SQP (``sqp``) settles itself instead of handing it to IPOPT (0.9.0).

* A QP solution on a bound: DAQP at its default primal tolerance (1e-6) returned it up to
  1e-6 outside the bound, every step afresh, and the SQP, which accepts iterates only
  within ``VIOL_TOL`` (1e-9), ran all its steps unaccepted: on the unicycle's O1 at alpha 0
  (seed 0) step 19 went to IPOPT that way. With ``QP_PRIMAL_TOL`` every step of that run
  is the SQP's own.
* The attempts: the fish's ``sqp-stages`` is resumed before IPOPT, as ``sqp`` is.
"""

from __future__ import annotations

import numpy as np

from obsanalysis.nmpc.controller import NMPC, RESUMED
from obsanalysis.nmpc.solvers import sqp as S
from obsanalysis.runtime.closed_loop import simulate
from obsanalysis.study.sweep import sweep_configs


def test_a_plan_on_a_bound_is_accepted_without_ipopt():
    c = sweep_configs("unicycle", "static", "O1", [0.0], 1, {}, duration=8.0)[0]
    summary, arrays = simulate(c)
    ran = summary["solver"]["ran"]
    assert ran == {"sqp": c.steps}, ran
    # every accepted iterate keeps the input bounds within the SQP's own tolerance
    lo, hi, u = arrays["u_lo"], arrays["u_hi"], arrays["u"]
    assert np.all(u >= lo - 10 * S.VIOL_TOL) and np.all(u <= hi + 10 * S.VIOL_TOL)


def test_the_qp_tolerance_is_below_the_sqps_feasibility_test():
    assert S.SQP_LOOP["qp_primal_tol"] < S.VIOL_TOL


class _Fake:
    """An NMPC with only what :meth:`NMPC.attempts` reads."""

    def __init__(self, name, solver, ipopt):
        self.solver_name, self.solver, self.ipopt = name, solver, ipopt
        self._ipopt_cell, self._make_ipopt = [ipopt], None
        self.on_ipopt = solver is ipopt


def test_both_compiled_sqps_are_resumed_before_ipopt():
    sqp = object.__new__(S.SQPSolver)  # no library: attempts() only looks at the type
    for name in ("sqp", "sqp-stages"):
        names = [n for n, _ in NMPC.attempts(_Fake(name, sqp, "IPOPT"))]
        assert names == [name, RESUMED, "ipopt"]
    names = [n for n, _ in NMPC.attempts(_Fake("fatrop", "FATROP", "IPOPT"))]
    assert names == ["fatrop", "ipopt"]
