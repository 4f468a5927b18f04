"""SymPy -> CasADi code generation: agreement with SymPy, the translation table, emit."""

from __future__ import annotations

import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest
import sympy as sp

from obsanalysis import codegen
from obsanalysis.codegen import emit, model_functions, to_casadi
from obsanalysis.errors import UnsupportedExpression
from obsanalysis.model import Model
from obsanalysis.models import unicycle
from obsanalysis.symbolic.metrics import cost_metrics, det_Op, inv_cond, position_block

TOL = 1e-10
RNG_SEED = 20240601


def _close(a, b, tol=TOL):
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size == b.size == 1:  # scalars: CasADi gives (1, 1)
        a, b = a.ravel(), b.ravel()
    assert a.shape == b.shape, (a.shape, b.shape)
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol)


def _num(fn, *args):
    return np.asarray(fn(*args), float)


def _sympy_eval(expr, model: Model, x, u, p):
    sub = dict(zip(model.states, x))
    sub.update(zip(model.inputs, u))
    sub.update(zip(model.parameters, p))
    M = sp.Matrix(expr) if not isinstance(expr, sp.Expr) else sp.Matrix([expr])
    return np.array(M.xreplace(sub).evalf(30).tolist(), dtype=float)


def _unicycle_points(n=8):
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(n):
        x = np.array([rng.uniform(-8, 8), rng.uniform(-8, 8), rng.uniform(-np.pi, np.pi)])
        u = np.array([rng.uniform(0, 0.3), rng.uniform(-0.7, 0.7)])
        p = rng.uniform(-0.2, 0.2, 2)
        yield x, u, p


# -- unicycle ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def uni():
    model = unicycle()
    return model, model_functions(model)


def test_unicycle_functions_have_named_inputs_and_outputs(uni):
    _, mf = uni
    assert mf.f.name_in() == ["x", "u", "p"] and mf.f.name_out() == ["xdot"]
    assert mf.h.name_in() == ["x", "p"] and mf.h.name_out() == ["y"]
    assert mf.H.name_out() == ["dh_dx"]
    for name in ("Op", "det", "inv_cond", "O1", "O2", "metrics"):
        assert getattr(mf, name).name_in() == ["x", "u", "p"]
    assert (mf.nx, mf.nu, mf.np) == (3, 2, 2)


def test_unicycle_f_h_H_match_sympy(uni):
    model, mf = uni
    H_sym = model.h.jacobian(sp.Matrix(model.states))
    for x, u, p in _unicycle_points():
        _close(_num(mf.f, x, u, p), _sympy_eval(model.f, model, x, u, p))
        _close(_num(mf.h, x, p), _sympy_eval(model.h, model, x, u, p))
        _close(_num(mf.H, x, p), _sympy_eval(H_sym, model, x, u, p))


def test_unicycle_position_block_and_metrics_match_sympy(uni):
    model, mf = uni
    Op = position_block(model)
    costs = cost_metrics(Op)
    exprs = {"Op": Op, "det": det_Op(Op), "inv_cond": inv_cond(Op),
             "O1": costs["O1"], "O2": costs["O2"]}
    for x, u, p in _unicycle_points():
        for name, expr in exprs.items():
            _close(_num(getattr(mf, name), x, u, p), _sympy_eval(expr, model, x, u, p))


def test_unicycle_metrics_match_numpy_svd(uni):
    """O_p typed in from eq. (10), then det, C^-1 = s_min/s_max, O1, O2 and sigma_min."""
    _, mf = uni
    for x, u, p in _unicycle_points():
        vx, vy = u[0] * np.cos(x[2]) - p[0], u[0] * np.sin(x[2]) - p[1]
        Op = np.array([[x[0], x[1]], [vx, vy]])
        _close(_num(mf.Op, x, u, p), Op)
        s = np.linalg.svd(Op, compute_uv=False)
        det = np.linalg.det(Op)
        _close(_num(mf.det, x, u, p), det)
        _close(_num(mf.inv_cond, x, u, p), s[-1] / s[0])
        _close(_num(mf.O2, x, u, p), -det**2)
        O1, O2, smin = _num(mf.metrics, x, u, p).ravel()
        _close(O1, -s[-1] / s[0])
        _close(O2, -det**2)
        _close(smin, s[-1], tol=1e-9)


def test_sigma_min_is_zero_when_O_p_is_singular(uni):
    _, mf = uni
    # velocity parallel to the relative position: det = 0, sigma_min = 0
    x, u, p = np.array([3.0, 4.0, np.arctan2(4.0, 3.0)]), np.array([0.2, 0.0]), np.zeros(2)
    O1, O2, smin = _num(mf.metrics, x, u, p).ravel()
    assert abs(O2) < 1e-20 and abs(O1) < 1e-9 and abs(smin) < 1e-6


# -- every supported function ---------------------------------------------------------------

def _all_functions_model() -> Model:
    """Every entry of codegen.FUNCTIONS, sqrt, rational and negative powers, pi and E.

    The non-smooth functions (Abs, sign, Min, Max) sit in the dynamics of ``c``, which is
    not a position state, so the position block O_p (built from d/d(a, b) of the range's
    Lie derivative) stays differentiable.
    """
    a, b, c = sp.symbols("a b c", real=True)
    w = sp.Symbol("w", real=True)
    k = sp.Symbol("k", real=True)
    f = sp.Matrix([
        sp.sin(a) * sp.cos(b) + sp.tan(c) + sp.asin(a) + sp.acos(b) + sp.atan(k * c)
        + sp.atan2(a, b + c) + w * c**3 + sp.pi * sp.E * a,
        sp.sinh(a) + sp.cosh(b) * sp.tanh(c) + sp.exp(a * w) * sp.log(b) + sp.sqrt(a)
        + a ** sp.Rational(1, 3) + b ** sp.Rational(-3, 2) + 1 / c + c**-2 + a**-3
        + 1 / sp.sqrt(b),
        sp.Abs(a - b) + sp.sign(b - c) * c + sp.Min(a, b) + sp.Max(b, c),
    ])
    h = sp.Matrix([(a**2 + b**2) / 2, c])
    return Model(name="allfun", states=(a, b, c), inputs=(w,), parameters={k: 0.7}, f=f, h=h,
                 output_names=("r", "c"), position=(0, 1), range_output=0)


def _function_classes(expr) -> set:
    found = set()
    for node in sp.preorder_traversal(expr):
        if isinstance(node, sp.Function) or isinstance(node, (sp.Min, sp.Max)):
            found.add(node.func)
    return found


def test_all_functions_model_covers_the_whole_table():
    model = _all_functions_model()
    used = _function_classes(model.f)
    missing = [fn.__name__ for fn in codegen.FUNCTIONS if fn not in used]
    assert not missing, f"test model does not exercise {missing}"
    pows = {node.args[1] for node in sp.preorder_traversal(model.f) if node.is_Pow}
    assert {sp.S.Half, -sp.S.Half, sp.Integer(-1), sp.Integer(-2)} <= pows
    assert any(e.is_Rational and not e.is_Integer and abs(e) != sp.S.Half for e in pows)
    assert any(e.is_Integer and e < -2 for e in pows)


def test_all_functions_model_matches_sympy():
    model = _all_functions_model()
    mf = model_functions(model)
    a, b, _ = model.states
    H_sym = model.h.jacobian(sp.Matrix(model.states))
    # O_p by hand in SymPy: gradients of h_r and of its Lie derivative w.r.t. (a, b)
    hr = model.h[0]
    L1 = sum(sp.diff(hr, s) * fi for s, fi in zip(model.states, model.f))
    Op = sp.Matrix([[sp.diff(hr, a), sp.diff(hr, b)], [sp.diff(L1, a), sp.diff(L1, b)]])
    det = Op.det()
    rng = np.random.default_rng(RNG_SEED + 1)
    points = [rng.uniform(0.1, 0.9, 3) for _ in range(5)]
    # sign, Abs, Min, Max on both sides of their switch
    points += [np.array(x) for x in ([0.2, 0.6, 0.4], [0.6, 0.2, 0.4], [0.3, 0.4, 0.8])]
    for x in points:  # inside the domains of asin, acos, log, sqrt and the powers
        u, p = rng.uniform(-1, 1, 1), [0.7]
        _close(_num(mf.f, x, u, p), _sympy_eval(model.f, model, x, u, p))
        _close(_num(mf.h, x, p), _sympy_eval(model.h, model, x, u, p))
        _close(_num(mf.H, x, p), _sympy_eval(H_sym, model, x, u, p))
        Opn = _sympy_eval(Op, model, x, u, p)
        _close(_num(mf.Op, x, u, p), Opn)
        _close(_num(mf.det, x, u, p), _sympy_eval(det, model, x, u, p))
        s = np.linalg.svd(Opn, compute_uv=False)
        _close(_num(mf.inv_cond, x, u, p), s[-1] / s[0])
        _close(_num(mf.metrics, x, u, p).ravel()[2], s[-1], tol=1e-9)


def test_non_smooth_function_in_position_dynamics_is_refused_not_guessed():
    """d max(a, b)/da is a step (Heaviside), which the table leaves out on purpose: O_p of
    such a model is an error naming it, not a guessed smoothing."""
    a, b = sp.symbols("a b", real=True)
    model = Model(name="kink", states=(a, b), inputs=(), parameters={},
                  f=sp.Matrix([sp.Max(a, b), 1]), h=sp.Matrix([(a**2 + b**2) / 2]),
                  output_names=("r",), position=(0, 1), range_output=0)
    with pytest.raises(UnsupportedExpression, match="Derivative|Heaviside|DiracDelta"):
        model_functions(model)


def test_common_subexpressions_are_shared():
    a, b = sp.symbols("a b", real=True)
    e = sp.sin(a * b)
    xs = ca.SX.sym("x", 2)
    out = to_casadi([e, e + 1, 2 * e, e**2], {a: xs[0], b: xs[1]})
    fn = ca.Function("g", [xs], [out])
    n_sin = sum(fn.instruction_id(i) == ca.OP_SIN for i in range(fn.n_instructions()))
    assert n_sin == 1


@pytest.mark.parametrize("node, name", [
    (lambda a: sp.gamma(a), "gamma"),
    (lambda a: sp.besselj(0, a), "besselj"),
    (lambda a: sp.floor(a) + 1, "floor"),
])
def test_unsupported_node_raises_naming_it(node, name):
    a = sp.Symbol("a", real=True)
    with pytest.raises(UnsupportedExpression, match=name):
        to_casadi([sp.sin(a) + node(a)], {a: ca.SX.sym("a")})
    model = Model(name="bad", states=(a,), inputs=(), parameters={}, f=sp.Matrix([node(a)]),
                  h=sp.Matrix([a]), output_names=("a",))
    with pytest.raises(UnsupportedExpression, match=name):
        model_functions(model)


def test_undeclared_symbol_is_named():
    a, q = sp.symbols("a q")
    with pytest.raises(UnsupportedExpression, match=r"\bq\b"):
        to_casadi([a + q], {a: ca.SX.sym("a")})


# -- emit -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def emitted(tmp_path_factory):
    d = tmp_path_factory.mktemp("emit")
    model = unicycle()
    paths = emit(model, d)
    return model, model_functions(model), d, paths


def test_emit_writes_loadable_casadi_files(emitted):
    _, mf, d, paths = emitted
    assert all(p.exists() for p in paths)
    casadi_files = sorted(p.name for p in paths if p.suffix == ".casadi")
    assert casadi_files == sorted(f"unicycle_{n}.casadi" for n in mf.functions)
    for name, fn in mf.functions.items():
        loaded = ca.Function.load(str(d / f"unicycle_{name}.casadi"))
        assert loaded.name_in() == fn.name_in() and loaded.name_out() == fn.name_out()
        for x, u, p in _unicycle_points(3):
            args = (x, p) if fn.n_in() == 2 else (x, u, p)
            np.testing.assert_array_equal(_num(loaded, *args), _num(fn, *args))


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not available")
def test_emitted_c_compiles_and_gives_the_same_numbers(emitted, tmp_path):
    _, mf, d, _ = emitted
    src = d / "unicycle_functions.c"
    assert src.exists() and (d / "unicycle_functions.h").exists()
    lib = tmp_path / "libunicycle.so"
    r = subprocess.run(["gcc", "-fPIC", "-shared", "-O2", str(src), "-o", str(lib), "-lm"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    for name in ("f", "h", "H", "O1", "O2", "metrics"):
        ext = ca.external(name, str(lib))
        fn = mf.functions[name]
        for x, u, p in _unicycle_points(3):
            args = (x, p) if fn.n_in() == 2 else (x, u, p)
            _close(_num(ext, *args), _num(fn, *args), tol=1e-12)
