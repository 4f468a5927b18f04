"""Lie derivatives of the outputs along the dynamics, eq. (6).

The heavy differentiation runs in SymEngine (SymPy-compatible, much faster on the
fish's large Jacobians); SymPy objects are what goes in and comes out.
"""

from __future__ import annotations

from dataclasses import dataclass

import symengine as se
import sympy as sp

from ..errors import InputError
from ..model import Model

MAX_ORDER = 12  # beyond this the expressions explode and nothing new is learnt in practice


@dataclass(frozen=True)
class LieResult:
    """``L_f^k h`` (o x 1) and ``grad_x L_f^k h`` (o x n) for k = 0..order (eqs. 6-7).

    ``input_derivatives`` lists, per input, the symbols of its time derivatives that
    appear (empty when inputs are held constant, as in the paper).
    """

    order: int
    derivatives: tuple
    gradients: tuple
    input_derivatives: tuple


def check_order(order) -> int:
    """Validate the Lie order ``l`` of eq. (7)."""
    if isinstance(order, bool) or not isinstance(order, int):
        raise InputError(f"order must be an integer, not {order!r}")
    if not 0 <= order <= MAX_ORDER:
        raise InputError(f"order must be between 0 and {MAX_ORDER}, not {order}")
    return order


def input_derivative_symbols(model: Model, order: int) -> list[list[sp.Symbol]]:
    """Symbols ``u_d1, u_d2, ...`` for the time derivatives of each input, up to ``order``."""
    return [[sp.Symbol(f"{u.name}_d{j}", real=True) for j in range(1, order + 1)]
            for u in model.inputs]


def _to_se(expr):
    return se.Matrix(sp.Matrix(expr).tolist())


def _to_sympy(e, names: dict, back: dict):
    """SymPy form of the SymEngine expression ``e`` with the model's own symbols (``names``:
    name -> Symbol, with assumptions). Sums, products, powers, integers and rationals are
    rebuilt here in one pass (SymEngine's ``_sympy_`` followed by the ``xreplace`` that
    restores the assumptions builds every node twice); any other node takes that route."""
    if isinstance(e, se.Symbol):
        return names.get(e.name) or sp.Symbol(e.name)
    if isinstance(e, se.Integer):
        return sp.Integer(int(e))
    if isinstance(e, se.Rational):
        return sp.Rational(int(e.p), int(e.q))
    if isinstance(e, (se.Add, se.Mul, se.Pow)):
        op = sp.Add if isinstance(e, se.Add) else sp.Mul if isinstance(e, se.Mul) else sp.Pow
        return op(*(_to_sympy(a, names, back) for a in e.args))
    return e._sympy_().xreplace(back)


def _from_se(matrix, symbols) -> sp.Matrix:
    names = {s.name: s for s in symbols}
    back = {sp.Symbol(s.name): s for s in symbols}  # SymEngine drops assumptions
    # entry by entry: one SymPy Matrix built at the end, not three on the way
    entries = [_to_sympy(e, names, back) for e in matrix]
    M = sp.Matrix(matrix.rows, matrix.cols, entries)
    # SymEngine leaves d|x|/dx, d max(a, b)/da unevaluated; SymPy knows them (sign, Heaviside)
    if any(e.has(sp.Derivative) for e in entries):
        M = M.replace(lambda e: isinstance(e, sp.Derivative), lambda e: e.doit())
    return M


def lie_derivatives(model: Model, order: int, input_derivatives: bool = False) -> LieResult:
    """Compute ``L_f^0 h, ..., L_f^order h`` (eq. 6) and their state gradients (rows of eq. 7).

    Parameters
    ----------
    model : Model
    order : int
        The largest k (the paper's l in eq. 7).
    input_derivatives : bool
        If False, inputs are held constant (the paper). If True, inputs are time-varying:
        ``L^{k+1} h = d(L^k h)/dx f + sum_j d(L^k h)/du^(j) u^(j+1)`` with the input
        derivatives as extra symbols (the extended system STRIKE-GOLDD uses); the
        highest derivative is taken as constant.
    """
    order = check_order(order)
    ud = input_derivative_symbols(model, order) if input_derivatives else []
    x = se.Matrix([se.Symbol(s.name) for s in model.states])
    f = _to_se(model.f)
    # chain u -> u_d1 -> u_d2 ...: each symbol's time derivative is the next one
    chain = [(se.Symbol(a.name), se.Symbol(b.name))
             for u, ds in zip(model.inputs, ud) for a, b in zip([u, *ds][:-1], ds)]
    z = se.Matrix([a for a, _ in chain]) if chain else None
    zdot = se.Matrix([b for _, b in chain]) if chain else None
    L = _to_se(model.h)
    values, grads = [L], [L.jacobian(x)]
    for _ in range(order):
        L = grads[-1] * f
        if z is not None:
            L = L + values[-1].jacobian(z) * zdot
        values.append(L)
        grads.append(L.jacobian(x))
    symbols = [*model.states, *model.inputs, *model.parameters, *(s for ds in ud for s in ds)]
    return LieResult(
        order=order,
        derivatives=tuple(_from_se(v, symbols) for v in values),
        gradients=tuple(_from_se(g, symbols) for g in grads),
        input_derivatives=tuple(tuple(ds) for ds in ud),
    )


class ExpansionTooLarge(InputError):
    """The expanded Lie derivatives passed the size limit (``auto`` then goes numeric)."""

    def __init__(self, order: int, size: int, limit: int):
        super().__init__(f"symbolic Lie derivatives of order {order} reach {size} characters "
                         f"(limit {limit})")
        self.order, self.size, self.limit = order, size, limit


def lie_series(model: Model, input_derivatives: bool = False, *, size_limit: int | None = None,
               results: list | None = None):
    """Yield ``grad_x L_f^k h`` (SymPy, o x n) for k = 0, 1, 2, ... without an end.

    The same recursion as :func:`lie_derivatives` (whose answers it reproduces order by
    order), one order at a time, so that the order can be chosen as it goes. With
    ``size_limit`` the printed size (SymEngine, linear time) of the entries of each new
    ``grad L_f^k h`` that will be evaluated is measured, i.e. leaving out the columns of
    directly measured states (constant unit rows, see
    :meth:`obsanalysis.symbolic.identifiability.SymbolicSource.pivots`), and
    :class:`ExpansionTooLarge` raised past it. ``results``, if given, receives
    ``(L_f^k h, grad L_f^k h)`` as SymPy matrices.
    """
    x = se.Matrix([se.Symbol(s.name) for s in model.states])
    f = _to_se(model.f)
    u_syms = [[se.Symbol(u.name)] for u in model.inputs]
    symbols = [*model.states, *model.inputs, *model.parameters]
    L = _to_se(model.h)
    k = 0
    pivoted: set = set()
    while True:
        G = L.jacobian(x)
        if size_limit is not None:
            rows = list(range(G.rows))
            changed = True
            while changed:
                changed = False
                for i in rows:
                    nz = [j for j in range(G.cols) if j not in pivoted and G[i, j] != 0]
                    if len(nz) == 1 and G[i, nz[0]].is_Number:
                        pivoted.add(nz[0])
                        rows.remove(i)
                        changed = True
                        break
            size = sum(len(str(G[i, j])) for i in rows for j in range(G.cols)
                       if j not in pivoted)
            if size > size_limit:
                raise ExpansionTooLarge(k, size, size_limit)
        ud = [sp.Symbol(f"{u.name}_d{j}", real=True) for u in model.inputs
              for j in range(1, k + 1)]
        Gs = _from_se(G, [*symbols, *ud])
        if results is not None:
            results.append((_from_se(L, [*symbols, *ud]), Gs))
        yield Gs
        nxt = G * f
        if input_derivatives:
            for chain in u_syms:
                for a, j in zip(chain, range(len(chain))):
                    b = se.Symbol(f"{chain[0].name}_d{j + 1}")
                    nxt = nxt + L.jacobian(se.Matrix([a])) * se.Matrix([b])
                chain.append(se.Symbol(f"{chain[0].name}_d{len(chain)}"))
        L = nxt
        k += 1
