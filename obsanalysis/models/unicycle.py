"""Unicycle in coordinates relative to the target, eq. (17)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..model import Model


def unicycle(range_output: str = "half_squared") -> Model:
    """The relative unicycle of eq. (17).

    State ``[x_r, y_r, psi]``, inputs speed ``u1`` and turn rate ``u2``, target velocity
    ``(v_xta, v_yta)`` as parameters (zero: static target).

    Parameters
    ----------
    range_output : {"half_squared", "range"}
        ``"half_squared"`` measures ``(x_r^2 + y_r^2)/2`` as the paper's analysis does
        (Sec. III-B), ``"range"`` the range ``||tau_e||`` itself (eq. 17); the rank of the
        observability matrix is the same away from zero range.
    """
    import sympy as sp  # here, so that importing the catalogue stays light

    from ..model import Model

    x_r, y_r, psi = sp.symbols("x_r y_r psi", real=True)
    u1, u2 = sp.symbols("u1 u2", real=True)
    v_xta, v_yta = sp.symbols("v_xta v_yta", real=True)
    f = sp.Matrix([u1 * sp.cos(psi) - v_xta, u1 * sp.sin(psi) - v_yta, u2])
    if range_output == "half_squared":
        rho, rho_name = (x_r**2 + y_r**2) / 2, "range_sq"
    elif range_output == "range":
        rho, rho_name = sp.sqrt(x_r**2 + y_r**2), "range"
    else:
        from ..errors import ModelError

        raise ModelError(
            f"unicycle: range_output must be 'half_squared' or 'range', not {range_output!r}")
    return Model(
        name="unicycle",
        states=(x_r, y_r, psi),
        inputs=(u1, u2),
        parameters={v_xta: 0.0, v_yta: 0.0},
        f=f,
        h=sp.Matrix([rho, psi]),
        output_names=(rho_name, "heading"),
        units={"x_r": "m", "y_r": "m", "psi": "rad", "u1": "m/s", "u2": "rad/s",
               "v_xta": "m/s", "v_yta": "m/s", "range_sq": "m^2", "range": "m",
               "heading": "rad"},
        latex={"x_r": "x_r", "y_r": "y_r", "psi": r"\psi", "u1": "u_1", "u2": "u_2",
               "v_xta": r"v_{x_{ta}}", "v_yta": r"v_{y_{ta}}",
               "range_sq": r"\tfrac12\|\tau_e\|^2", "range": r"\|\tau_e\|",
               "heading": r"\psi"},
        position=(0, 1),
        range_output=0,
        input_limits={"u1": (0.0, 0.3), "u2": (-math.pi / 4, math.pi / 4)},
        input_rate_limits={"u1": (-0.1, 0.1), "u2": (-math.pi / 6, math.pi / 6)},
        default_order=3,
        description="Unicycle tracker in coordinates relative to the target (eq. 17); "
        "measures its range to the target and its heading.",
    )
