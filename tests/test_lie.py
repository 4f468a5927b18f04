"""Lie derivatives (eq. 6): the linear-system oracle and the input-derivative mode."""

import numpy as np
import pytest
import sympy as sp

from obsanalysis.errors import InputError
from obsanalysis.model import Model
from obsanalysis.models import load_model
from obsanalysis.symbolic.lie import lie_derivatives


def linear_model(A, C, name="linear"):
    """``xdot = A x``, ``y = C x`` as a Model (no inputs)."""
    n = A.shape[0]
    x = sp.symbols(f"x0:{n}", real=True)
    X = sp.Matrix(x)
    return Model(name=name, states=x, inputs=(), parameters={}, f=sp.Matrix(A) * X,
                 h=sp.Matrix(C) * X, output_names=tuple(f"y{i}" for i in range(C.shape[0]))), X


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linear_lie_derivatives_are_C_A_power_k_x(seed):
    rng = np.random.default_rng(seed)
    n, o, order = 4, 2, 4
    A = sp.Matrix(rng.integers(-3, 4, size=(n, n)).tolist())
    C = sp.Matrix(rng.integers(-2, 3, size=(o, n)).tolist())
    model, X = linear_model(A, C)
    lie = lie_derivatives(model, order)
    for k in range(order + 1):
        assert sp.expand(lie.derivatives[k] - C * A**k * X) == sp.zeros(o, 1)
        assert lie.gradients[k] == C * A**k


def test_unicycle_first_derivatives():
    m = load_model("unicycle")
    x, y, psi = m.states
    u1, u2 = m.inputs
    vx, vy = m.parameters
    lie = lie_derivatives(m, 2)
    assert sp.expand(lie.derivatives[1][0] - (x * (u1 * sp.cos(psi) - vx)
                                             + y * (u1 * sp.sin(psi) - vy))) == 0
    assert lie.derivatives[1][1] == u2
    assert lie.derivatives[2][1] == 0


def test_input_derivative_mode_adds_the_chain_rule_terms():
    m = load_model("unicycle")
    x, y, psi = m.states
    u1, u2 = m.inputs
    lie = lie_derivatives(m, 2, input_derivatives=True)
    names = [[s.name for s in ds] for ds in lie.input_derivatives]
    assert names == [["u1_d1", "u1_d2"], ["u2_d1", "u2_d2"]]
    u1d1 = lie.input_derivatives[0][0]
    u2d1 = lie.input_derivatives[1][0]
    # L^2 of psi: d(u2)/dt = u2_d1 (zero with constant inputs)
    assert lie.derivatives[2][1] == u2d1
    # L^2 of the range gains u1_d1 * d(L^1)/du1 = u1_d1 (x cos psi + y sin psi)
    const = lie_derivatives(m, 2).derivatives[2][0]
    extra = sp.expand(lie.derivatives[2][0] - const)
    assert sp.expand(extra - u1d1 * (x * sp.cos(psi) + y * sp.sin(psi))) == 0


@pytest.mark.parametrize("order, message", [(-1, "between 0 and 12, not -1"),
                                            (99, "between 0 and 12, not 99"),
                                            (1.5, "must be an integer")])
def test_bad_orders(order, message):
    with pytest.raises(InputError, match=message):
        lie_derivatives(load_model("unicycle"), order)


# the fish's gradients up to order 1 hold every kind of node its order-2 ones hold (sums,
# products, powers, halves, rationals) at 1 s instead of 17 s; order 2 is the slow tier's
@pytest.mark.parametrize("fish_order", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_the_one_pass_conversion_from_symengine_is_symengines_own(fish_order):
    """``lie._to_sympy`` rebuilds sums, products and powers itself: node for node the same
    SymPy expression as SymEngine's ``_sympy_`` with the symbols' assumptions restored, on
    every gradient of the fish (sqrt, sin, cos, rationals) and the unicycle."""
    import symengine as se
    import sympy as sp

    from obsanalysis.models import load_model
    from obsanalysis.symbolic import lie

    for name, order in (("fish", fish_order), ("unicycle", 3)):
        m = load_model(name)
        syms = [*m.states, *m.inputs, *m.parameters]
        names, back = {s.name: s for s in syms}, {sp.Symbol(s.name): s for s in syms}
        for G in lie.lie_derivatives(m, order).gradients:
            for e in lie._to_se(G):
                assert sp.srepr(lie._to_sympy(e, names, back)) == \
                    sp.srepr(e._sympy_().xreplace(back))
    x = se.Symbol("x")
    assert lie._to_sympy(se.Rational(2, 3) * x ** -2 + se.sin(x), {}, {}) == \
        sp.Rational(2, 3) / sp.Symbol("x") ** 2 + sp.sin(sp.Symbol("x"))
