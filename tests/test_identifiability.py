"""Per-variable verdicts, identifiability, checks, directions, order choice, both methods.

The answers are in ``tests/models_published/*.toml``; each file's comments say which were
checked against a published source (which file of StructuralIdentifiability.jl or SIAN) and
which are derived there (a stated symmetry) because the source's text was not available;
``PUBLISHED`` below restates them per variable, and both methods must reproduce them.
"""

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from obsanalysis.errors import BudgetExceeded, InputError, ModelError
from obsanalysis.models import load_model
from obsanalysis.models.modelfile import load_toml
from obsanalysis.symbolic import identifiability as ident
from obsanalysis.symbolic import taylor as T
from obsanalysis.symbolic.derivation import derive
from obsanalysis.symbolic.lie import lie_derivatives
from obsanalysis.symbolic.points import draw_point

HERE = Path(__file__).parent
PUB = HERE / "models_published"
EXAMPLES = HERE.parent / "examples"

F, N = False, True  # not observable / observable, to keep the table readable
# file: (options, {variable: observable}, {check: observable}); sources in the files
PUBLISHED = {
    # StructuralIdentifiability.jl tests ("SIWR original", y = k I): everything identifiable;
    # the two-output SIAN form (Example 6.2) keeps that
    "siwr": (dict(identify="all"), dict(S=N, I=N, W=N, R=N, mu=N, bi=N, bw=N, al=N, xi=N,
                                        g=N, k=N), {"bi*k": N}),
    "siwr_original": (dict(identify="all"), dict(S=N, I=N, W=N, R=N, mu=N, bi=N, bw=N, a=N,
                                                 xi=N, gam=N, k=N), {"gam + mu": N}),
    # Goodwin (StructuralIdentifiability.jl tests): b, c, beta, delta, sigma identifiable,
    # alpha, gama not, beta + delta and beta*delta identifiable; states derived (see file)
    "goodwin": (dict(identify="all"), dict(x1=N, x2=F, x3=F, x4=N, b=N, c=N, alpha=F, beta=N,
                                           gama=F, delta=N, sigma=N),
                {"beta + delta": N, "beta*delta": N, "x2/alpha": N, "x3/(alpha*gama)": N,
                 "alpha*gama": F}),
    # StructuralIdentifiability.jl tests and docstrings: only a01*a12, a01 + a12 + a21
    "two_compartment": (dict(identify="all"), dict(x0=N, x1=F, a01=F, a21=F, a12=F),
                        {"a01*a12": N, "a01 + a12 + a21": N, "(a01 + a12 + a21)/(a01*a12)": N,
                         "a12*(x0 + x1)": N, "a01": F}),
    # StructuralIdentifiability.jl tests: x1, x2, x3 and two combinations (varying input)
    "three_compartment": (dict(identify="all", input_derivatives=True),
                          dict(x1=N, x2=N, x3=N, a21=N, a31=N, a01=N, a12=N, a13=N),
                          {"a31 + a21": N, "(a21 - a31)/(a12 - a13)": N}),
    # StructuralIdentifiability.jl tutorial: p1 + p3, p2*p4, p1*p3 (varying input)
    "llw1987": (dict(identify="all", input_derivatives=True),
                dict(x1=F, x2=F, x3=N, p1=N, p2=F, p3=N, p4=F),
                {"p1 + p3": N, "p2*p4": N, "p1*p3": N, "p2": F}),
    # StructuralIdentifiability.jl tutorial: a, c, d identifiable; b, x2 not (varying input)
    "lotka_volterra": (dict(identify="all", input_derivatives=True),
                       dict(x1=N, x2=F, a=N, b=F, c=N, d=N), {"b*x2": N, "a*d": N}),
    # SIR, y = k I (derived, not verified in a publication): gamma only; beta/k, k*S
    "sir": (dict(identify="all"), dict(S=F, I=F, R=F, beta=F, gamma=N, k=F),
            {"beta/k": N, "k*S": N, "k*R": F}),
    # single range, known velocity (derived; Batista et al. 2011 study it): observable
    "range_known_heading": ({}, dict(x=N, y=N), {"x**2 + y**2": N}),
    # unknown current (derived; Gadre & Stilwell, ACC 2005): observable with varying velocity
    "range_current": (dict(input_derivatives=True), dict(x=N, y=N, cx=N, cy=N), {}),
    # bearings-only TMA (derived; Nardone & Aidala 1981): manoeuvring observer observes all
    "bearings_tma": (dict(input_derivatives=True), dict(rx=N, ry=N, vx=N, vy=N), {}),
    # ... a non-manoeuvring one nothing, only the bearing and ratios
    "bearings_tma_no_manoeuvre": ({}, dict(rx=F, ry=F, vx=F, vy=F), {"vx/rx": N, "rx": F}),
    # range-only TMA (derived; Song 1999): manoeuvring observer observes all
    "range_tma": (dict(input_derivatives=True), dict(rx=N, ry=N, vx=N, vy=N), {}),
    # ... a non-manoeuvring one nothing (rotation), but the range and speed
    "range_tma_no_manoeuvre": ({}, dict(rx=F, ry=F, vx=F, vy=F),
                               {"rx**2 + ry**2": N, "vx**2 + vy**2": N, "rx*vy - ry*vx": N}),
    # range-only unicycle without heading: rotation about the beacon (derived)
    "range_only_unicycle": ({}, dict(x_r=F, y_r=F, psi=F), {"x_r**2 + y_r**2": N, "psi": F}),
}
# constant-velocity case of the current model (Gadre & Stilwell): nothing observable
CONSTANT_INPUT = {"range_current": dict(x=F, y=F, cx=F, cy=F)}


def analyse(model, method, order="auto", identify=(), checks=(), input_derivatives=False,
            seed=0, limit=None):
    limit = limit or (ident.SYMBOLIC_MAX_ORDER if method == "symbolic"
                      else ident.NUMERIC_MAX_ORDER)
    aug = ident.augment(model, identify, limit if order == "auto" else order)
    budget = ident.Budget(None)
    source = (ident.SymbolicSource(aug, input_derivatives, budget) if method == "symbolic"
              else ident.NumericSource(aug, input_derivatives, budget))
    parsed = ident.parse_checks(model, list(checks))
    return ident.analyse(source, aug, order, parsed, seed=seed, limit=limit,
                         varying=input_derivatives, budget=budget)


@pytest.mark.parametrize("method", ["numeric", "symbolic"])
@pytest.mark.parametrize("name", sorted(PUBLISHED))
def test_published_verdicts(name, method):
    opts, expected, checks = PUBLISHED[name]
    if method == "symbolic" and name in ("siwr", "siwr_original", "goodwin"):
        pytest.skip("symbolic expansion too large for the fast tier (numeric covers it)")
    model = load_toml(PUB / f"{name}.toml")
    st = analyse(model, method, identify=opts.get("identify", ()), checks=list(checks),
                 input_derivatives=opts.get("input_derivatives", False))
    assert st.observable == expected
    assert st.checks == checks


@pytest.mark.parametrize("name", sorted(CONSTANT_INPUT))
def test_published_constant_input_verdicts(name):
    st = analyse(load_toml(PUB / f"{name}.toml"), "numeric")
    assert st.observable == CONSTANT_INPUT[name]


def test_every_published_file_has_an_answer():
    assert {p.stem for p in PUB.glob("*.toml")} == set(PUBLISHED)
    assert len(PUBLISHED) >= 10


# -- unobservable directions ------------------------------------------------------------------

def test_rotation_about_the_beacon():
    st = analyse(load_toml(PUB / "range_only_unicycle.toml"), "numeric")
    (d,) = st.directions
    assert d.vector == {"x_r": "-y_r", "y_r": "x_r", "psi": "1"}
    assert d.kind == "rotation" and "about the origin" in d.reading and st.directions_complete


def test_scaling_symmetries_of_goodwin_and_lotka_volterra():
    st = analyse(load_toml(PUB / "lotka_volterra.toml"), "numeric", identify="all")
    (d,) = st.directions
    assert {k: v for k, v in d.vector.items() if v != "0"} == {"x2": "x2", "b": "-b"}
    assert d.kind == "scaling"
    st = analyse(load_toml(PUB / "goodwin.toml"), "numeric", identify="all")
    assert st.kernel_dim == 2 and st.directions_complete
    assert all(d.kind == "scaling" for d in st.directions)
    # each direction really is in the kernel: the variables it moves are unobservable
    moved = {k for d in st.directions for k, v in d.vector.items() if v != "0"}
    assert moved == {k for k, v in st.observable.items() if not v}


def test_rotation_with_an_unknown_current_depends_on_the_inputs():
    # Gadre & Stilwell: with constant velocity, position and v + c rotate together
    st = analyse(load_toml(PUB / "range_current.toml"), "numeric")
    (d,) = st.directions
    assert d.vector == {"x": "y", "y": "-x", "cx": "cy + v2", "cy": "-cx - v1"}
    assert "depending on the inputs" in d.reading


def test_translation_of_a_variable_the_output_never_sees():
    st = analyse(load_toml(PUB / "sir.toml"), "numeric", identify="all")
    kinds = sorted(d.kind for d in st.directions)
    assert kinds == ["scaling", "translation"]
    (t,) = [d for d in st.directions if d.kind == "translation"]
    assert {k for k, v in t.vector.items() if v != "0"} == {"R"}


# -- both methods agree -------------------------------------------------------------------------

def _models():
    out = [("unicycle", load_model("unicycle")), ("relative", load_model("relative"))]
    out += [(p.name, load_toml(p)) for p in sorted(EXAMPLES.glob("*.toml"))]
    return out


@pytest.mark.parametrize("name, model", _models(), ids=[n for n, _ in _models()])
def test_symbolic_and_numeric_agree_on_catalogue_and_examples(name, model):
    a = analyse(model, "symbolic")
    b = analyse(model, "numeric")
    assert (a.order, a.ranks, a.observable) == (b.order, b.ranks, b.observable)
    assert [d.vector for d in a.directions] == [d.vector for d in b.directions]


def test_symbolic_and_numeric_agree_on_fish():
    m = load_model("fish")
    a, b = analyse(m, "symbolic", order=1), analyse(m, "numeric", order=1)
    assert (a.rank, a.observable) == (b.rank, b.observable) and a.rank == 18


@pytest.mark.parametrize("name, model", _models()[:2] + [("fish", None)],
                         ids=["unicycle", "relative", "fish"])
def test_series_rows_equal_lie_gradients_entry_by_entry(name, model):
    """The Taylor-series rows k! d y_k/dz are grad L^k h (eq. 7) at the same point."""
    import mpmath

    model = load_model(name) if model is None else model
    m = model.numeric()
    order = 1 if name == "fish" else 3
    rng = np.random.default_rng(3)
    pt = {s: sp.Rational(int(rng.integers(-900, 900)), 97) for s in (*m.states, *m.inputs)}
    lie = lie_derivatives(m, order)
    with mpmath.workdps(60):
        series = T.observability_blocks(m.states, list(m.f), list(m.h), m.inputs, T.Real(),
                                        rng, order, point={k: mpmath.mpf(v.p) / v.q
                                                           for k, v in pt.items()})
        for k, G in enumerate(lie.gradients):
            E = G.xreplace(pt)
            for i in range(E.rows):
                for j in range(E.cols):
                    exact = sp.N(E[i, j], 60)
                    got = series.blocks[k][i][j]
                    assert abs(mpmath.mpf(str(exact)) - got) <= mpmath.mpf(10) ** -40 * (
                        1 + abs(got))


def test_exact_series_equals_exact_symbolic_evaluation():
    """Over F_p both methods produce the same matrix at the same point, entry by entry."""
    m = load_toml(PUB / "two_compartment.toml")
    aug = ident.augment(m, "all", 4)
    fld = T.ModP()
    budget = ident.Budget(None)
    pt = draw_point(fld, aug.variables, aug.model.inputs, 4, np.random.default_rng(5))
    grads = ident.SymbolicSource(aug, False, budget).gradients(4)
    ev = T.Evaluator(T.Ctx(fld, 0, pt.atom_seed), pt.values)
    sym = [[[ev(e) for e in G.row(i)] for i in range(G.rows)] for G in grads]
    num, _ = ident.NumericSource(aug, False, budget).blocks(pt, fld, 4)
    assert [[[int(v) % T.P for v in r] for r in b] for b in sym] == \
        [[[int(v) % T.P for v in r] for r in b] for b in num]


# -- the order chosen ---------------------------------------------------------------------------

def test_auto_order_stops_where_the_kalman_rank_stops():
    from tests.test_observability import linear_model

    # chain x0 <- x1 <- x2 <- x3 measured at x0: rank grows by one per order up to 4
    A = sp.Matrix([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    st = analyse(linear_model(A, sp.Matrix([[1, 0, 0, 0]])), "numeric")
    assert st.ranks == (1, 2, 3, 4) and st.order == 3 and "full" in st.stopping
    # x3 decoupled: stationary at rank 3 after order 2
    A = sp.Matrix([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 5]])
    st = analyse(linear_model(A, sp.Matrix([[1, 0, 0, 0]])), "symbolic")
    assert st.ranks == (1, 2, 3) and st.order == 2 and "stationary" in st.stopping
    assert st.observable == {"x0": True, "x1": True, "x2": True, "x3": False}


def test_auto_order_limit_reached_is_an_input_error():
    from tests.test_observability import linear_model

    A = sp.Matrix([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    with pytest.raises(InputError, match="still growing at order 1"):
        analyse(linear_model(A, sp.Matrix([[1, 0, 0, 0]])), "numeric", limit=1)


def test_budget_is_enforced():
    aug = ident.augment(load_toml(PUB / "siwr.toml"), "all", 10)
    budget = ident.Budget(0.0)
    with pytest.raises(BudgetExceeded, match="gave up at order"):
        ident.analyse(ident.NumericSource(aug, False, budget), aug, "auto", [], limit=10,
                      varying=False, budget=budget)


# -- unknown inputs --------------------------------------------------------------------------------

UI = """
name = "ui"
states = ["p", "v"]
inputs = ["u"]
unknown_inputs = ["w"]
[parameters]
c = 0.5
[dynamics]
p = "v"
v = "u - c*v + w"
[outputs]
y = "p"
"""


@pytest.mark.parametrize("method", ["symbolic", "numeric"])
def test_unknown_input_is_observable_from_the_second_derivative(tmp_path, method):
    path = tmp_path / "ui.toml"
    path.write_text(UI)
    d = derive(load_toml(path), method=method)
    # w = y'' - u + c y': observable at order 2, not before
    assert d.structure.observable == {"p": True, "v": True, "w": True}
    assert d.structure.order == 2
    st1 = analyse(load_toml(path), method, order=1)
    assert st1.observable == {"p": True, "v": True, "w": False}


def test_unknown_current_hides_the_position():
    d = derive(load_toml(EXAMPLES / "unknown_current.toml"), method="numeric")
    assert d.structure.observable == {"x_r": False, "y_r": False, "psi": True, "w1": False,
                                      "w2": False}


def test_unknown_inputs_clash_is_a_model_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(UI.replace('unknown_inputs = ["w"]', 'unknown_inputs = ["u"]'))
    with pytest.raises(ModelError, match="unknown_inputs: 'u' is also declared in inputs"):
        load_toml(path)
    path.write_text(UI.replace('unknown_inputs = ["w"]', 'unknown_inputs = ["p"]'))
    with pytest.raises(ModelError, match="declared both as state and as unknown input"):
        load_toml(path)
    path.write_text(UI.replace('y = "p"', 'y = "p + w"'))
    with pytest.raises(ModelError, match="outputs must not depend on inputs"):
        load_toml(path)


# -- identify / check input errors ---------------------------------------------------------------

def test_identify_and_check_errors():
    m = load_model("unicycle")
    with pytest.raises(InputError, match="^identify: unknown parameter.s. bogus"):
        derive(m, identify="bogus")
    with pytest.raises(InputError, match="^checks 'q\\*x_r': unknown name 'q'") as e:
        derive(m, checks=["q*x_r"])
    assert e.value.param == "checks"
    with pytest.raises(InputError, match="attribute access is not allowed"):
        derive(m, checks=["x_r.real"])
    with pytest.raises(InputError, match="call of undeclared function '__import__'"):
        derive(m, checks=["__import__('os')"])
    with pytest.raises(InputError, match="not of the input.s. u1"):
        derive(m, checks=["u1*x_r"])


@pytest.mark.parametrize("method", ["symbolic", "numeric"])
def test_checks_may_use_known_parameters(method):
    m = load_toml(PUB / "lotka_volterra.toml")
    st = analyse(m, method, identify="a", checks=["b*x2", "a*x1", "d*x2"])
    # with b known, x2 is observable: every check holds
    assert st.checks == {"b*x2": True, "a*x1": True, "d*x2": True}
    assert st.observable == {"x1": True, "x2": True, "a": True}


def test_identify_keeps_unicycle_answers_and_adds_parameter_verdicts():
    d = derive(load_model("unicycle"), order=3, identify="all")
    assert d.structure.observable["x_r"] and d.structure.observable["psi"]
    assert set(d.structure.observable) == {"x_r", "y_r", "psi", "v_xta", "v_yta"}
    assert d.rank.rank == d.structure.rank


FHN = """
name = "fitzhugh_nagumo"
states = ["V", "R"]
[parameters]
a = 0.2
b = 0.2
c = 3.0
[dynamics]
V = "c*(V - V**3/3 + R)"
R = "-(V - a + b*R)/c"
[outputs]
y = "V"
"""


def test_fitzhugh_nagumo_all_identifiable_and_a_parameter_is_called_one(tmp_path):
    # FitzHugh-Nagumo with the voltage measured: V, R observable, a, b, c identifiable
    # (Villaverde, Barreiro & Papachristodoulou, PLoS ONE 11(2) e0149137, 2016, the
    # STRIKE-GOLDD paper's example); written here, not in tests/models_published
    path = tmp_path / "fhn.toml"
    path.write_text(FHN)
    d = derive(load_toml(path), identify="all")
    assert d.structure.observable == {"V": True, "R": True, "a": True, "b": True, "c": True}
    # the one maximal minor is P / (27 c) with P not divisible by c: at c = 0 it is
    # undefined, not zero (an uncancelled numerator used to report "c = 0")
    assert not any(e.startswith("c = 0") for e in d.explained), d.explained
    # a parameter that is a factor of every minor is called a parameter: x1' = c x2,
    # x2' = -x1, y = x1 with c unknown has det O = -c x1
    path.write_text('name = "osc"\nstates = ["x1", "x2"]\n[parameters]\nc = 2.0\n'
                    '[dynamics]\nx1 = "c*x2"\nx2 = "-x1"\n[outputs]\ny = "x1"\n')
    d = derive(load_toml(path), identify="all")
    assert d.structure.observable == {"x1": True, "x2": True, "c": True}
    assert any(e.startswith("c = 0: the parameter c is zero") for e in d.explained), \
        d.explained


def test_a_point_of_a_higher_order_extends_the_point_of_a_lower_one():
    # what --order auto relies on when it raises the order on the evaluations it has
    model = load_toml(PUB / "range_tma.toml")
    aug = ident.augment(model, (), 4)
    fld = T.ModP()
    low = draw_point(fld, aug.variables, aug.model.inputs, 2, np.random.default_rng(9))
    high = draw_point(fld, aug.variables, aug.model.inputs, 4, np.random.default_rng(9))
    assert low.atom_seed == high.atom_seed
    assert {k: high.values[k] for k in low.values} == low.values
    assert len(high.values) > len(low.values)
