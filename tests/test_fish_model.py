"""The gliding robotic fish (Sec. III-E, eqs. 19-20; shared/fish_model.md).

Structure of eq. (20) by differentiation, kinematics of eq. (19), parameter handling, and
the reference equilibria and invariants of fish_model.md section 5, by integrating the
numeric model (``sympy.lambdify`` + fixed-step RK4 written here; no scipy).
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
import sympy as sp

from obsanalysis.errors import ModelError
from obsanalysis.models import load_model
from obsanalysis.models.fish import (
    ASSUMED_PARAMETERS,
    DEFAULT_PARAMETERS,
    PARAMETER_PROVENANCE,
    STATE_NAMES,
    SUGGESTED_INPUT,
    check_rotation,
    fish,
    flight_quantities,
    reorthonormalise,
    reorthonormalise_state,
    suggested_initial_state,
)

DT = 0.05


# -- helpers --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model():
    return fish()


def _rhs(model):
    num = model.numeric()
    fun = sp.lambdify((num.states, num.inputs), num.f, "numpy", cse=True)
    return lambda x, u: np.asarray(fun(x, u), dtype=float).reshape(-1)


@pytest.fixture(scope="module")
def rhs(model):
    """Numeric right-hand side ``f(x, u) -> (18,)`` of the default-parameter model."""
    return _rhs(model)


def rk4(rhs, x0, u, t_end, dt=DT, reortho_every=0):
    """Fixed-step RK4 with constant input; optional re-orthonormalisation of R."""
    x = np.array(x0, dtype=float)
    u = np.asarray(u, dtype=float)
    for k in range(int(round(t_end / dt))):
        k1 = rhs(x, u)
        k2 = rhs(x + dt / 2 * k1, u)
        k3 = rhs(x + dt / 2 * k2, u)
        k4 = rhs(x + dt * k3, u)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if reortho_every and (k + 1) % reortho_every == 0:
            x = reorthonormalise_state(x)
    return x


def settled(rhs, x, u):
    """Norm of the (v, w, e) derivatives: zero at a (relative) equilibrium."""
    d = rhs(x, u)
    return float(np.linalg.norm(np.concatenate([d[3:9], d[15:18]])))


def steady(rhs, u, t_end, x0=None):
    x = rk4(rhs, suggested_initial_state() if x0 is None else x0, u, t_end)
    assert settled(rhs, x, u) < 1e-5
    return flight_quantities(x), x


def _random_point(model, seed):
    rnd = random.Random(seed)
    pt = {s: sp.Rational(rnd.randint(1, 97), 100) for s in model.states + model.inputs}
    pt.update(model.parameter_substitution())
    return pt


# -- build, metadata, parameters -------------------------------------------------------
def test_shapes_names_and_metadata(model):
    assert model.name == "fish"
    assert model.state_names == list(STATE_NAMES)
    assert model.input_names == ["u1", "u2", "u3"]
    assert model.f.shape == (18, 1) and model.h.shape == (17, 1)
    assert model.output_names[0] == "range_sq"
    assert list(model.output_names[1:]) == list(STATE_NAMES[2:])
    assert model.position == (0, 1) and model.range_output == 0 and model.default_order == 1
    assert model.parameter_values == pytest.approx(dict(DEFAULT_PARAMETERS))
    lo, hi = model.input_limits["u3"]
    assert (lo, hi) == pytest.approx((-math.radians(45), math.radians(45)))
    assert model.input_limits["u1"] == (-0.095, 0.095)
    assert model.input_limits["u2"] == (-0.02, 0.02)
    assert model.input_rate_limits["u1"] == (-0.001, 0.001)
    assert model.input_rate_limits["u2"] == (-0.005, 0.005)
    assert model.input_rate_limits["u3"][1] == pytest.approx(math.radians(60))
    for name in (*STATE_NAMES, "u1", "u2", "u3", *DEFAULT_PARAMETERS, "range_sq"):
        assert name in model.units and name in model.latex
    assert "[A]" in model.description


def test_load_model_registry():
    m = load_model("fish", range_output="range")
    x = m.symbol("x_r")
    y, z = m.symbol("y_r"), m.symbol("z_r")
    assert m.output_names[0] == "range"
    assert m.h[0] == sp.sqrt(x**2 + y**2 + z**2)


def test_half_squared_range_output(model):
    x, y, z = (model.symbol(n) for n in ("x_r", "y_r", "z_r"))
    assert sp.expand(model.h[0] - (x**2 + y**2 + z**2) / 2) == 0


def test_provenance_and_assumptions():
    assert set(DEFAULT_PARAMETERS) <= set(PARAMETER_PROVENANCE)
    assert PARAMETER_PROVENANCE["g"].tag == "V"
    for name in ("m1", "J2", "m_p", "r_p3", "K_D0", "K_MYd", "K_q3",
                 "input_limits.u1", "input_limits.u3", "input_rate_limits.u2"):
        assert name in ASSUMED_PARAMETERS
        assert PARAMETER_PROVENANCE[name].tag == "A" and PARAMETER_PROVENANCE[name].reason
    assert "g" not in ASSUMED_PARAMETERS and "v_xta" not in ASSUMED_PARAMETERS


def test_parameter_override():
    m = fish(parameters={"m_p": 2.5, "K_MYd": -18.6})
    assert m.parameter_values["m_p"] == 2.5 and m.parameter_values["K_MYd"] == -18.6
    assert m.parameter_values["m1"] == 22.0


@pytest.mark.parametrize(
    "override, match",
    [
        ({"m_p": -1.0}, "m_p"),
        ({"m_w": -0.1}, "m_w"),
        ({"m2": 0.0}, "m2"),
        ({"J3": -2.0}, "J3"),
        ({"g": 0.0}, "g"),
        ({"rho": 1000.0}, "unknown parameter 'rho'"),
        ({"K_D0": float("nan")}, "K_D0"),
        ({"J1": "big"}, "J1"),
        ({"m1": True}, "m1"),
        ({"V_eps": -1e-3}, "V_eps"),
    ],
)
def test_bad_parameters_are_refused(override, match):
    with pytest.raises(ModelError, match=match):
        fish(parameters=override)


def test_bad_range_output_and_limits():
    with pytest.raises(ModelError, match="range_output"):
        fish(range_output="squared")
    with pytest.raises(ModelError, match="u4"):
        fish(input_limits={"u4": (0, 1)})
    with pytest.raises(ModelError, match="input_limits"):
        fish(input_limits={"u1": (0.1, -0.1)})
    assert fish(input_limits={"u3": (-0.5, 0.5)}).input_limits["u3"] == (-0.5, 0.5)


# -- structure: eqs. (19) and (20) -----------------------------------------------------
def test_kinematics_eq19(model):
    s = {n: model.symbol(n) for n in (*STATE_NAMES, "v_xta", "v_yta")}
    R = sp.Matrix(3, 3, [s[n] for n in STATE_NAMES[9:]])
    v = sp.Matrix([s["v1"], s["v2"], s["v3"]])
    w1, w2, w3 = s["w1"], s["w2"], s["w3"]
    hat = sp.Matrix([[0, -w3, w2], [w3, 0, -w1], [-w2, w1, 0]])
    bdot = R * v - sp.Matrix([s["v_xta"], s["v_yta"], 0])
    assert sp.expand(model.f[0:3, 0] - bdot) == sp.zeros(3, 1)
    assert sp.expand(model.f[9:18, 0] - (R * hat).reshape(9, 1)) == sp.zeros(9, 1)


def test_position_block_eq21(model):
    """Columns x_r, y_r of grad L_f^0 h_0 and grad L_f^1 h_0 give O_p of eq. (21)."""
    X = sp.Matrix(model.states)
    s = {n: model.symbol(n) for n in (*STATE_NAMES, "v_xta", "v_yta")}
    L1 = (sp.Matrix([model.h[0]]).jacobian(X) * model.f)[0]
    v = [s["v1"], s["v2"], s["v3"]]
    expected = [
        [s["x_r"], s["y_r"]],
        [sum(s[f"r1{i}"] * v[i - 1] for i in (1, 2, 3)) - s["v_xta"],
         sum(s[f"r2{i}"] * v[i - 1] for i in (1, 2, 3)) - s["v_yta"]],
    ]
    for row, expr in enumerate((model.h[0], L1)):
        for col, name in enumerate(("x_r", "y_r")):
            assert sp.expand(sp.diff(expr, s[name]) - expected[row][col]) == 0
    # the measured states pivot their own columns: grad h[1:] = [0 | I_16] (Sec. III-E)
    assert model.h[1:, 0].jacobian(X) == sp.Matrix.hstack(sp.zeros(16, 2), sp.eye(16))


def test_input_structure_eq20(model):
    """fish_model.md sections 3 and 6: the split of eq. (20), by differentiation."""
    f = model.f
    u1, u2, u3 = model.inputs
    p = {n: model.symbol(n) for n in ("g", "m1", "m2", "m3", "J2", "J3", "m_p")}
    r31, r32, r33 = (model.symbol(n) for n in ("r31", "r32", "r33"))
    m = (p["m1"], p["m2"], p["m3"])
    r3 = (r31, r32, r33)
    # kinematics are input free
    for i in (*range(3), *range(9, 18)):
        assert not f[i].free_symbols & {u1, u2, u3}
    # velocity equations: affine in u1 with a_vi r3i, independent of u2, quadratic in u3
    for i in range(3):
        e = f[3 + i]
        assert sp.diff(e, u1) - p["g"] * r3[i] / m[i] == 0
        assert sp.diff(e, u2) == 0
        assert sp.diff(e, u1, u3) == 0
        assert sp.diff(e, u3, 3) == 0
    # w1': linear in u3 only
    w1d, w2d, w3d = f[6], f[7], f[8]
    assert sp.diff(w1d, u1) == 0 and sp.diff(w1d, u2) == 0 and sp.diff(w1d, u3, 2) == 0
    # w2': linear in u2 only, coefficient a_w2 r33 = -m_p g r33 / J2
    assert sp.diff(w2d, u1) == 0 and sp.diff(w2d, u3) == 0
    assert sp.diff(w2d, u2) + p["m_p"] * p["g"] * r33 / p["J2"] == 0
    # w3': linear in u2 (a_w3 r32 = m_p g r32 / J3) and in u3, no cross term
    assert sp.diff(w3d, u1) == 0 and sp.diff(w3d, u3, 2) == 0
    assert sp.diff(w3d, u2) - p["m_p"] * p["g"] * r32 / p["J3"] == 0
    assert sp.diff(w3d, u2, u3) == 0
    # ... and the terms that should be there are there (numerically non-zero)
    for seed in (1, 2):
        pt = _random_point(model, seed)
        for i in range(3):
            assert abs(float(sp.diff(f[3 + i], u3, 2).xreplace(pt))) > 1e-9
            assert abs(float(sp.diff(f[3 + i], u3).xreplace(pt))) > 1e-9
        assert abs(float(sp.diff(w1d, u3).xreplace(pt))) > 1e-9
        assert abs(float(sp.diff(w3d, u3).xreplace(pt))) > 1e-9


def test_tail_coefficients_match_section3():
    """f_w12 = -V^2 s_alpha K_MYd / J1 and f_w32 = V^2 c_alpha K_MYd / J3 (section 3)."""
    model = fish(parameters={"V_eps": 0.0})  # the notes' flow angles exactly
    u3 = model.inputs[2]
    v1, v2, v3 = (model.symbol(n) for n in ("v1", "v2", "v3"))
    K, J1, J3 = (model.symbol(n) for n in ("K_MYd", "J1", "J3"))
    V2 = v1**2 + v2**2 + v3**2
    al = sp.atan2(v3, v1)
    fw12 = -V2 * sp.sin(al) * K / J1
    fw32 = V2 * sp.cos(al) * K / J3
    for seed in (3, 4):
        pt = _random_point(model, seed)
        assert float((sp.diff(model.f[6], u3) - fw12).xreplace(pt)) == pytest.approx(0, abs=1e-12)
        assert float((sp.diff(model.f[8], u3) - fw32).xreplace(pt)) == pytest.approx(0, abs=1e-12)


def _notes_flow_forces(v, w, u3, p):
    """F_ext and T_ext as section 6 of the notes writes them (atan2, asin, R_BV)."""
    v1, v2, v3 = v
    V = math.sqrt(v1**2 + v2**2 + v3**2)
    al, be = math.atan2(v3, v1), math.asin(v2 / V)
    D = (p["K_D0"] + p["K_Da"] * al**2 + p["K_Dd"] * u3**2) * V**2
    FS = (p["K_FSb"] * be + p["K_FSd"] * u3) * V**2
    L = (p["K_L0"] + p["K_La"] * al) * V**2
    M1 = (p["K_MRb"] * be + p["K_q1"] * w[0]) * V**2
    M2 = (p["K_M0"] + p["K_Ma"] * al + p["K_q2"] * w[1]) * V**2
    M3 = (p["K_MYb"] * be + p["K_MYd"] * u3 + p["K_q3"] * w[2]) * V**2
    ca, sa, cb, sb = math.cos(al), math.sin(al), math.cos(be), math.sin(be)
    Rbv = np.array([[ca * cb, -ca * sb, -sa], [sb, cb, 0], [sa * cb, -sa * sb, ca]])
    return Rbv @ [-D, FS, -L], Rbv @ [M1, M2, M3]


@pytest.mark.parametrize("eps", [0.0, None])
def test_flow_angles_match_the_notes(eps):
    """At V_eps = 0 the algebraic flow terms are the notes' atan2/asin model (also for
    backward flow with v3 != 0); at the default V_eps, in forward flight at glide speeds
    (0.05-0.3 m/s), they differ by less than 4 (V_eps / V)^2 of the forces."""
    params = {} if eps is None else {"V_eps": eps}
    num = fish(parameters=params).numeric()
    fun = sp.lambdify((num.states, num.inputs), num.f, "numpy")
    p = {**DEFAULT_PARAMETERS, **params}
    m, J = [p[k] for k in ("m1", "m2", "m3")], [p[k] for k in ("J1", "J2", "J3")]
    rng = np.random.default_rng(7)
    x = suggested_initial_state()
    for _ in range(20):
        v = rng.uniform(-1, 1, 3)
        if eps is None:  # forward flight
            v[0] = abs(v[0]) + 1
        v *= rng.uniform(0.05, 0.3) / np.linalg.norm(v)
        w, u = rng.uniform(-0.3, 0.3, 3), np.array([0.0, 0.0, rng.uniform(-0.5, 0.5)])
        x[3:6], x[6:9] = v, w
        x[9:18] = np.eye(3).ravel()  # R = I and u1 = 0: gravity terms vanish
        d = np.asarray(fun(x, u), float).ravel()
        F, T = _notes_flow_forces(v, w, u[2], p)
        Mv, Jw = np.multiply(m, v), np.multiply(J, w)
        F_model = m * d[3:6] - np.cross(Mv, w)
        T_model = J * d[6:9] - np.cross(Jw, w) - np.cross(Mv, v)
        T_model -= p["m_p"] * p["g"] * np.cross([0.0, p["r_p2"], p["r_p3"]], [0, 0, 1])
        scale = max(np.abs(F).max(), np.abs(T).max())
        rel = 1e-12 if eps == 0 else 4 * (p["V_eps"] / np.linalg.norm(v)) ** 2
        assert np.abs(F_model - F).max() <= rel * scale
        assert np.abs(T_model - T).max() <= rel * scale


def test_regularised_model_is_smooth_at_rest():
    """At pure sideways flow (v1 = v3 = 0) and at rest the exact flow angles have no
    derivative, which made FATROP loop forever; with V_eps > 0 the RK4 step and its
    first and second derivatives are finite there."""
    import casadi as ca

    from obsanalysis.codegen import model_functions
    from obsanalysis.runtime.dynamics import rk4_step

    mf = model_functions(fish())
    F = rk4_step(mf.f, 0.5, 2)
    x, u = ca.SX.sym("x", 18), ca.SX.sym("u", 3)
    xn = F(x, u, mf.p_default)
    J = ca.Function("J", [x, u], [ca.jacobian(xn, x), ca.hessian(ca.sum1(xn), x)[0]])
    x0 = suggested_initial_state()
    for v in ((0.0, 0.02, 0.0), (0.0, 0.0, 0.0), (-0.02, 0.0, 0.0)):
        x0[3:6] = v
        for out in J(x0, [0.0, 0.0, 0.3]):
            assert np.all(np.isfinite(np.asarray(out)))


# -- rotations --------------------------------------------------------------------------
def test_check_rotation():
    x0 = suggested_initial_state()
    R = check_rotation(x0[9:18])
    assert R.shape == (3, 3)
    with pytest.raises(ModelError, match="not orthonormal"):
        check_rotation(np.diag([1.0, 1.0, 1.1]))
    with pytest.raises(ModelError, match="det"):
        check_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ModelError, match="3x3"):
        check_rotation(np.eye(2))
    with pytest.raises(ModelError, match="non-finite"):
        check_rotation(np.full((3, 3), np.nan))


def test_reorthonormalise():
    rng = np.random.default_rng(0)
    R = reorthonormalise(rng.normal(size=(3, 3)))
    check_rotation(R, tol=1e-12)
    Rp = R + 1e-4 * rng.normal(size=(3, 3))
    Q = reorthonormalise(Rp)
    check_rotation(Q, tol=1e-12)
    assert np.max(np.abs(Q - R)) < 1e-3
    assert np.allclose(reorthonormalise(R), R, atol=1e-14)
    assert reorthonormalise(R.ravel()).shape == (9,)
    # a reflection is mapped to a proper rotation
    check_rotation(reorthonormalise(np.diag([1.0, 1.0, -1.0])), tol=1e-12)


def test_suggested_initial_state():
    x0 = suggested_initial_state()
    assert x0.shape == (18,)
    q = flight_quantities(x0)
    assert math.degrees(q["theta"]) == pytest.approx(-26.90)
    assert x0[15:18] == pytest.approx([0.4524, 0.0, 0.8918], abs=1e-4)
    assert q["V"] == pytest.approx(0.195, abs=5e-4)


# -- reference equilibria and invariants (fish_model.md section 5) ---------------------
@pytest.mark.parametrize("eps", [None, 0.0])
def test_reference_glide(rhs, eps):
    """Default model, and the notes' exact flow angles (V_eps = 0) for the closed form."""
    if eps is not None:
        rhs = _rhs(fish(parameters={"V_eps": eps}))
    q, x = steady(rhs, SUGGESTED_INPUT, 100.0)
    assert q["V"] == pytest.approx(0.195, abs=1e-3)
    assert math.degrees(q["theta"]) == pytest.approx(-26.90, abs=0.05)
    assert math.degrees(q["alpha"]) == pytest.approx(2.84, abs=0.05)
    assert q["descent"] == pytest.approx(0.097, abs=1e-3)
    assert abs(q["beta"]) < 1e-12 and abs(q["phi"]) < 1e-12
    # closed form of section 5: V^2 = |m0| g / sqrt(K_L^2 + K_D^2), tan|xi| = K_D/K_L
    p = DEFAULT_PARAMETERS
    a = q["alpha"]
    KL = p["K_L0"] + p["K_La"] * a
    KD = p["K_D0"] + p["K_Da"] * a**2
    rel = 1e-6 if eps == 0 else 4 * (p["V_eps"] / q["V"]) ** 2
    assert q["V"] ** 2 == pytest.approx(0.05 * p["g"] / math.hypot(KL, KD), rel=rel)
    assert q["theta"] - a == pytest.approx(-math.atan(KD / KL), rel=rel)


def test_symmetric_glide_stays_symmetric(rhs):
    """Invariant 1: delta = 0 and a symmetric start keep beta, phi, w1, w3 at 0; also
    converges from v_b = (0.15, 0, 0), R = I, as the notes' reference runs did."""
    x0 = np.zeros(18)
    x0[3] = 0.15
    x0[9:18] = np.eye(3).ravel()
    x = rk4(rhs, x0, SUGGESTED_INPUT, 200.0)
    q = flight_quantities(x)
    assert abs(x[4]) < 1e-12 and abs(x[6]) < 1e-12 and abs(x[8]) < 1e-12
    assert abs(q["beta"]) < 1e-12 and abs(q["phi"]) < 1e-12 and abs(x[1]) < 1e-12
    assert q["V"] == pytest.approx(0.195, abs=1e-3)
    assert math.degrees(q["theta"]) == pytest.approx(-26.90, abs=0.05)


def test_mirrored_glide(rhs):
    """Invariant 2: flipping (m0, r_p1) mirrors the glide (same V and |theta|)."""
    x0 = suggested_initial_state()
    x0[9:18] = np.eye(3).ravel()
    q, _ = steady(rhs, (-0.05, -0.01, 0.0), 150.0, x0=x0)
    assert q["V"] == pytest.approx(0.195, abs=1e-3)
    assert math.degrees(q["theta"]) == pytest.approx(26.90, abs=0.05)
    assert q["descent"] == pytest.approx(-0.097, abs=1e-3)


def test_tail_step_spiral(rhs):
    """delta = 20 deg from the reference glide: the spiral row of section 5; invariant 3."""
    q, x = steady(rhs, (0.05, 0.01, math.radians(20)), 200.0)
    assert q["radius"] == pytest.approx(2.24, rel=0.02)
    assert q["V"] == pytest.approx(0.147, abs=1e-3)
    assert math.degrees(q["alpha"]) == pytest.approx(5.38, abs=0.05)
    assert math.degrees(q["beta"]) == pytest.approx(-15.16, abs=0.05)
    assert math.degrees(q["theta"]) == pytest.approx(-26.88, abs=0.05)
    assert math.degrees(q["phi"]) == pytest.approx(-0.11, abs=0.03)
    assert q["yaw_rate"] == pytest.approx(0.0564, abs=5e-4)
    assert q["descent"] == pytest.approx(0.076, abs=1e-3)
    assert q["yaw_rate"] > 0 and q["beta"] < 0
    check_rotation(x[9:18], tol=1e-6)


def test_negative_tail_mirrors_spiral(rhs):
    """delta -> -delta turns the other way (negative yaw rate, beta > 0), same radius."""
    q, _ = steady(rhs, (0.05, 0.01, math.radians(-20)), 200.0)
    assert q["yaw_rate"] < 0 and q["beta"] > 0
    assert q["radius"] == pytest.approx(2.24, rel=0.02)


def test_rotation_stays_orthonormal_with_reorthonormalisation(rhs):
    x = rk4(rhs, suggested_initial_state(), (0.05, 0.01, math.radians(30)), 300.0,
            reortho_every=20)
    R = x[9:18].reshape(3, 3)
    assert np.max(np.abs(R.T @ R - np.eye(3))) < 1e-12
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


# -- the remaining rows of the reference table (slow) ----------------------------------
@pytest.mark.slow
@pytest.mark.parametrize(
    "u, V, alpha, beta, phi, theta, radius",
    [
        ((0.03, 0.010, 0), 0.151, 2.85, 0.0, 0.0, -26.77, math.inf),
        ((0.05, 0.015, 0), 0.224, 1.94, 0.0, 0.0, -37.14, math.inf),
        ((0.05, 0.010, 10), 0.180, 3.44, -7.65, -0.08, -26.88, 5.23),
        ((0.05, 0.010, 30), 0.117, 8.86, -21.68, -0.28, -26.85, 1.22),
        ((0.03, 0.010, 20), 0.111, 5.75, -16.13, 0.08, -26.77, 1.86),
        ((-0.05, -0.010, 20), 0.151, -4.96, -14.70, 3.42, 26.06, 3.10),
    ],
)
def test_reference_table_rows(rhs, u, V, alpha, beta, phi, theta, radius):
    x0 = np.zeros(18)
    x0[3] = 0.15
    x0[9:18] = np.eye(3).ravel()
    q, _ = steady(rhs, (u[0], u[1], math.radians(u[2])), 600.0, x0=x0)
    assert q["V"] == pytest.approx(V, abs=1.5e-3)
    assert math.degrees(q["alpha"]) == pytest.approx(alpha, abs=0.05)
    assert math.degrees(q["beta"]) == pytest.approx(beta, abs=0.05)
    assert math.degrees(q["phi"]) == pytest.approx(phi, abs=0.05)
    assert math.degrees(q["theta"]) == pytest.approx(theta, abs=0.05)
    if math.isinf(radius):
        assert abs(q["yaw_rate"]) < 1e-10
    else:
        assert q["radius"] == pytest.approx(radius, rel=0.02)


@pytest.mark.slow
def test_spiral_is_locally_stable(rhs):
    """Section 5: the (v, w, e) Jacobian at the delta = 20 deg spiral is Hurwitz apart
    from the structural zero of |e| = 1 (finite differences)."""
    u = (0.05, 0.01, math.radians(20))
    _, x = steady(rhs, u, 300.0)
    idx = [3, 4, 5, 6, 7, 8, 15, 16, 17]
    J = np.zeros((9, 9))
    for j, k in enumerate(idx):
        d = np.zeros(18)
        d[k] = 1e-6
        J[:, j] = (rhs(x + d, u)[idx] - rhs(x - d, u)[idx]) / 2e-6
    ev = np.sort_complex(np.linalg.eigvals(J))
    ev = ev[np.argsort(-ev.real)]
    assert abs(ev[0]) < 1e-4
    assert np.all(ev[1:].real < -0.05)
