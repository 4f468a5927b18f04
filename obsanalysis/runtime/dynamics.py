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
    return ca.Function(name, [x, u, p], [_rk4(f, x, u, p, dt / substeps, substeps)],
                       ["x", "u", "p"], ["x_next"])


def rk4_step_dt(f: ca.Function, substeps: int = 1, name: str = "F_dt") -> ca.Function:
    """``F(x, u, [p; dt]) -> x_next``: :func:`rk4_step` with the control step as the last
    parameter, the same arithmetic (its values are :func:`rk4_step`'s bit for bit): code
    generated from it serves every step length (the fish's stage Hessian,
    :func:`obsanalysis.nmpc.solvers.sqp.make_stages`)."""
    if int(substeps) != substeps or substeps < 1:
        raise ConfigError(f"substeps must be a positive integer, not {substeps}")
    npar = f.size1_in(2)
    x, u = ca.SX.sym("x", f.size1_in(0)), ca.SX.sym("u", f.size1_in(1))
    p = ca.SX.sym("p", npar + 1)
    return ca.Function(name, [x, u, p], [_rk4(f, x, u, p[:npar], p[npar] / substeps,
                                              substeps)], ["x", "u", "p"], ["x_next"])


def _rk4(f, x, u, p, h, substeps: int):
    xk = x
    for _ in range(int(substeps)):
        k1 = f(xk, u, p)
        k2 = f(xk + h / 2 * k1, u, p)
        k3 = f(xk + h / 2 * k2, u, p)
        k4 = f(xk + h * k3, u, p)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return xk
