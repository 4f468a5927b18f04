"""Discretisation shared by the plant and the prediction model: fixed-step RK4.

Inputs are held constant over a control step (zero-order hold), as in the NMPC.
"""

from __future__ import annotations

import casadi as ca

from ..errors import ConfigError


def rk4_step(f: ca.Function, dt: float, substeps: int = 1, name: str = "F") -> ca.Function:
    """``F(x, u, p) -> x_next``: ``substeps`` classical RK4 steps of length ``dt/substeps``.

    Parameters
    ----------
    f : casadi.Function
        Continuous dynamics ``f(x, u, p) -> xdot``.
    dt : float
        Control step in seconds (> 0).
    substeps : int
        RK4 sub-steps per control step (>= 1).
    """
    if not dt > 0:
        raise ConfigError(f"step must be positive, not {dt}")
    if int(substeps) != substeps or substeps < 1:
        raise ConfigError(f"substeps must be a positive integer, not {substeps}")
    x = ca.SX.sym("x", f.size1_in(0))
    u = ca.SX.sym("u", f.size1_in(1))
    p = ca.SX.sym("p", f.size1_in(2))
    h = dt / substeps
    xk = x
    for _ in range(int(substeps)):
        k1 = f(xk, u, p)
        k2 = f(xk + h / 2 * k1, u, p)
        k3 = f(xk + h / 2 * k2, u, p)
        k4 = f(xk + h * k3, u, p)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(name, [x, u, p], [xk], ["x", "u", "p"], ["x_next"])
