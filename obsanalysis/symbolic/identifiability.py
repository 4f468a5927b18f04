"""Per-variable observability and identifiability, functions of the variables, the order.

The questions STRIKE-GOLDD (Villaverde et al., PLoS Comput Biol 12(10), 2016) and
StructuralIdentifiability.jl (Dong et al., "Differential elimination for dynamical models
via projections with applications to structural identifiability", SIAM J. Appl. Algebra
Geometry 7(1), 2023) answer, on the observability matrix O of an *augmented* system:

* **Parameters as unknowns** (``identify``): each identified parameter p becomes a state
  with ``pdot = 0``; local structural identifiability of p is then local observability
  of that state.
* **Unknown inputs** (``unknown_inputs``): as in STRIKE-GOLDD's ORC-DF (Martinez &
  Villaverde, "Nonlinear observability algorithms with known and unknown inputs",
  Mathematics 8(11), 2020), an unknown input w and its derivatives ``w, w_d1, ...,
  w_d(K-1)`` become states with ``w_d(j)' = w_d(j+1)`` and the last one constant, K the
  Lie order; their values at t = 0 are unknowns like the states.
* **Verdicts**: variable z_j is locally observable iff deleting column j of O lowers its
  rank; a function g iff appending ``grad g`` does not raise it (:mod:`.rowspace`).
* **Order**: ``order="auto"`` raises the Lie order until the rank stops growing or is
  full. For a system whose inputs are held constant the filtration of row spaces
  ``span dL^0 h ⊆ span {dL^0 h, dL^1 h} ⊆ ...`` is stationary as soon as one step adds
  nothing (the next Lie derivative's differential is then a combination of the previous
  ones with function coefficients, and so are all later ones), so stopping there is exact,
  and it happens at order at most N - 1 for N variables. The same one-step criterion is
  exact in the two other cases, so ``auto`` certifies its order there too:

  - *time-varying known inputs* (``--input-derivatives``): the input derivatives
    ``u, u_d1, u_d2, ...`` are free symbols of the coefficient field and the gradients are
    taken in the variables z only. If ``d_z L^(k+1) h`` lies in the span of
    ``d_z L^j h`` (j <= k), then locally ``L^(k+1) h = phi(L^0 h, ..., L^k h, u, u_d1,
    ...)`` (the map ``(z, u..) -> (L^0 h, ..., L^k h, u..)`` has constant rank, its
    differential block-triangular), and ``L^(k+2) h = sum_j d_j phi L^(j+1) h + sum_i
    d_(u_di) phi u_d(i+1)`` has its z-gradient in the same span: nothing is added at any
    later order.
  - *unknown inputs*: the dimension counted is that of the observable functions of the
    states, parameters and unknown inputs, ``m_k = rank O_k - rank W_k`` (W_k the columns
    of the unknown inputs' derivatives ``w_d1, w_d2, ...`` in O_k). Its increment is
    ``delta_k - sigma_k``, where ``delta_k`` (the rank added by order k) is nonincreasing
    (the argument above, with every variable differentiated) and ``sigma_k`` (the rank
    added to W) is nondecreasing: the rank increments of the input-output map in the
    input derivatives (Di Benedetto, Grizzle & Moog, "Rank invariants of nonlinear
    systems", SIAM J. Control Optim. 27(3), 1989; for linear systems the Toeplitz matrix
    of the Markov parameters). So the increments of ``m_k`` are nonincreasing and one
    order without growth ends it. The derivative chains are long enough for the orders
    examined (each chain has as many links as the largest order), so their truncation
    never enters.

O is evaluated at random points by either method, exactly over F_p where the expressions
allow it (:mod:`.taylor`), else at 50 digits: ``symbolic`` evaluates the expanded Lie
derivatives (:mod:`.lie`), ``numeric`` the truncated Taylor series of the solution without
expanding anything. Every rank is the maximum over :data:`POINTS` independent points.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from ..errors import BudgetExceeded, InputError
from ..model import Model
from . import rowspace as rs
from . import taylor as T
from .points import PointSpec, draw_point
from .precision import WIDER_SCALES
from .symmetries import Direction, directions

POINTS = 2            # independent random points for every rank
PATIENCE = 1          # orders without growth before auto stops: one, exact in every case
#                       (module docstring; it was 3, a heuristic, for time-varying and
#                       unknown inputs)
UNKNOWN_INPUT_ORDER = 12  # default largest order (chain length) with unknown inputs
NUMERIC_MAX_ORDER = 1000   # the exact vectorised series (.fastseries) go to 2047; the
#                            general evaluator of .taylor is practical to about 50
SYMBOLIC_MAX_ORDER = 12
# characters of one order's evaluated gradient entries beyond which ``auto`` goes numeric:
# the symbolic evaluation's cost grows about linearly with that size (on the models of
# benchmarks/bench_identifiability.py: SIWR and Goodwin at order 4 are about 30 000
# characters, order 5 ten times more), while the numeric method's stays small at order 8;
# the fish's order-1 matrix is about 24 000 characters but only ~1 000 outside the
# pivoted columns of its directly measured states.
AUTO_SIZE_LIMIT = 20_000


# -- time budget ------------------------------------------------------------------------------

class Budget:
    """A wall-clock budget; ``check(order)`` raises :class:`BudgetExceeded` once spent."""

    def __init__(self, seconds: float | None):
        self.seconds = seconds
        self.start = time.monotonic()
        self.order = 0

    def elapsed(self) -> float:
        return time.monotonic() - self.start

    def message(self) -> str:
        return f"gave up at order {self.order} after {self.elapsed():.1f} s (timeout " \
               f"{self.seconds:g} s)"

    def check(self, order: int | None = None) -> None:
        if order is not None:
            self.order = order
        if self.seconds is not None and self.elapsed() > self.seconds:
            raise BudgetExceeded(self.message(), param="timeout")


class _Alarm(Exception):
    pass


@contextmanager
def cpu_time_limit(seconds: float):
    """Raise :class:`BudgetExceeded` in the block after ``seconds`` of process CPU time.

    CPU time, not wall time, so that the outcome does not depend on the load of a shared
    machine. In the main thread a virtual interval timer (``SIGVTALRM``) interrupts even one
    long SymPy call (pure Python); elsewhere the block runs without the limit (callers also
    check a wall-clock :class:`Budget` cooperatively).
    """
    if threading.current_thread() is not threading.main_thread() or \
            not hasattr(signal, "setitimer"):
        yield
        return

    def handler(signum, frame):
        raise _Alarm()

    old = signal.signal(signal.SIGVTALRM, handler)
    signal.setitimer(signal.ITIMER_VIRTUAL, seconds)
    try:
        yield
    except _Alarm:
        raise BudgetExceeded(f"CPU time limit of {seconds:g} s reached") from None
    finally:
        signal.setitimer(signal.ITIMER_VIRTUAL, 0)
        signal.signal(signal.SIGVTALRM, old)


# -- the augmented system -------------------------------------------------------------------

@dataclass(frozen=True)
class Augmented:
    """The system whose observability is analysed (see module docstring).

    ``model`` has states ``x, identified parameters, unknown-input chains`` and keeps the
    other parameters symbolic; ``reported`` are the variables that get a verdict (states,
    identified parameters, unknown inputs w themselves).
    """

    model: Model
    original: Model
    identified: tuple
    unknown: tuple
    chains: tuple
    reported: tuple

    @property
    def variables(self) -> tuple:
        return self.model.states

    @property
    def chain_columns(self) -> list[int]:
        """Columns of the unknown-input derivatives w_d1, w_d2, ... (not w itself)."""
        idx = {s: i for i, s in enumerate(self.model.states)}
        return [idx[s] for ch in self.chains for s in ch[1:]]

    def numeric_f_h(self):
        sub = self.model.parameter_substitution()
        return [e.xreplace(sub) for e in self.model.f], [e.xreplace(sub) for e in self.model.h]


def resolve_identify(model: Model, identify) -> tuple:
    """Parameters to treat as unknowns: ``"all"``, ``"p1,p2"`` or a sequence of names."""
    if identify is None or identify == () or identify == "":
        return ()
    names = list(model.parameter_names) if identify == "all" else (
        [n.strip() for n in identify.split(",")] if isinstance(identify, str) else list(identify))
    if not names:
        return ()
    unknown = [n for n in names if n not in model.parameter_names]
    if unknown:
        known = ", ".join(model.parameter_names) or "none"
        raise InputError(f"identify: unknown parameter(s) {', '.join(unknown)}; "
                         f"parameters: {known}", param="identify")
    if len(set(names)) != len(names):
        raise InputError("identify: a parameter is named twice", param="identify")
    by = {p.name: p for p in model.parameters}
    return tuple(by[n] for n in names)


def augment(model: Model, identify=(), order: int = 1) -> Augmented:
    """The augmented system of the module docstring for Lie order ``order``."""
    ident = resolve_identify(model, identify)
    unknown = tuple(model.symbol(n) for n in getattr(model, "unknown_inputs", ()))
    if not ident and not unknown:
        return Augmented(model, model, (), (), (), tuple(model.states))
    chains = []
    for w in unknown:
        chains.append((w, *(sp.Symbol(f"{w.name}_d{j}", real=True)
                            for j in range(1, max(order, 1)))))
    states = [*model.states, *ident, *(s for ch in chains for s in ch)]
    f = [*model.f, *([0] * len(ident))]
    for ch in chains:
        f += [*ch[1:], 0]
    inputs = tuple(u for u in model.inputs if u not in unknown)
    params = {p: v for p, v in model.parameters.items() if p not in ident}
    aug = Model(name=model.name, states=tuple(states), inputs=inputs, parameters=params,
                f=sp.Matrix(f), h=model.h, output_names=model.output_names,
                units=model.units, latex=model.latex, position=model.position,
                range_output=model.range_output, default_order=model.default_order,
                description=model.description)
    reported = (*model.states, *ident, *unknown)
    return Augmented(aug, model, ident, unknown, tuple(chains), reported)


# -- checks ------------------------------------------------------------------------------------

def _shown(text, limit: int = 60) -> str:
    """``repr(text)`` on one line, cut to about ``limit`` characters (echoed input)."""
    r = repr(" ".join(text.split()) if isinstance(text, str) else text)
    return r if len(r) <= limit else r[:limit - 4] + "...'"


def parse_checks(model: Model, texts: Sequence[str]) -> list:
    """``checks`` texts through the model file's whitelisted AST parser (never eval).

    Names allowed: states, parameters and unknown inputs; inputs are refused (a check is a
    function of the unknowns).
    """
    from ..models.modelfile import parse_expression

    unknown_inputs = set(getattr(model, "unknown_inputs", ()))
    names = {s.name: s for s in (*model.states, *model.parameters)}
    names.update({u.name: u for u in model.inputs if u.name in unknown_inputs})
    inputs = {u.name for u in model.inputs if u.name not in unknown_inputs}
    out = []
    for text in texts:
        if not isinstance(text, str):
            raise InputError(f"checks: expected an expression string, not {_shown(text)}",
                             param="checks")
        try:
            e = parse_expression(text, {**names, **{n: sp.Symbol(n, real=True)
                                                    for n in inputs}}, f"checks {_shown(text)}")
        except InputError as err:
            raise InputError(str(err).replace("undeclared name", "unknown name"),
                             param="checks") from None
        used = sorted(s.name for s in e.free_symbols if s.name in inputs)
        if used:
            raise InputError(f"checks {_shown(text)}: a check is a function of states and "
                             f"parameters, not of the input(s) {', '.join(used)}",
                             param="checks")
        out.append((text, e))
    return out


# -- evaluation of O at points -------------------------------------------------------------------

class SymbolicSource:
    """O from expanded Lie derivatives (:mod:`.lie`), order by order."""

    method = "symbolic"

    def __init__(self, aug: Augmented, input_derivatives: bool, budget: Budget,
                 size_limit: int | None = None):
        from .lie import lie_series

        self.aug = aug
        self.sub = aug.model.parameter_substitution()
        self.lie_results: list = []
        self.gen = lie_series(aug.model, input_derivatives, size_limit=size_limit,
                              results=self.lie_results)
        self.grads: list = []
        self.budget = budget
        self.memo: dict = {}
        self.lie: list = []
        self._check_grads: dict = {}

    def gradients(self, order: int):
        while len(self.grads) <= order:
            self.budget.check(len(self.grads))
            self.grads.append(next(self.gen).xreplace(self.sub))
        return self.grads[:order + 1]

    def check_gradients(self, checks) -> list[list]:
        """``grad g`` (SymPy) of each check ``g``, differentiated once, not at every point."""
        key = tuple(checks)
        if key not in self._check_grads:
            self._check_grads[key] = [[sp.diff(g, z) for z in self.aug.variables]
                                      for g in checks]
        return self._check_grads[key]

    def pivots(self, order: int) -> list[dict]:
        """Per order k, ``{row: pivot column}`` of constant unit rows and the columns
        ``{column: order}`` they pivot (cascading as in :func:`observability.reduce_matrix`).

        A row of order k needs no entry in a column pivoted at an order <= k: the unit row
        is in every prefix O_0..O_m (m >= k) that contains the row, so zeroing the entry
        leaves the row space of each prefix unchanged, and the (often large) entry is never
        evaluated.
        """
        grads = self.gradients(order)
        cols: dict = {}
        rows: dict = {}
        changed = True
        while changed:
            changed = False
            for k, G in enumerate(grads):
                for i in range(G.rows):
                    if (k, i) in rows:
                        continue
                    nz = [j for j in range(G.cols) if G[i, j] != 0
                          and not (j in cols and cols[j] <= k)]
                    if len(nz) == 1 and G[i, nz[0]].is_number and G[i, nz[0]] != 0 \
                            and nz[0] not in cols:
                        rows[(k, i)] = nz[0]
                        cols[nz[0]] = k
                        changed = True
        return rows, cols

    def blocks(self, point: PointSpec, field, order: int, checks=()):
        grads = self.gradients(order)
        key = (point.atom_seed, field.exact)
        if key not in self.memo:
            self.memo[key] = (T.Evaluator(T.Ctx(field, 0, point.atom_seed), point.values), [])
        ev, done = self.memo[key]
        ev.values.update(point.values)
        if len(done) < len(grads):
            prow, pcol = self.pivots(order)
            zero, one = field.const(0), field.const(1)
            for k in range(len(done), len(grads)):
                G = grads[k]
                block = []
                for i in range(G.rows):
                    if (k, i) in prow:
                        block.append([one if j == prow[(k, i)] else zero
                                      for j in range(G.cols)])
                    else:
                        block.append([zero if (j in pcol and pcol[j] <= k) else ev(G[i, j])
                                      for j in range(G.cols)])
                done.append(block)
        cg = [[ev(e) for e in row] for row in self.check_gradients(checks)]
        return done[:order + 1], cg


class NumericSource:
    """O from truncated Taylor series (:mod:`.taylor`), no expansion."""

    method = "numeric"

    def __init__(self, aug: Augmented, input_derivatives: bool, budget: Budget):
        from . import fastseries

        self.aug = aug
        self.f, self.h = aug.numeric_f_h()
        self.input_derivatives = input_derivatives
        self.budget = budget
        # rational models in the exact field: the vectorised, resumable evaluation
        self.fast = fastseries.admissible([*self.f, *self.h])
        self.memo: dict = {}

    def _fast_blocks(self, point: PointSpec, order: int, checks):
        from . import fastseries

        aug = self.aug
        states, inputs = list(aug.variables), list(aug.model.inputs)
        vals = point.values
        key = (point.atom_seed, tuple(int(vals[s]) for s in states),
               tuple(int(vals[u]) for u in inputs))
        ser = self.memo.get(key)
        coefs = None
        if self.input_derivatives and inputs:
            coefs = []
            for u in inputs:
                c = [int(vals[u]) % T.P]
                for j in range(1, order + 1):
                    uj = vals.get(sp.Symbol(f"{u.name}_d{j}", real=True), 0)
                    c.append(int(uj) * pow(math.factorial(j), -1, T.P) % T.P)
                coefs.append(c)
            if ser is not None and any(
                    old[:len(new)] != new[:len(old)] for old, new in zip(ser.u_coef, coefs)):
                ser = None
        if ser is None:
            ser = fastseries.Series(states, self.f, self.h, inputs,
                                    {s: vals[s] for s in states},
                                    {u: vals[u] for u in inputs}, coefs,
                                    capacity=order + 1)
            ser.cap_limit = max(order, len(states)) + 2
            if len(self.memo) >= 2 * POINTS:   # histories of the points in use only
                self.memo.pop(next(iter(self.memo)))
            self.memo[key] = ser
        elif coefs is not None:
            ser.u_coef = coefs
        ser.extend(order, tick=self.budget.check)
        grads = []
        if checks:
            zero = sp.Integer(0)
            pt = T.observability_blocks(states, [zero] * len(states), [zero], inputs, T.ModP(),
                                        np.random.default_rng(0), 0, atom_seed=point.atom_seed,
                                        point=vals, checks=list(checks), point_in_field=True)
            grads = pt.checks
        return ser.blocks(order), grads

    def blocks(self, point: PointSpec, field, order: int, checks=()):
        aug = self.aug
        if self.fast and field.exact and order < 2000:
            return self._fast_blocks(point, order, checks)

        def tick(j):
            self.budget.check(j)

        sp_ = T.observability_blocks(
            aug.variables, self.f, self.h, aug.model.inputs, field,
            np.random.default_rng(0), order, atom_seed=point.atom_seed,
            input_orders=self.input_derivatives, point=point.values, checks=list(checks),
            budget=tick, point_in_field=True)
        return sp_.blocks, sp_.checks


# -- the analysis ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Structure:
    """Verdicts of the module docstring at one order."""

    method: str
    field: str
    exact: bool
    order: int
    auto: bool
    ranks: tuple            # rank of O_k for k = 0..(evaluated order)
    rank: int
    n: int
    observable: dict        # reported variable name -> bool
    checks: dict            # expression text -> bool
    directions: tuple
    kernel_dim: int
    directions_complete: bool
    points: int
    stopping: str
    margin: float | None = None
    notes: tuple = field(default_factory=tuple)


def _rows(blocks, k):
    return [r for b in blocks[:k + 1] for r in b]


def _field_for(aug: Augmented, checks, rng, source):
    """The exact field when every expression evaluated allows it. The symbolic method
    evaluates only gradients (of h, of the checks, and expressions built from them and f),
    so e.g. ``atan2`` in an output still allows the exact field there; those gradients are
    the source's own (order 0 of O, the checks' gradients), the very ones it evaluates."""
    f, h = aug.numeric_f_h()
    g = [e for _, e in checks]
    if source.method == "symbolic":
        g = [e for row in source.check_gradients(g) for e in row]
        h = list(source.gradients(0)[0])
    exprs = [*f, *h, *g]
    return T.ModP() if T.exact_admissible(exprs, aug.variables, rng) else T.Real()


def _evaluate_points(source, aug, field, order, checks, seed, n_points):
    """Blocks of O (and check gradients) at ``n_points`` points; redraws unusable ones."""
    rng = np.random.default_rng(seed)
    out, tries, scales = [], 0, [1, *WIDER_SCALES]
    while len(out) < n_points:
        tries += 1
        if tries > 10 * n_points + 10:  # none usable so far: a wider box (sqrt(psi - 5))
            if out or len(scales) == 1 or field.exact:
                what = "the model or a --check" if checks else "the model"
                raise InputError(f"{what} is undefined (or not real, or too large to "
                                 "evaluate) at every random point tried")
            scales.pop(0)
            tries = 1
        pt = draw_point(field, aug.variables, aug.model.inputs, order, rng)
        if scales[0] != 1:
            pt = PointSpec({s: v * scales[0] for s, v in pt.values.items()}, pt.atom_seed)
        try:
            out.append(source.blocks(pt, field, order, [e for _, e in checks]))
        except T.Resample:
            continue
        n = len(aug.variables)
        if len(out) == 1 and not aug.unknown and not checks and field.exact and \
                _profile(out[0][0], n, True)[-1] == n:
            break   # full rank at the first point: no other point can raise it
    return out


def _reported_columns(aug: Augmented) -> list[int]:
    idx = {s: i for i, s in enumerate(aug.variables)}
    return [idx[s] for s in aug.reported]


_PROFILES: dict = {}   # id(blocks) -> (blocks, rank profile): one elimination per point


def _profile(b, n, exact, cols=None):
    """Ranks of the prefixes of blocks ``b`` (restricted to ``cols``), computed once."""
    key = (id(b), None if cols is None else tuple(cols))
    hit = _PROFILES.get(key)
    if hit is None or hit[0] is not b:
        bb = b if cols is None else [[[row[j] for j in cols] for row in blk] for blk in b]
        hit = (b, rs.rank_profile(bb, n if cols is None else len(cols), exact))
        if len(_PROFILES) > 16:
            _PROFILES.clear()
        _PROFILES[key] = hit
    return hit[1]


def rank_sequence(evals, n: int, exact: bool, upto: int) -> list[int]:
    profs = [_profile(b, n, exact) for b, _ in evals]
    return [max(p[k] for p in profs) for k in range(upto + 1)]


def _known_part(evals, aug, n, exact, k):
    """rank O_k - rank of its unknown-input-derivative columns (see module docstring)."""
    wc = aug.chain_columns
    best = 0
    for b, _ in evals:
        r = _profile(b, n, exact)[k]
        rw = _profile(b, n, exact, wc)[k] if wc else 0
        best = max(best, r - rw)
    return best


def _measure(evals, aug, n, exact, k) -> int:
    """The dimension the order choice watches: rank O_k, or its known part."""
    if aug.unknown:
        return _known_part(evals, aug, n, exact, k)
    return max(_profile(b, n, exact)[k] for b, _ in evals)


def stationary_statement(k: int, varying: bool, unknown: bool) -> str:
    """Why ``auto`` stops at order ``k`` (module docstring): a certified order in every case."""
    if unknown:
        return (f"the dimension of observable functions of the states, parameters and unknown "
                f"inputs did not grow from order {k} to {k + 1}: certified stationary from "
                "there on (its increments are nonincreasing: Di Benedetto, Grizzle & Moog "
                "1989)")
    if varying:
        return (f"the rank did not grow from order {k} to {k + 1}: certified stationary from "
                "there on (exact criterion, also with time-varying inputs)")
    return (f"the rank did not grow from order {k} to {k + 1}: stationary from there on "
            "(exact criterion for constant inputs)")


def choose_order(evals_at, aug: Augmented, n: int, exact: bool, limit: int, varying: bool,
                 budget: Budget, step: str = "double"):
    """``(order, values, stopping statement)`` for ``order="auto"`` (module docstring).

    ``evals_at(K)`` evaluates O up to order K at the points; ``step`` is ``"one"`` (the
    symbolic method, whose cost grows steeply with the order: K rises from 0 one order at
    a time, and the evaluations of a higher K extend those of a lower one, so only the new
    order is measured) or ``"double"`` (K = patience + 1, then 2K + 2). The decision is
    the same either way: the first order k at which the rank is full, or after which it
    stays for ``patience`` orders.
    """
    patience = PATIENCE
    full = len(aug.reported) if aug.unknown else n
    K = 0 if step == "one" else min(limit, patience + 1)
    values: list[int] = []

    def decide(values):
        for k in range(K + 1):
            if values[k] >= full:
                return k, values, f"rank full at order {k}"
            if k + patience <= K and all(values[k + j] == values[k]
                                         for j in range(1, patience + 1)):
                return k, values, stationary_statement(k, bool(varying), bool(aug.unknown))
        return None

    # explored at the first point alone (its rank is the generic one but with negligible
    # probability); a decision is confirmed at all the points
    one_point = step != "one" and "points" in getattr(evals_at, "__code__", None).co_varnames
    while True:
        budget.check(K)
        if one_point:
            ev1 = evals_at(K, points=1)
            got = decide([_measure(ev1, aug, n, exact, k) for k in range(K + 1)])
            if got is None and K < limit:
                K = min(limit, min(2 * K + 2, max(full, K + 1)))
                continue
        evals = evals_at(K)
        if step != "one":
            values = []
        values += [_measure(evals, aug, n, exact, k) for k in range(len(values), K + 1)]
        got = decide(values)
        if got is not None:
            return got
        if K >= limit:
            raise InputError(f"order='auto': the rank is still growing at order {limit}, the "
                             f"limit (ranks {'/'.join(map(str, values))}); give a larger "
                             "max_order or a fixed order", param=("order", "max_order", "order"))
        # the measure grows by at least one per order until it stops: it has stopped by
        # order `full`, so doubling never needs to go past it
        K = min(limit, K + 1 if step == "one" else min(2 * K + 2, max(full, K + 1)))


def analyse(source, aug: Augmented, order, checks, *, seed: int = 0, limit: int,
            varying: bool, budget: Budget, n_points: int = POINTS) -> Structure:
    """Verdicts, checks and unobservable directions (module docstring) at ``order``
    (an int, or ``"auto"``); real arithmetic runs at :data:`taylor.DPS` digits."""
    import mpmath

    with mpmath.workdps(T.DPS):
        return _analyse(source, aug, order, checks, seed=seed, limit=limit,
                        varying=varying, budget=budget, n_points=n_points)


def _analyse(source, aug, order, checks, *, seed, limit, varying, budget, n_points):
    sub = aug.model.parameter_substitution()   # parameters not identified are known
    checks = [(text, e.xreplace(sub)) for text, e in checks]
    rng = np.random.default_rng(seed + 7919)
    fld = _field_for(aug, checks, rng, source)
    n = len(aug.variables)
    cache = {}

    def evals_at(K, points=None):
        points = n_points if points is None else points
        if (K, points) not in cache:
            cache[(K, points)] = _evaluate_points(source, aug, fld, K, checks, seed, points)
        return cache[(K, points)]

    auto = order == "auto"
    if auto:
        step = "one" if source.method == "symbolic" else "double"
        k, values, stopping = choose_order(evals_at, aug, n, fld.exact, limit, varying,
                                           budget, step)
        evals = cache[max(key for key in cache if key[1] == n_points)]
        order = k
    else:
        evals = evals_at(order)
        stopping = f"order {order} given"
    ranks = tuple(rank_sequence(evals, n, fld.exact, order))
    r = ranks[order]
    per_point = [rs.analyse_rows(_rows(b, order), n, fld.exact, cg) for b, cg in evals]
    generic = [a for a in per_point if a[0] == r]
    cols = _reported_columns(aug)
    observable = {aug.variables[j].name: all(a[2][j] for a in generic) for j in cols}
    results = {text: all(a[3][i] for a in generic) for i, (text, _) in enumerate(checks)}
    marg = min((a[4] for a in generic if a[4] is not None), default=None)
    budget.check(order)
    kdim = n - r

    dirs, complete, notes = directions(source, aug, fld, order, r, seed, budget)
    return Structure(method=source.method, field=fld.name, exact=fld.exact, order=order,
                     auto=auto, ranks=ranks, rank=r, n=n, observable=observable,
                     checks=results, directions=tuple(dirs), kernel_dim=kdim,
                     directions_complete=complete, points=n_points, stopping=stopping,
                     margin=marg, notes=tuple(notes))


__all__ = ["Augmented", "Budget", "Direction", "Structure", "analyse", "augment",
           "parse_checks"]
