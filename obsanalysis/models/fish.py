"""The gliding robotic fish in coordinates relative to the target (Sec. III-E, eqs. 19-20).

Eighteen states ``X = [x_r, y_r, z_r, v1, v2, v3, w1, w2, w3, r11, ..., r33]``: the
position ``b`` of the robot relative to the target (eq. 19; ``z_r`` is depth, the
inertial z axis points down), the body-frame linear and angular velocities ``v_b`` and
``w_b``, and the nine entries of the body-to-inertial rotation ``R`` (row-major).
Inputs: ``u1 = m0`` (net mass set by the buoyancy pump, kg), ``u2 = r_p1`` (longitudinal
position of the movable battery, m) and ``u3 = delta`` (tail deflection, rad).

The velocity dynamics are the reduced Zhang-Tan model of ``shared/fish_model.md``
(sections 2.3-2.5): diagonal mass and inertia matrices, hydrodynamic forces and moments in
angle-of-attack / sideslip form with tail terms, rotated from the flow frame to the body
frame, the Munk moment ``(M v) x v`` and the gravity moments of the movable mass and of a
fixed offset mass ``m_w``. This reduced form has exactly the input structure of the
paper's eq. (20) (checked in ``tests/test_fish_model.py``).

Every physical number is a symbolic parameter with the values of section 4.2 of the notes
as defaults. Almost all of them are **assumptions [A]**: Zhang & Tan's own parameter
tables could not be read. :data:`ASSUMED_PARAMETERS` lists those names, and
:data:`PARAMETER_PROVENANCE` gives each name's tag and a few words of reasoning, so a
report can say which numbers are assumed.

Besides :func:`fish` the module provides :func:`suggested_initial_state` (section 5 of the
notes), :func:`check_rotation` and :func:`reorthonormalise` (for the plant integrator) and
:func:`flight_quantities` (speed, angle of attack, sideslip, Euler angles, yaw rate,
spiral radius of a state, as in the section 5 reference table).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
import sympy as sp

from ..errors import ModelError
from ..model import Model
from .limits import rate_limits_ok

STATE_NAMES = (
    "x_r", "y_r", "z_r", "v1", "v2", "v3", "w1", "w2", "w3",
    "r11", "r12", "r13", "r21", "r22", "r23", "r31", "r32", "r33",
)
"""State names in order: relative position, body velocities, body rates, R row-major."""

INPUT_NAMES = ("u1", "u2", "u3")
"""Inputs: ``u1 = m0`` [kg], ``u2 = r_p1`` [m], ``u3 = delta`` [rad]."""


class Provenance(NamedTuple):
    """Where a number comes from: a tag of ``fish_model.md`` and a few words of reasoning.

    Tags: ``"V"`` verified in a source, ``"S"`` structural, ``"A"`` assumption (a
    physically reasoned estimate, not a Zhang & Tan number), ``"scenario"`` set by the
    tracking scenario rather than by the vehicle.
    """

    tag: str
    reason: str


# name -> (default value, unit, LaTeX, provenance); section 4.2 of fish_model.md.
_A = "A"
_PARAMETER_TABLE: dict[str, tuple[float, str, str, Provenance]] = {
    "g": (9.81, "m/s^2", "g", Provenance("V", "standard gravity")),
    "m1": (22.0, "kg", "m_1", Provenance(_A, "m_v 20 kg (Grace 2 [V]) + axial added mass 2 kg")),
    "m2": (38.0, "kg", "m_2", Provenance(_A, "m_v 20 kg + lateral added mass 18 kg (spheroid)")),
    "m3": (45.0, "kg", "m_3", Provenance(_A, "m_v 20 kg + heave added mass 25 kg (hull + wings)")),
    "J1": (0.25, "kg m^2", "J_1", Provenance(_A, "ellipsoid hull roll inertia + wings + added")),
    "J2": (2.0, "kg m^2", "J_2", Provenance(_A, "ellipsoid hull pitch inertia + added (~0.6x)")),
    "J3": (2.0, "kg m^2", "J_3", Provenance(_A, "ellipsoid hull yaw inertia + added (~0.6x)")),
    "m_p": (3.0, "kg", "m_p", Provenance(_A, "movable battery: 555 Wh at ~185 Wh/kg")),
    "r_p2": (0.0, "m", "r_{p2}", Provenance(_A, "rail on the centreline")),
    "r_p3": (0.02, "m", "r_{p3}", Provenance(_A, "rail 2 cm below CB: bottom-heaviness")),
    "m_w": (0.0, "kg", "m_w", Provenance(_A, "static offset mass folded into r_p3")),
    "r_w1": (0.0, "m", "r_{w1}", Provenance(_A, "static offset folded into r_p3")),
    "r_w2": (0.0, "m", "r_{w2}", Provenance(_A, "static offset folded into r_p3")),
    "r_w3": (0.0, "m", "r_{w3}", Provenance(_A, "static offset folded into r_p3")),
    "K_D0": (6.0, "kg/m", r"K_{D0}", Provenance(_A, "C_D0 = 0.12 on S = 0.1 m^2 (hull + fins)")),
    "K_Da": (150.0, "kg/(m rad^2)", r"K_{D\alpha}",
             Provenance(_A, "induced drag, AR 3.6, + body cross-flow: C_Da = 3.0")),
    "K_Dd": (24.0, "kg/(m rad^2)", r"K_{D\delta}",
             Provenance(_A, "tail induced drag: rho/2 S_t a_t^2/(0.8 pi AR_t)")),
    "K_FSb": (-60.0, "kg/(m rad)", r"K_{FS\beta}",
              Provenance(_A, "hull side area + dorsal/caudal fins: C_FSb = -1.2")),
    "K_FSd": (-34.0, "kg/(m rad)", r"K_{FS\delta}",
              Provenance(_A, "tail S_t 0.025 m^2, a_t 2.7/rad: -rho/2 S_t a_t")),
    "K_L0": (0.0, "kg/m", r"K_{L0}", Provenance(_A, "symmetric wing section")),
    "K_La": (225.0, "kg/(m rad)", r"K_{L\alpha}",
             Provenance(_A, "finite wing 2 pi AR/(AR+2) + 10 % body lift: C_La = 4.5")),
    "K_MRb": (-3.0, "kg/rad", r"K_{MR\beta}", Provenance(_A, "weak roll due to sideslip")),
    "K_q1": (-30.0, "kg s", r"K_{q1}", Provenance(_A, "strip-theory roll damping at V ~ 0.2 m/s")),
    "K_M0": (0.0, "kg", r"K_{M0}", Provenance(_A, "symmetric: no zero-alpha pitch moment")),
    "K_Ma": (-25.0, "kg/rad", r"K_{M\alpha}",
             Provenance(_A, "wing centre of pressure ~0.1 m aft of CB (225 x 0.1)")),
    "K_q2": (-40.0, "kg s", r"K_{q2}", Provenance(_A, "strip-theory pitch damping at V ~ 0.2 m/s")),
    "K_MYb": (30.0, "kg/rad", r"K_{MY\beta}",
              Provenance(_A, "weathercock from tail + dorsal fin; must exceed m2 - m1")),
    "K_MYd": (18.6, "kg/rad", r"K_{MY\delta}",
              Provenance(_A, "rho/2 S_t a_t l_t, tail hinge l_t = 0.55 m aft of CB")),
    "K_q3": (-50.0, "kg s", r"K_{q3}", Provenance(_A, "strip-theory yaw damping at V ~ 0.2 m/s")),
    "V_eps": (1e-3, "m/s", r"\varepsilon_V",
              Provenance(_A, "ours, numerical: flow-angle regularisation speed; 0 = exact")),
    "v_xta": (0.0, "m/s", r"v_{x_{ta}}", Provenance("scenario", "target velocity (static: 0)")),
    "v_yta": (0.0, "m/s", r"v_{y_{ta}}", Provenance("scenario", "target velocity (static: 0)")),
}

DEFAULT_PARAMETERS: Mapping[str, float] = {k: v[0] for k, v in _PARAMETER_TABLE.items()}
"""Section 4.2 values of ``fish_model.md`` (target velocity zero: static target)."""

DEFAULT_INPUT_LIMITS: Mapping[str, tuple[float, float]] = {
    "u1": (-0.095, 0.095),
    "u2": (-0.02, 0.02),
    "u3": (-math.pi / 4, math.pi / 4),
}
"""Input limits of ``fish_model.md`` section 1, all assumptions [A]."""

DEFAULT_INPUT_RATE_LIMITS: Mapping[str, tuple[float, float]] = {
    "u1": (-0.001, 0.001),
    "u2": (-0.005, 0.005),
    "u3": (-math.pi / 3, math.pi / 3),
}
"""Actuator rate limits of ``fish_model.md`` section 1, all assumptions [A]."""

_LIMIT_PROVENANCE = {
    "input_limits.u1": Provenance(_A, "+-0.095 kg: Grace 2 tank 190 mL [V], neutral half full"),
    "input_limits.u2": Provenance(_A, "+-0.02 m: ~+-40 deg pitch with r_p3 = 0.02 m"),
    "input_limits.u3": Provenance(_A, "+-45 deg mechanical; linear model credible to +-30 deg"),
    "input_rate_limits.u1": Provenance(_A, "pump about 1 g/s (1 mL/s)"),
    "input_rate_limits.u2": Provenance(_A, "rail about 5 mm/s"),
    "input_rate_limits.u3": Provenance(_A, "tail servo about 60 deg/s"),
}

PARAMETER_PROVENANCE: Mapping[str, Provenance] = {
    **{k: v[3] for k, v in _PARAMETER_TABLE.items()},
    **_LIMIT_PROVENANCE,
}
"""Name -> :class:`Provenance` for every parameter and for the input (rate) limits."""

ASSUMED_PARAMETERS: tuple[str, ...] = tuple(
    k for k, p in PARAMETER_PROVENANCE.items() if p.tag == _A
)
"""Names tagged [A] in ``fish_model.md``: all of section 4.2 and the input (rate) limits
(the latter as ``"input_limits.u1"`` etc.)."""

_POSITIVE = ("g", "m1", "m2", "m3", "J1", "J2", "J3")
_NON_NEGATIVE = {"m_p": "a mass", "m_w": "a mass", "V_eps": "a speed"}

_SUGGESTED_V_B = (0.1952, 0.0, 0.0097)
_SUGGESTED_THETA_DEG = -26.90
SUGGESTED_INPUT = (0.05, 0.01, 0.0)
"""The input of the section 5 reference glide: ``m0 = 0.05 kg, r_p1 = 0.01 m, delta = 0``."""


# -- parameters -----------------------------------------------------------------------
def validate_parameters(parameters: Mapping[str, float] | None = None) -> dict[str, float]:
    """Merge ``parameters`` into the defaults and refuse non-physical values.

    Parameters
    ----------
    parameters : Mapping[str, float] or None
        Overrides by name (see :data:`DEFAULT_PARAMETERS`).

    Returns
    -------
    dict[str, float]
        All parameters, in the model's order.

    Raises
    ------
    ModelError
        For an unknown name, a non-numeric or non-finite value, a non-positive ``g``,
        ``m_i`` or ``J_i``, a negative point mass ``m_p`` or ``m_w`` or a negative
        ``V_eps``; the message names the parameter.
    """
    values = dict(DEFAULT_PARAMETERS)
    if parameters is None:
        return values
    if not isinstance(parameters, Mapping):
        raise ModelError("fish: parameters must be a mapping of name -> value")
    for key, value in parameters.items():
        name = getattr(key, "name", key)
        if name not in values:
            raise ModelError(
                f"fish: unknown parameter {name!r} (known: {', '.join(DEFAULT_PARAMETERS)})"
            )
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ModelError(f"fish: parameter {name} must be a real number, not {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ModelError(f"fish: parameter {name} must be finite, not {value!r}")
        if name in _POSITIVE and value <= 0.0:
            raise ModelError(f"fish: parameter {name} must be positive, not {value!r}")
        if name in _NON_NEGATIVE and value < 0.0:
            raise ModelError(f"fish: parameter {name} ({_NON_NEGATIVE[name]}) must not be "
                             f"negative, not {value!r}")
        values[name] = value
    return values


def _limits(name: str, given, default) -> dict[str, tuple[float, float]]:
    out = dict(default)
    if given is None:
        return out
    for key, pair in given.items():
        if key not in out:
            raise ModelError(f"fish: {name} names unknown input {key!r}")
        try:
            lo, hi = (float(v) for v in pair)
        except (TypeError, ValueError):
            raise ModelError(f"fish: {name}[{key}] must be a pair of numbers") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ModelError(f"fish: {name}[{key}] = ({lo}, {hi}) is not a finite interval")
        if name == "input_rate_limits" and not rate_limits_ok(lo, hi):
            raise ModelError(f"fish: {name}[{key}] = ({lo}, {hi}) must contain 0 and not be "
                             "(0, 0) (the input must be able to stay constant, and to move)")
        out[key] = (lo, hi)
    return out


# -- the model ------------------------------------------------------------------------
def _hat(a) -> sp.Matrix:
    """Skew-symmetric matrix with ``hat(a) b = a x b``."""
    return sp.Matrix([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


def fish(
    range_output: str = "half_squared",
    parameters: Mapping[str, float] | None = None,
    *,
    input_limits: Mapping[str, tuple[float, float]] | None = None,
    input_rate_limits: Mapping[str, tuple[float, float]] | None = None,
) -> Model:
    """The 18-state gliding robotic fish of Sec. III-E, eqs. (19)-(20).

    Kinematics (eq. 19): ``b_dot = R v_b - (v_xta, v_yta, 0)``, ``R_dot = R hat(w_b)``.
    Dynamics: the reduced Zhang-Tan model, ``fish_model.md`` sections 2.3-2.5,

    ``M v_dot = (M v) x w + u1 g e + F_ext(v, w, u3)`` and
    ``J w_dot = (J w) x w + (M v) x v + T_ext(v, w, u3) + m_p g (r_p x e) + m_w g (r_w x e)``

    with ``e = R^T k = (r31, r32, r33)``, ``r_p = (u2, r_p2, r_p3)``, ``M = diag(m1, m2, m3)``,
    ``J = diag(J1, J2, J3)``, and ``F_ext``, ``T_ext`` the flow-frame hydrodynamic forces
    and moments (``V``, ``alpha = atan2(v3, v1)``, ``beta = asin(v2/V)``) rotated by
    ``R_BV``, with the flow angles regularised below the speed ``V_eps`` (a parameter,
    default 1 mm/s; 0 gives the notes' formulas) so that the model is smooth at rest.
    Outputs as in the paper (Sec. III-E):
    ``[||b||^2/2, z_r, v1, v2, v3, w1, w2, w3, r11, ..., r33]``.

    Parameters
    ----------
    range_output : {"half_squared", "range"}
        ``"half_squared"`` measures ``||b||^2 / 2`` as the paper's analysis does (leading
        to eq. 21); ``"range"`` measures the 3-D range ``||b||`` itself.
    parameters : Mapping[str, float], optional
        Overrides of :data:`DEFAULT_PARAMETERS` by name; checked by
        :func:`validate_parameters`.
    input_limits, input_rate_limits : Mapping[str, tuple[float, float]], optional
        Overrides of :data:`DEFAULT_INPUT_LIMITS` / :data:`DEFAULT_INPUT_RATE_LIMITS`
        (assumptions [A] of ``fish_model.md`` section 1).

    Returns
    -------
    Model
        With ``position=(0, 1)``, ``range_output=0`` and ``default_order=1``
        (``L_f^0 h`` and ``L_f^1 h`` suffice for O_p, eq. 21).

    Raises
    ------
    ModelError
        For a bad ``range_output``, unknown or non-physical parameters, or bad limits.
    """
    values = validate_parameters(parameters)
    limits = _limits("input_limits", input_limits, DEFAULT_INPUT_LIMITS)
    rate_limits = _limits("input_rate_limits", input_rate_limits, DEFAULT_INPUT_RATE_LIMITS)

    X = sp.symbols(" ".join(STATE_NAMES), real=True)
    x_r, y_r, z_r, v1, v2, v3, w1, w2, w3 = X[:9]
    R = sp.Matrix(3, 3, X[9:])
    r31, r32, r33 = X[15:18]
    U = sp.symbols(" ".join(INPUT_NAMES), real=True)
    u1, u2, u3 = U
    P = {name: sp.Symbol(name, real=True) for name in DEFAULT_PARAMETERS}
    p = P.__getitem__
    g, m1, m2, m3, J1, J2, J3 = (p(k) for k in ("g", "m1", "m2", "m3", "J1", "J2", "J3"))
    m_p, r_p2, r_p3 = p("m_p"), p("r_p2"), p("r_p3")
    m_w, r_w1, r_w2, r_w3 = p("m_w"), p("r_w1"), p("r_w2"), p("r_w3")

    # Flow variables (fish_model.md 2.4) in algebraic form, regularised by the speed
    # eps = V_eps so that they and all their derivatives are finite everywhere: with
    # Vxz^2 = v1^2 + v3^2 + eps^2 and Ve^2 = Vxz^2 + v2^2,
    #   alpha = 2 atan(v3 / (Vxz + v1))   (half-angle form of atan2(v3, v1); Vxz + v1 > 0)
    #   beta  = atan(v2 / Vxz)            (= asin(v2 / V) at eps = 0)
    #   cos, sin alpha = v1 / Vxz, v3 / Vxz;   cos, sin beta = Vxz / Ve, v2 / Ve.
    # At eps = 0 this is the notes' model exactly (off the back-flow axis v1 < 0, v3 = 0,
    # atan2's branch cut). Without it, sin(asin(v2/V)) rounds to 1 when v1 ~ v3 ~ 0 and
    # the derivatives of the RK4 step become NaN: FATROP then never returns.
    eps = p("V_eps")
    V2 = v1**2 + v2**2 + v3**2
    Vxz = sp.sqrt(v1**2 + v3**2 + eps**2)
    Ve = sp.sqrt(Vxz**2 + v2**2)
    alpha = 2 * sp.atan(v3 / (Vxz + v1))
    beta = sp.atan(v2 / Vxz)
    ca, sa, cb, sb = v1 / Vxz, v3 / Vxz, Vxz / Ve, v2 / Ve

    # K-form laws with tail terms (2.4) and their component form (2.5).
    KD = p("K_D0") + p("K_Da") * alpha**2 + p("K_Dd") * u3**2
    KS = p("K_FSb") * beta + p("K_FSd") * u3
    KL = p("K_L0") + p("K_La") * alpha
    N1 = p("K_MRb") * beta + p("K_q1") * w1
    N2 = p("K_M0") + p("K_Ma") * alpha + p("K_q2") * w2
    N3 = p("K_MYb") * beta + p("K_MYd") * u3 + p("K_q3") * w3
    F1 = V2 * (-ca * cb * KD - ca * sb * KS + sa * KL)
    F2 = V2 * (-sb * KD + cb * KS)
    F3 = V2 * (-sa * cb * KD - sa * sb * KS - ca * KL)
    T1 = V2 * (ca * cb * N1 - ca * sb * N2 - sa * N3)
    T2 = V2 * (sb * N1 + cb * N2)
    T3 = V2 * (sa * cb * N1 - sa * sb * N2 + ca * N3)

    vdot = [
        (m2 * v2 * w3 - m3 * v3 * w2 + u1 * g * r31 + F1) / m1,
        (m3 * v3 * w1 - m1 * v1 * w3 + u1 * g * r32 + F2) / m2,
        (m1 * v1 * w2 - m2 * v2 * w1 + u1 * g * r33 + F3) / m3,
    ]
    wdot = [
        ((J2 - J3) * w2 * w3 + (m2 - m3) * v2 * v3 + T1
         + m_p * g * (r_p2 * r33 - r_p3 * r32) + m_w * g * (r_w2 * r33 - r_w3 * r32)) / J1,
        ((J3 - J1) * w3 * w1 + (m3 - m1) * v3 * v1 + T2
         + m_p * g * (r_p3 * r31 - u2 * r33) + m_w * g * (r_w3 * r31 - r_w1 * r33)) / J2,
        ((J1 - J2) * w1 * w2 + (m1 - m2) * v1 * v2 + T3
         + m_p * g * (u2 * r32 - r_p2 * r31) + m_w * g * (r_w1 * r32 - r_w2 * r31)) / J3,
    ]
    v_b = sp.Matrix([v1, v2, v3])
    bdot = R * v_b - sp.Matrix([p("v_xta"), p("v_yta"), 0])
    Rdot = R * _hat([w1, w2, w3])
    f = sp.Matrix([*bdot, *vdot, *wdot, *Rdot])  # Rdot flattened row-major, as the states

    if range_output == "half_squared":
        rho, rho_name = (x_r**2 + y_r**2 + z_r**2) / 2, "range_sq"
    elif range_output == "range":
        rho, rho_name = sp.sqrt(x_r**2 + y_r**2 + z_r**2), "range"
    else:
        raise ModelError(
            f"fish: range_output must be 'half_squared' or 'range', not {range_output!r}"
        )
    measured = X[2:]  # z_r, v_b, w_b and the r_ij are measured directly (Sec. III-E)
    h = sp.Matrix([rho, *measured])

    return Model(
        name="fish",
        states=X,
        inputs=U,
        parameters={P[k]: v for k, v in values.items()},
        f=f,
        h=h,
        output_names=(rho_name, *(s.name for s in measured)),
        units=_units(),
        latex=_latex(),
        position=(0, 1),
        range_output=0,
        input_limits=limits,
        input_rate_limits=rate_limits,
        default_order=1,
        description=(
            "Gliding robotic fish (Sec. III-E, eqs. 19-20) in coordinates relative to a "
            "horizontally moving target: 18 states (relative position b, body velocities "
            "v_b, body rates w_b, rotation R), inputs u1 = m0 (net mass, kg), u2 = r_p1 "
            "(movable-mass position, m), u3 = delta (tail angle, rad); reduced Zhang-Tan "
            "dynamics of fish_model.md 2.3-2.5. Measures ||b||^2/2 (or ||b||), depth, "
            "v_b, w_b and R. All vehicle parameters (masses, added masses, inertias, "
            "movable-mass offsets and every hydrodynamic coefficient K_*) and the input "
            "and rate limits are assumptions [A] (a Grace-class set, fish_model.md 4.2), "
            "not Zhang & Tan's values; only g is verified [V]; v_xta, v_yta are set by "
            "the scenario."
        ),
    )


def _units() -> dict[str, str]:
    units = {"x_r": "m", "y_r": "m", "z_r": "m", "range_sq": "m^2", "range": "m",
             "u1": "kg", "u2": "m", "u3": "rad"}
    units.update({f"v{i}": "m/s" for i in (1, 2, 3)})
    units.update({f"w{i}": "rad/s" for i in (1, 2, 3)})
    units.update({f"r{i}{j}": "1" for i in (1, 2, 3) for j in (1, 2, 3)})
    units.update({k: v[1] for k, v in _PARAMETER_TABLE.items()})
    return units


def _latex() -> dict[str, str]:
    latex = {"x_r": "x_r", "y_r": "y_r", "z_r": "z_r",
             "range_sq": r"\tfrac12\|b_i\|^2", "range": r"\|b_i\|",
             "u1": "u_1", "u2": "u_2", "u3": "u_3"}
    latex.update({f"v{i}": f"v_{i}" for i in (1, 2, 3)})
    latex.update({f"w{i}": rf"\omega_{i}" for i in (1, 2, 3)})
    latex.update({f"r{i}{j}": f"r_{{{i}{j}}}" for i in (1, 2, 3) for j in (1, 2, 3)})
    latex.update({k: v[2] for k, v in _PARAMETER_TABLE.items()})
    return latex


# -- numerical helpers (numpy only) ---------------------------------------------------
def _pitch_rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def suggested_initial_state() -> np.ndarray:
    """The descending straight glide of ``fish_model.md`` section 5, shape (18,).

    ``b = 0``, ``v_b = (0.1952, 0, 0.0097)`` m/s, ``w_b = 0`` and ``R`` a pure pitch of
    ``theta = -26.90`` deg (so ``e = (0.4524, 0, 0.8918)``); the equilibrium of the input
    :data:`SUGGESTED_INPUT` ``= (0.05 kg, 0.01 m, 0)``.
    """
    R = _pitch_rotation(math.radians(_SUGGESTED_THETA_DEG))
    return np.concatenate([np.zeros(3), _SUGGESTED_V_B, np.zeros(3), R.ravel()])


def check_rotation(R, tol: float = 1e-6) -> np.ndarray:
    """Return ``R`` as a (3, 3) float array, or raise if it is not a rotation matrix.

    Parameters
    ----------
    R : array_like
        A 3x3 matrix, or the 9 entries ``r11, ..., r33`` row-major.
    tol : float
        Allowed ``max |R^T R - I|`` and ``|det R - 1|``.

    Raises
    ------
    ModelError
        If ``R`` has the wrong shape, non-finite entries, is not orthonormal or has
        ``det R != 1`` (a reflection).
    """
    try:
        A = np.asarray(R, dtype=float)
    except (TypeError, ValueError):
        raise ModelError("rotation matrix must be numeric") from None
    if A.shape == (9,):
        A = A.reshape(3, 3)
    if A.shape != (3, 3):
        raise ModelError(f"rotation matrix must be 3x3 (or 9 entries), not shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ModelError("rotation matrix has non-finite entries")
    err = float(np.max(np.abs(A.T @ A - np.eye(3))))
    if err > tol:
        raise ModelError(f"matrix is not a rotation: not orthonormal (max |R^T R - I| = {err:.3g})")
    det = float(np.linalg.det(A))
    if abs(det - 1.0) > tol:
        raise ModelError(f"matrix is not a rotation: det R = {det:.6g}, not 1")
    return A


def reorthonormalise(R) -> np.ndarray:
    """The rotation nearest to ``R`` in the Frobenius norm (polar factor, by SVD).

    ``R = U S V^T`` gives ``U V^T``; if that is a reflection the last singular direction is
    flipped, so the result always has ``det = +1``. Accepts shape (3, 3), (9,) (returned
    as (9,)) or a stack (..., 3, 3). For the plant integrator (the prediction model may
    keep the plain 18-state form).
    """
    A = np.asarray(R, dtype=float)
    flat = A.shape == (9,)
    if flat:
        A = A.reshape(3, 3)
    if A.shape[-2:] != (3, 3):
        raise ModelError(f"reorthonormalise needs 3x3 matrices, not shape {A.shape}")
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    Q = U @ Vt
    return Q.reshape(9) if flat else Q


def reorthonormalise_state(x) -> np.ndarray:
    """A copy of the 18-state vector ``x`` whose ``r_ij`` form the nearest rotation."""
    x = np.array(x, dtype=float)
    x[9:18] = reorthonormalise(x[9:18])
    return x


def flight_quantities(x) -> dict[str, float]:
    """Speed, flow angles, attitude and spiral geometry of a state (``fish_model.md`` 5).

    Parameters
    ----------
    x : array_like, shape (18,)

    Returns
    -------
    dict
        ``V`` [m/s], ``alpha``, ``beta``, ``phi``, ``theta``, ``psi`` [rad] (ZYX Euler
        angles from ``R``), ``yaw_rate = w_b . e`` [rad/s] (positive: clockwise seen from
        above), ``horizontal_speed`` and ``descent`` (positive down) [m/s] and ``radius``
        ``= horizontal_speed / |yaw_rate|`` [m] (``inf`` for a straight glide).
    """
    x = np.asarray(x, dtype=float)
    v, w, R = x[3:6], x[6:9], x[9:18].reshape(3, 3)
    V = float(np.linalg.norm(v))
    e = R[2]
    vel = R @ v
    horiz = float(np.hypot(vel[0], vel[1]))
    yaw_rate = float(w @ e)
    return {
        "V": V,
        "alpha": float(math.atan2(v[2], v[0])),
        "beta": float(math.asin(v[1] / V)) if V > 0 else 0.0,
        "phi": float(math.atan2(R[2, 1], R[2, 2])),
        "theta": float(-math.asin(max(-1.0, min(1.0, R[2, 0])))),
        "psi": float(math.atan2(R[1, 0], R[0, 0])),
        "yaw_rate": yaw_rate,
        "horizontal_speed": horiz,
        "descent": float(vel[2]),
        "radius": horiz / abs(yaw_rate) if yaw_rate != 0.0 else math.inf,
    }


__all__ = [
    "ASSUMED_PARAMETERS",
    "DEFAULT_INPUT_LIMITS",
    "DEFAULT_INPUT_RATE_LIMITS",
    "DEFAULT_PARAMETERS",
    "INPUT_NAMES",
    "PARAMETER_PROVENANCE",
    "Provenance",
    "STATE_NAMES",
    "SUGGESTED_INPUT",
    "check_rotation",
    "fish",
    "flight_quantities",
    "reorthonormalise",
    "reorthonormalise_state",
    "suggested_initial_state",
    "validate_parameters",
]
