"""Observability matrix (eq. 7), generic rank, reduction, rank at a point, rank-loss conditions."""

import numpy as np
import pytest
import sympy as sp

from obsanalysis.errors import InputError
from obsanalysis.model import Model
from obsanalysis.models import load_model
from obsanalysis.symbolic import observability as ob
from obsanalysis.symbolic import rankloss
from obsanalysis.symbolic.derivation import derive
from obsanalysis.symbolic.metrics import det_Op, position_block


def _zero_mod_trig(e, psi):
    """``e == 0`` modulo sin^2 + cos^2 = 1 (small expressions only)."""
    e = sp.expand(e).subs(sp.sin(psi) ** 2, 1 - sp.cos(psi) ** 2)
    return sp.expand(e) == 0


# -- linear oracle -------------------------------------------------------------------------

def linear_model(A, C):
    """``xdot = A x``, ``y = C x`` as a Model (no inputs)."""
    x = sp.symbols(f"x0:{A.shape[0]}", real=True)
    return Model(name="linear", states=x, inputs=(), parameters={}, f=A * sp.Matrix(x),
                 h=C * sp.Matrix(x), output_names=tuple(f"y{i}" for i in range(C.shape[0])))


def kalman_rank(A, C):
    n = A.shape[0]
    return sp.Matrix.vstack(*[C * A**k for k in range(n)]).rank()


@pytest.mark.parametrize("seed", range(6))
def test_linear_generic_rank_is_kalman_rank(seed):
    rng = np.random.default_rng(seed)
    n = 4
    A = sp.Matrix(rng.integers(-2, 3, size=(n, n)).tolist())
    C = sp.Matrix(rng.integers(-1, 2, size=(1, n)).tolist())
    model = linear_model(A, C)
    O = ob.observability_matrix(model, n - 1)
    assert O == sp.Matrix.vstack(*[C * A**k for k in range(n)])
    assert ob.generic_rank(O).rank == kalman_rank(A, C)


def test_linear_unobservable_mode_is_detected():
    # x3 is decoupled and unmeasured: Kalman rank 3 of 4
    A = sp.Matrix([[0, 1, 0, 0], [-2, -3, 1, 0], [0, 0, -1, 0], [0, 0, 0, 5]])
    C = sp.Matrix([[1, 0, 0, 0]])
    model = linear_model(A, C)
    res = ob.generic_rank(ob.observability_matrix(model, 3))
    assert (res.rank, res.full_rank) == (3, False) == (kalman_rank(A, C), False)


# -- unicycle, eq. (18) ------------------------------------------------------------------

def test_unicycle_matrix_is_eq18_entry_by_entry():
    m = load_model("unicycle")
    x, y, psi = m.states
    u1, u2 = m.inputs
    vx, vy = m.parameters
    c, s = sp.cos(psi), sp.sin(psi)
    O = ob.observability_matrix(m, 3)
    assert O.shape == (8, 3)
    # the paper's first two columns, and the third column the paper elides, by hand:
    # L^1 h1 = x (u1 c - vx) + y (u1 s - vy)
    # L^2 h1 = (u1 c - vx)^2 + (u1 s - vy)^2 + u2 u1 (y c - x s)
    # L^3 h1 = 3 u1 u2 (vx s - vy c) - u1 u2^2 (x c + y s)
    expected = sp.Matrix([
        [x, y, 0],
        [0, 0, 1],
        [u1 * c - vx, u1 * s - vy, -u1 * x * s + u1 * y * c],
        [0, 0, 0],
        [-u1 * u2 * s, u1 * u2 * c, 2 * u1 * (vx * s - vy * c) - u1 * u2 * (x * c + y * s)],
        [0, 0, 0],
        [-u1 * u2**2 * c, -u1 * u2**2 * s,
         3 * u1 * u2 * (vx * c + vy * s) + u1 * u2**2 * (x * s - y * c)],
        [0, 0, 0],
    ])
    for i in range(8):
        for j in range(3):
            assert _zero_mod_trig(O[i, j] - expected[i, j], psi), (i, j, O[i, j])


def test_unicycle_reduction_pivots_heading():
    m = load_model("unicycle")
    O = ob.substitute_parameters(m, ob.observability_matrix(m, 3))
    red = ob.reduce_matrix(O)
    assert [c for _, c in red.pivots] == [2]
    assert red.cols == (0, 1)
    assert red.matrix.shape == (4, 2)  # rows 1, 3, 5, 7 of eq. (18), zero rows dropped


def test_relative_model_O_is_Op_eq10():
    m = load_model("relative")
    x, y = m.states
    vx, vy = m.inputs
    O = ob.observability_matrix(m, 1)
    assert O == sp.Matrix([[x, y], [vx, vy]])
    assert O == position_block(m)
    res = ob.generic_rank(O)
    assert res.rank == 2 and res.method == "exact"
    loss = ob.rank_loss_conditions(res, list(m.states) + list(m.inputs))
    assert [sp.expand(c) for c in loss.conditions] == [sp.expand(det_Op(O))]
    assert loss.complete


def test_unicycle_generic_rank_exact_and_u1_loses_rank():
    d = derive(load_model("unicycle"), order=3)
    u1 = d.model.inputs[0]
    assert d.rank.rank == 3 and d.full_rank and d.rank.method == "exact"
    assert "Schwartz-Zippel" in d.rank.statement
    assert d.loss.conditions == (u1,)
    assert not d.loss.complete  # u2 = 0 with det = 0 is a lower-dimensional rank-loss set
    assert d.explained[0].startswith("u1 = 0: the input u1")
    assert "relative velocity V_r vanishes" in d.explained[0]


def test_unicycle_with_u2_zero_loses_rank_exactly_when_det_is_zero():
    d = derive(load_model("unicycle"), order=3, when="u2=0")
    m = d.model
    x, y, psi = m.states
    u1 = m.inputs[0]
    w = d.when
    assert w.rank.rank == 3
    assert set(w.loss.conditions) == {u1, x * sp.sin(psi) - y * sp.cos(psi)}
    assert w.loss.complete
    assert sp.expand(w.det - u1 * (x * sp.sin(psi) - y * sp.cos(psi))) == 0
    assert w.equals_det is True
    assert any("parallel to the relative position" in e for e in w.explained)
    assert any("exactly when det(O_p) = 0" in e for e in w.explained)


def test_moving_target_changes_the_conditions():
    # with v_ta != 0, u1 = 0 no longer makes V_r vanish, so it is no longer shared
    m = load_model("unicycle").with_parameters({"v_xta": 0.1})
    d = derive(m, order=3)
    assert d.rank.rank == 3
    assert m.inputs[0] not in d.loss.conditions


def test_range_output_variant_same_rank_numeric_method():
    d = derive(load_model("unicycle", range_output="range"), order=3)
    assert d.rank.rank == 3 and d.rank.method == "numeric"
    assert d.rank.margin is not None and d.rank.margin > 1e-20
    assert d.loss.conditions == (d.model.inputs[0],)


def test_order_zero_is_rank_deficient():
    d = derive(load_model("unicycle"), order=0)
    assert d.rank.rank == 2 and not d.full_rank
    assert "not locally weakly observable" in d.explained[0]


def test_input_derivative_mode_keeps_rank_without_turning():
    d = derive(load_model("unicycle"), order=2, input_derivatives=True, when="u2=0")
    names = [s.name for s in d.input_derivative_symbols]
    assert names == ["u1_d1", "u1_d2", "u2_d1", "u2_d2"]
    assert d.rank.rank == 3
    x, y, psi = d.model.states
    # a changing speed (u1_d1) replaces u1 in the rows: u1 = 0 alone no longer loses rank
    assert set(d.when.loss.conditions) == {x * sp.sin(psi) - y * sp.cos(psi)}


# -- numeric path and trig identities --------------------------------------------------------

def test_numeric_path_detects_dependent_columns():
    a, b = sp.symbols("a b", real=True)
    O = sp.Matrix([[sp.sqrt(a**2 + 1), 2 * sp.sqrt(a**2 + 1)], [sp.atan(b), 2 * sp.atan(b)]])
    res = ob.generic_rank(O)
    assert (res.method, res.rank) == ("numeric", 1)
    O2 = sp.Matrix([[sp.sqrt(a**2 + 1), 2], [sp.atan(b), 1]])
    assert ob.generic_rank(O2).rank == 2


def test_exact_path_uses_the_circle_identity():
    p = sp.Symbol("p", real=True)
    Rot = sp.Matrix([[sp.cos(p), -sp.sin(p)], [sp.sin(p), sp.cos(p)]])
    res = ob.generic_rank(Rot)
    assert (res.method, res.rank) == ("exact", 2)
    loss = ob.rank_loss_conditions(res, [p])
    assert loss.conditions == () and loss.complete  # det = sin^2 + cos^2 = 1
    dep = sp.Matrix([[sp.sin(p), sp.cos(p)], [2 * sp.sin(p), 2 * sp.cos(p)]])
    assert ob.generic_rank(dep).rank == 1


# -- rank at a point -------------------------------------------------------------------------

def test_rank_at_point_straight_toward_target_is_deficient():
    d = derive(load_model("unicycle"), order=3, at="x_r=1,y_r=0,psi=0,u1=0.2,u2=0")
    pr = d.at.rank
    assert (pr.rank, pr.method, pr.full_rank) == (2, "exact", False)
    assert pr.singular_values[-1] == 0.0
    assert d.at.metrics["det"] == 0.0


def test_rank_at_generic_point_and_singular_values_match_numpy():
    m = load_model("unicycle")
    d = derive(m, order=3, at={"x_r": 1.0, "y_r": 0.5, "psi": 0.3, "u1": 0.2, "u2": 0.1})
    pr = d.at.rank
    assert pr.rank == 3 and pr.method == "numeric"
    f = sp.lambdify(list(m.states) + list(m.inputs), d.O_numeric, "numpy")
    ref = np.linalg.svd(np.array(f(1.0, 0.5, 0.3, 0.2, 0.1), dtype=float), compute_uv=False)
    assert np.allclose(pr.singular_values, ref, rtol=1e-12, atol=1e-14)


def test_at_parameter_override_and_missing_names():
    m = load_model("unicycle")
    d = derive(m, order=1, at="x_r=1,y_r=0,psi=0,u1=0,u2=0,v_yta=0.5")
    assert d.at.rank.rank == 3  # V_r = (0, -0.5) is not parallel to X_r = (1, 0)
    with pytest.raises(InputError, match="missing value.*psi, u2"):
        derive(m, order=1, at="x_r=1,y_r=0,u1=0")
    with pytest.raises(InputError, match="unknown symbol.*speed"):
        derive(m, order=1, at="x_r=1,y_r=0,psi=0,u1=0,u2=0,speed=3")


# -- assignments ---------------------------------------------------------------------------------

@pytest.mark.parametrize("text, message", [
    ("", "expected name=value"),
    ("u2", "'u2' is not of the form name=value"),
    ("u2=", "not of the form"),
    ("=1", "not of the form"),
    ("u2=zero", "value 'zero' of u2 is not a number"),
    ("u2=1,u2=2", "u2 is given twice"),
    ("u2=nan", "must be finite"),
    ("u2=1e999", "must be finite"),
    ("__import__('os')=1", "is not a valid symbol name"),
])
def test_parse_assignments_errors(text, message):
    with pytest.raises(InputError, match=message):
        ob.parse_assignments(text, "--when")


def test_parse_assignments_floats_only():
    assert ob.parse_assignments(" u2 = 0 , x_r=-1.5e-1", "--at") == {"u2": 0.0, "x_r": -0.15}


# -- fish: eq. (21), generic rank 18 from L^0 and L^1 ----------------------------------------

@pytest.fixture(scope="module")
def fish_derivation():
    fish_mod = pytest.importorskip("obsanalysis.models.fish")
    return derive(fish_mod.fish(), order=1)


def test_fish_reduces_to_eq21(fish_derivation):
    d = fish_derivation
    m = d.model
    assert d.O.shape == (34, 18)
    red = d.rank.reduction
    assert red.cols == m.position
    x_r, y_r = (m.states[i] for i in m.position)
    v = m.states[3:6]
    R = sp.Matrix(3, 3, m.states[9:18])
    vxt, vyt = m.symbol("v_xta"), m.symbol("v_yta")
    eq21 = sp.Matrix([[x_r, y_r],
                      [sum(R[0, i] * v[i] for i in range(3)) - vxt,
                       sum(R[1, i] * v[i] for i in range(3)) - vyt]])
    assert sp.expand(d.position_block - eq21) == sp.zeros(2, 2)
    assert sp.expand(red.matrix - ob.substitute_parameters(m, eq21)) == sp.zeros(2, 2)


def test_fish_generic_rank_18_lost_exactly_when_det_zero(fish_derivation):
    d = fish_derivation
    assert d.rank.rank == 18 and d.full_rank
    assert d.rank.reduction.n_pivots == 16
    det = sp.expand(det_Op(ob.substitute_parameters(d.model, d.position_block)))
    assert {sp.expand(c) for c in d.loss.conditions} == ob.factor_set(det, d.model.states)
    assert d.loss.complete
    assert "parallel to the relative position" in d.explained[0]


def test_when_may_set_parameters_moving_target():
    d = derive(load_model("unicycle"), order=3, when="u2=0,v_xta=0.1")
    x, y, psi = d.model.states
    u1 = d.model.inputs[0]
    det = u1 * (x * sp.sin(psi) - y * sp.cos(psi)) + y / 10
    assert sp.expand(d.when.det - det) == 0
    assert [sp.expand(c) for c in d.when.loss.conditions] == [sp.expand(10 * det)]
    assert d.when.equals_det is True


@pytest.mark.parametrize("name", ["unicycle", "relative"])
def test_ring_minors_give_the_expression_arithmetic_conditions(name, monkeypatch):
    """The minors taken in the polynomial ring (the default) and by expression arithmetic
    (the fallback for entries with Floats) give the same conditions on the paper's models."""
    d = derive(load_model(name))
    ring = ob.rank_loss_conditions(d.rank, d.model.states)
    monkeypatch.setattr(rankloss, "_domain_entries", lambda *a: None)
    expr = ob.rank_loss_conditions(d.rank, d.model.states)
    assert ring.conditions == expr.conditions and ring.complete == expr.complete
    assert ring.minors_nonzero == expr.minors_nonzero


def test_a_range_output_model_gets_its_conditions_and_no_denominator_factor():
    """diff_drive_compass (range sqrt(x^2 + y^2) and heading measured): the rank is lost
    when the wheels' mean speed is zero. Expression arithmetic spent its 5 s on the minors
    of the order-3 rows and gave up; and factors of a minor's denominator (a range, a
    1/sqrt) are not zeros of it, so they are not conditions."""
    from pathlib import Path

    d = derive(load_model(str(Path(__file__).parent.parent / "examples" /
                              "diff_drive_compass.toml")))
    assert [str(c) for c in d.loss.conditions] == ["w_l + w_r"]
    # bearings-only TMA without a manoeuvre: the minors are P / (rx^2 + ry^2)^k; only the
    # relative velocity along the line of sight, rx vy - ry vx = 0, is a condition
    tma = derive(load_model(str(Path(__file__).parent / "models_published" /
                                "bearings_tma_no_manoeuvre.toml")), identify="all")
    assert [str(c) for c in tma.loss.conditions] == ["rx*vy - ry*vx"]


def test_observability_re_exports_the_names_of_rank_and_rankloss():
    """The split (matrix here, rank and rank-loss conditions in modules of their own)
    keeps every name its users spell ``ob.<name>`` importable from ``observability``:
    the notebooks, the derive engine and these tests."""
    import re
    from pathlib import Path

    from obsanalysis.symbolic import precision, rank

    root = Path(__file__).resolve().parent.parent
    files = [*root.glob("notebooks/*.ipynb"), *root.glob("obsanalysis/symbolic/*.py"),
             *root.glob("tests/*.py")]
    used = {m for f in files for m in re.findall(r"\bob\.([A-Za-z]\w*)", f.read_text("utf-8"))}
    assert {"generic_rank", "rank_loss_conditions", "RankResult", "factor_set"} <= used
    assert not sorted(used - set(ob.__all__))
    assert all(hasattr(ob, n) for n in ob.__all__)
    assert ob.generic_rank is rank.generic_rank and ob.Reduction is rank.Reduction
    assert ob.rank_loss_conditions is rankloss.rank_loss_conditions
    assert ob.RankLoss is rankloss.RankLoss and ob.DPS == precision.DPS == 50
    assert ob.RANK_RTOL is precision.RANK_RTOL
