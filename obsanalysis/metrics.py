"""The position block O_p and its closed-form observability metrics, eqs. (10)-(16), (21).

With ``O_p = [[x_r, y_r], [v_xr, v_yr]]`` (rows ``grad_p L^0 h`` and ``grad_p L^1 h`` of
the range output ``h = ||X_r||^2 / 2``), write ``X = (x_r, y_r)``, ``V = (v_xr, v_yr)``:

* ``det(O_p) = x_r v_yr - y_r v_xr``                                     (13)
* ``det(O_p) = ||V|| ||X|| sin(theta)``, theta the angle from X to V      (15)
* ``C^-1 = 2 |det| / (||X||^2 + ||V||^2 + Gamma)``                       (16)
  with ``Gamma^2 = ||X||^4 + 2 ||X||^2 ||V||^2 cos(2 theta) + ||V||^4``
  ``= (||X||^2 - ||V||^2)^2 + 4 (X . V)^2`` (a sum of squares, so no round-off
  can make it negative in generated code)
* ``C^-1`` in the ratio ``gamma = ||X|| / ||V||``                          (12)
* ``C^-1 = sigma_min / sigma_max`` of O_p (definition)
* ``O1 = -C^-1``, ``O2 = -det(O_p)^2``                                    (14)
"""

from __future__ import annotations

import sympy as sp

from .errors import ModelError
from .lie import lie_derivatives
from .model import Model


def position_block(model: Model) -> sp.Matrix:
    """O_p of eq. (10) (eq. 21 for the fish), derived from the model, not typed in.

    Rows are ``grad L^0 h_r`` and ``grad L^1 h_r`` of the range output ``h_r`` restricted
    to the two position columns. The metrics below assume ``h_r = ||X_r||^2/2``
    (plus terms in measured states, e.g. ``z_r^2/2`` for the fish), as the paper does.
    """
    if model.position is None or model.range_output is None:
        raise ModelError(f"model {model.name!r} declares no position states and range output")
    lie = lie_derivatives(model, 1)
    r, (i, j) = model.range_output, model.position
    return sp.Matrix([[g[r, i], g[r, j]] for g in lie.gradients])


def _entries(Op: sp.Matrix):
    return Op[0, 0], Op[0, 1], Op[1, 0], Op[1, 1]


def det_Op(Op: sp.Matrix) -> sp.Expr:
    """``det(O_p) = x_r v_yr - y_r v_xr`` (eq. 13)."""
    x, y, vx, vy = _entries(Op)
    return sp.expand(x * vy - y * vx)


def gamma_sq(Op: sp.Matrix) -> sp.Expr:
    """``Gamma^2 = (||X||^2 - ||V||^2)^2 + 4 (X.V)^2``, the radicand of eq. (16)."""
    x, y, vx, vy = _entries(Op)
    return (x**2 + y**2 - vx**2 - vy**2) ** 2 + 4 * (x * vx + y * vy) ** 2


def inv_cond(Op: sp.Matrix) -> sp.Expr:
    """Inverse condition number ``C^-1`` of O_p in the Cartesian form of eq. (16)."""
    x, y, vx, vy = _entries(Op)
    return 2 * sp.Abs(det_Op(Op)) / (x**2 + y**2 + vx**2 + vy**2 + sp.sqrt(gamma_sq(Op)))


def inv_cond_eq12(Op: sp.Matrix) -> sp.Expr:
    """``C^-1`` as the paper writes it in eq. (12), via gamma = ||X||/||V|| and theta."""
    x, y, vx, vy = _entries(Op)
    g = sp.sqrt(x**2 + y**2) / sp.sqrt(vx**2 + vy**2)
    th = theta(Op)
    return 2 * g * sp.Abs(sp.sin(th)) / (g**2 + 1 + sp.sqrt(g**4 + 2 * g**2 * sp.cos(2 * th) + 1))


def inv_cond_eq16(Op: sp.Matrix) -> sp.Expr:
    """``C^-1`` in the polar form of eq. (16), via ||X||, ||V|| and theta."""
    x, y, vx, vy = _entries(Op)
    X, V, th = sp.sqrt(x**2 + y**2), sp.sqrt(vx**2 + vy**2), theta(Op)
    G = sp.sqrt(X**4 + 2 * (V * X) ** 2 * sp.cos(2 * th) + V**4)
    return 2 * V * X * sp.Abs(sp.sin(th)) / (X**2 + V**2 + G)


def theta(Op: sp.Matrix) -> sp.Expr:
    """The angle from X_r to V_r, ``atan2(v_yr, v_xr) - atan2(y_r, x_r)``.

    The paper (after eq. 11) writes ``theta = beta - alpha`` with ``x_r = ||X|| sin(alpha)``;
    that angle is the negative of this one, which flips the sign of eq. (15) and leaves
    ``|sin(theta)|`` in (12), (16) and ``sin^2`` in O2 unchanged.
    """
    x, y, vx, vy = _entries(Op)
    return sp.atan2(vy, vx) - sp.atan2(y, x)


def det_eq15(Op: sp.Matrix) -> sp.Expr:
    """``||V|| ||X|| sin(theta)`` (eq. 15), theta from :func:`theta`."""
    x, y, vx, vy = _entries(Op)
    return sp.sqrt(x**2 + y**2) * sp.sqrt(vx**2 + vy**2) * sp.sin(theta(Op))


def cost_metrics(Op: sp.Matrix) -> dict[str, sp.Expr]:
    """The NMPC costs of eq. (14) that come from O_p: ``O1 = -C^-1`` and ``O2 = -det^2``."""
    return {"O1": -inv_cond(Op), "O2": -det_Op(Op) ** 2}
