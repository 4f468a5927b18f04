"""SymPy -> CasADi: the only module that touches both.

Expressions are translated node by node through an explicit table (:data:`FUNCTIONS`);
an unsupported node raises :class:`~obsanalysis.errors.UnsupportedExpression` naming it.
Translation is memoised on the (hash-consed) SymPy nodes, so every common subexpression
becomes one shared CasADi SX node.

The named CasADi Functions built here (:func:`model_functions`) are what estimation,
control and the closed loop see; they never see SymPy.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import sympy as sp

from .errors import UnsupportedExpression
from .model import Model
from .symbolic.metrics import cost_metrics, det_Op, inv_cond, position_block

# SymPy function class -> CasADi callable; the whole of what is supported.
FUNCTIONS = {
    sp.sin: ca.sin, sp.cos: ca.cos, sp.tan: ca.tan,
    sp.asin: ca.asin, sp.acos: ca.acos, sp.atan: ca.atan,
    sp.sinh: ca.sinh, sp.cosh: ca.cosh, sp.tanh: ca.tanh,
    sp.exp: ca.exp, sp.log: ca.log,
    sp.Abs: ca.fabs, sp.sign: ca.sign,
    sp.atan2: ca.atan2,
    sp.Min: ca.fmin, sp.Max: ca.fmax,
}


class _Translator:
    """Memoised SymPy -> SX translation for one symbol table."""

    def __init__(self, symbols: dict):
        self.memo = dict(symbols)

    def __call__(self, e):
        try:
            return self.memo[e]
        except KeyError:
            pass
        out = self._node(e)
        self.memo[e] = out
        return out

    def _node(self, e):
        if e.is_Number:
            return ca.SX(float(e))
        if e is sp.pi:
            return ca.SX(ca.pi)
        if e is sp.E:
            return ca.SX(ca.exp(1))
        if e.is_Symbol:
            raise UnsupportedExpression(f"symbol {e} is not an input of the function being built")
        if e.is_Add:
            args = [self(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = out + a
            return out
        if e.is_Mul:
            args = [self(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = out * a
            return out
        if e.is_Pow:
            base, ex = e.args
            b = self(base)
            if ex == sp.S.Half:
                return ca.sqrt(b)
            if ex == -sp.S.Half:
                return 1 / ca.sqrt(b)
            if ex.is_Integer:
                k = int(ex)
                if k == -1:
                    return 1 / b
                if k < 0:
                    return 1 / ca.power(b, -k) if -k > 2 else 1 / (b * b)
                return b * b if k == 2 else ca.power(b, k)
            return ca.power(b, self(ex))
        fn = FUNCTIONS.get(type(e)) or FUNCTIONS.get(e.func)
        if fn is not None:
            return fn(*[self(a) for a in e.args])
        raise UnsupportedExpression(
            f"cannot translate {type(e).__name__} ({str(e)[:60]}) to CasADi: "
            f"supported functions are {', '.join(sorted(f.__name__ for f in FUNCTIONS))}"
        )


def to_casadi(exprs, symbols: dict) -> ca.SX:
    """Translate a SymPy matrix (or list) into a dense SX column/matrix.

    Parameters
    ----------
    exprs : sympy.Matrix or sequence of sympy.Expr
    symbols : dict
        SymPy symbol -> SX scalar for every free symbol.
    """
    return _matrix(exprs, _Translator(symbols))


def _matrix(exprs, tr: _Translator) -> ca.SX:
    M = sp.Matrix(exprs)
    out = ca.SX(M.shape[0], M.shape[1])
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            out[i, j] = tr(M[i, j])
    return out


@dataclass(frozen=True)
class ModelFunctions:
    """Named CasADi Functions of one model (all inputs and outputs named).

    ``f(x, u, p) -> xdot`` (eq. 5), ``h(x, p) -> y``, ``H(x, p) -> dh/dx``,
    ``Op(x, u, p) -> O_p`` (eq. 10/21), ``det``, ``inv_cond``, ``O1``, ``O2`` (eq. 14) and
    ``metrics(x, u, p) -> [O1, O2, sigma_min]``.
    """

    name: str
    nx: int
    nu: int
    np: int
    state_names: tuple
    input_names: tuple
    parameter_names: tuple
    parameter_values: tuple
    position: tuple | None
    range_output: int | None
    functions: dict

    def __getattr__(self, item):
        try:
            return self.__dict__["functions"][item]
        except KeyError:
            raise AttributeError(item) from None

    @property
    def p_default(self):
        return list(self.parameter_values)


def model_functions(model: Model) -> ModelFunctions:
    """Build every CasADi Function of ``model`` once (build once, call many)."""
    x = ca.SX.sym("x", model.n)
    u = ca.SX.sym("u", model.m)
    p = ca.SX.sym("p", len(model.parameters))
    table = {s: x[i] for i, s in enumerate(model.states)}
    table.update({s: u[i] for i, s in enumerate(model.inputs)})
    table.update({s: p[i] for i, s in enumerate(model.parameters)})
    tr = _Translator(table)

    def col(M):
        return _matrix(M, tr)

    fx = col(model.f)
    hx = col(model.h)
    fns = {
        "f": ca.Function("f", [x, u, p], [fx], ["x", "u", "p"], ["xdot"]),
        "h": ca.Function("h", [x, p], [hx], ["x", "p"], ["y"]),
        "H": ca.Function("H", [x, p], [ca.jacobian(hx, x)], ["x", "p"], ["dh_dx"]),
    }
    if model.position is not None and model.range_output is not None:
        Op = position_block(model)
        Ops = col(Op)
        costs = cost_metrics(Op)
        det_s, ic_s = col([det_Op(Op)])[0], col([inv_cond(Op)])[0]
        O1, O2 = col([costs["O1"]])[0], col([costs["O2"]])[0]
        # sigma_min of a 2x2 in closed form: sqrt((F - sqrt(F^2 - 4 det^2)) / 2)
        F = ca.sumsqr(Ops)
        smin = ca.sqrt(ca.fmax(F - ca.sqrt(ca.fmax(F * F - 4 * det_s**2, 0)), 0) / 2)
        args, names = [x, u, p], ["x", "u", "p"]
        fns.update({
            "Op": ca.Function("Op", args, [Ops], names, ["Op"]),
            "det": ca.Function("det", args, [det_s], names, ["det"]),
            "inv_cond": ca.Function("inv_cond", args, [ic_s], names, ["inv_cond"]),
            "O1": ca.Function("O1", args, [O1], names, ["O1"]),
            "O2": ca.Function("O2", args, [O2], names, ["O2"]),
            "metrics": ca.Function("metrics", args, [ca.vertcat(O1, O2, smin)], names,
                                   ["O1_O2_sigma_min"]),
        })
    return ModelFunctions(
        name=model.name, nx=model.n, nu=model.m, np=len(model.parameters),
        state_names=tuple(model.state_names), input_names=tuple(model.input_names),
        parameter_names=tuple(model.parameter_names),
        parameter_values=tuple(model.parameter_values.values()),
        position=model.position, range_output=model.range_output, functions=fns,
    )


def emit(model: Model, directory) -> list[Path]:
    """Save every Function (``Function.save``, ``.casadi``) and C source into ``directory``.

    Returns the written paths. The C file ``<model>_functions.c`` holds all Functions
    and can be compiled into a shared library (``gcc -fPIC -shared -O2``).
    """
    from .results import check_writable, write_error

    d = check_writable(directory, "directory")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(d, e) from None
    mf = model_functions(model)
    written = []
    for name, fn in mf.functions.items():
        path = d / f"{model.name}_{name}.casadi"
        fn.save(str(path))
        written.append(path)
    cg = ca.CodeGenerator(f"{model.name}_functions.c", {"with_header": True})
    for fn in mf.functions.values():
        cg.add(fn)
    cg.generate(str(d) + os.sep)  # a prefix, not a chdir: other threads keep their cwd
    written += [d / f"{model.name}_functions.c", d / f"{model.name}_functions.h"]
    return written
