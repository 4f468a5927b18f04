"""The generic relative-position system of eqs. (8)-(10)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..model import Model


def relative() -> Model:
    """``Xdot_r = V_r`` with the relative velocity ``V_r`` as input and h = ||X_r||^2 / 2.

    With ``l = 1`` its observability matrix is exactly the position block O_p of eq. (10),
    ``[[x_r, y_r], [v_xr, v_yr]]``.
    """
    import sympy as sp  # here, so that importing the catalogue stays light

    from ..model import Model

    x_r, y_r = sp.symbols("x_r y_r", real=True)
    v_xr, v_yr = sp.symbols("v_xr v_yr", real=True)
    return Model(
        name="relative",
        states=(x_r, y_r),
        inputs=(v_xr, v_yr),
        parameters={},
        f=sp.Matrix([v_xr, v_yr]),
        h=sp.Matrix([(x_r**2 + y_r**2) / 2]),
        output_names=("range_sq",),
        units={"x_r": "m", "y_r": "m", "v_xr": "m/s", "v_yr": "m/s", "range_sq": "m^2"},
        latex={"x_r": "x_r", "y_r": "y_r", "v_xr": "v_{xr}", "v_yr": "v_{yr}",
               "range_sq": r"\tfrac12\|X_r\|^2"},
        position=(0, 1),
        range_output=0,
        description="Relative position X_r driven by the relative velocity V_r (eqs. 8-10).",
    )
