"""``obsanalysis derive``: the symbolic analysis of Secs. III-A to III-E in one result object.

:func:`derive` runs Lie derivatives (eq. 6), the observability matrix (eq. 7), its generic
rank, rank-loss conditions, an optional point (``at``) and restriction (``when``), the
position block O_p (eqs. 10, 21) with its metrics (eqs. 12-16) and the verification of
their identities. :func:`render` formats a :class:`Derivation` as text, LaTeX, Markdown or
the JSON contract of ``docs/CONTRACTS.md``; :mod:`obsanalysis.commands.derive` is the command.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from ..errors import BudgetExceeded, InputError, ModelError, ObsError
from ..model import Model
from ..textvalues import parse_values
from . import identifiability as ident
from . import metrics as M
from . import observability as ob
from .formats import (  # noqa: F401 - re-exported, part of this API
    FORMATS,
    PRETTY_LIMIT,
    render,
    render_latex,
    render_markdown,
    render_text,
    structure_dict,
    to_dict,
)

IDENTITY_POINTS = 20    # random 50-digit points for the identity checks inside derive


# -- result objects ----------------------------------------------------------------------

@dataclass(frozen=True)
class Restriction:
    """The observability matrix under ``when`` (symbol name -> value), eq. (7) restricted."""

    values: dict
    matrix: sp.Matrix
    rank: ob.RankResult
    loss: ob.RankLoss
    explained: tuple
    det: sp.Expr | None
    equals_det: bool | None


@dataclass(frozen=True)
class PointResult:
    """Rank and singular values of O at ``at`` and the metrics of O_p there."""

    rank: ob.PointRank
    metrics: dict


@dataclass(frozen=True)
class Derivation:
    """Everything ``derive`` computes; expressions are SymPy objects, parameters symbolic
    in ``O``/``position_block``/``metrics`` and substituted (exact rationals) in the ranks
    and conditions."""

    model: Model
    order: int
    input_derivatives: bool
    input_derivative_symbols: tuple
    O: sp.Matrix
    O_numeric: sp.Matrix
    rank: ob.RankResult
    loss: ob.RankLoss
    explained: tuple
    position_block: sp.Matrix | None
    metrics: dict
    identities: M.IdentityReport | None
    at: PointResult | None
    when: Restriction | None
    timing: dict = field(default_factory=dict)
    structure: ident.Structure | None = None
    augmented: ident.Augmented | None = None
    method_note: str | None = None

    @property
    def generic_rank(self) -> int:
        return self.rank.rank

    @property
    def full_rank(self) -> bool:
        return self.rank.full_rank

    def to_dict(self) -> dict:
        """The JSON contract of ``derive --format json`` (docs/CONTRACTS.md)."""
        return to_dict(self)


# -- explanations --------------------------------------------------------------------------

def _divides(f, e, symbols) -> bool:
    if e == 0:
        return True
    fs = ob.factor_set(e, symbols)
    return fs is not None and sp.expand(f) in fs


def explain_condition(f, model: Model, Op: sp.Matrix | None, symbols=()) -> str:
    """``"<f> = 0: <words>"`` for one rank-loss factor ``f``.

    The words say which symbol vanishes and, when the model has a position block O_p
    (eq. 10, parameters substituted), whether ``f`` makes the relative position or the
    relative velocity vanish or is a factor of ``det(O_p)`` (eq. 13), i.e. makes the
    relative velocity parallel to the relative position (eq. 15, sin(theta) = 0).
    """
    words = []
    if f.is_Symbol:
        unknown = set(getattr(model, "unknown_inputs", ()))
        role = ("unknown input" if f.name in unknown else "input" if f in model.inputs
                else "state" if f in model.states
                else "input derivative" if f not in model.parameters else "parameter")
        unit = model.units.get(f.name)
        words.append(f"the {role} {f.name}{f' [{unit}]' if unit else ''} is zero")
    if Op is not None:
        det = sp.expand(M.det_Op(Op))
        if _divides(f, Op[0, 0], symbols) and _divides(f, Op[0, 1], symbols):
            words.append("the relative position X_r vanishes (the robot is at the target)")
        elif _divides(f, Op[1, 0], symbols) and _divides(f, Op[1, 1], symbols):
            words.append("so the relative velocity V_r vanishes")
        elif _divides(f, det, symbols):
            words.append("a factor of det(O_p) (eq. 13): the relative velocity V_r is "
                         "parallel to the relative position X_r, i.e. moving straight toward "
                         "or away from the target (sin(theta) = 0 in eq. 15)")
    if not words:
        words.append("a condition on the state and inputs")
    return f"{f} = 0: " + "; ".join(words)


def _explain_all(loss: ob.RankLoss, rank: ob.RankResult, model, Op, symbols,
                 equals_det=None) -> tuple:
    if rank.reduced_rank == 0:
        return ("the rank does not depend on the point (the remaining block is zero or "
                "absent)",)
    out = [] if rank.full_rank else [
        f"generically rank {rank.rank} < {rank.n}: not locally weakly observable at any "
        "generic point with this order (try a larger --order)"]
    out += [explain_condition(c, model, Op, symbols) for c in loss.conditions]
    if not loss.conditions:
        out.append("no factor is shared by all maximal minors: the rank can drop only on "
                   "lower-dimensional sets, if at all")
    elif not loss.complete:
        out.append("the rank may also drop on lower-dimensional sets where all remaining "
                   "cofactors vanish (explore them with --when)")
    if not loss.exhaustive:
        out.append(f"only {loss.minors_examined} of {loss.minors_total} maximal minors were "
                   "examined: the conditions are candidates")
    if equals_det:
        out.append("rank is lost exactly when det(O_p) = 0 (eq. 13): the relative velocity "
                   "is parallel to the relative position")
    return tuple(out)


# -- derive ------------------------------------------------------------------------------

def _position_block(model: Model, lie):
    if model.position is None or model.range_output is None:
        return None
    if lie.order < 1:  # O_p needs L^0 and L^1 (eq. 10) whatever order was asked for
        return M.position_block(model)
    return M.position_block_from_lie(model, lie)


def _substituted(model: Model, M_sym, overrides: dict):
    """``M_sym`` with parameters at their values, ``overrides`` (symbol -> value) first."""
    sub = model.parameter_substitution()
    sub.update({s: sp.Rational(repr(float(v))) for s, v in overrides.items()})
    return ob.rationalise(sp.Matrix(M_sym).xreplace(sub))


def _restriction(model, O, values, Op, symbols, rng) -> Restriction:
    """O (and O_p) restricted to ``values``; parameters among them replace their defaults."""
    sym_values = ob.resolve_names(values, symbols, "when")
    R_all = _substituted(model, O, sym_values)
    Rm = ob.restrict(R_all, sym_values)
    rank = ob.generic_rank(Rm, symbols, rng=rng)
    loss = ob.rank_loss_conditions(rank, symbols, rng=rng)
    det = equals = None
    Op_r = None
    if Op is not None:
        Op_r = ob.restrict(_substituted(model, Op, sym_values), sym_values)
        det = sp.expand(M.det_Op(Op_r))
        det_f = ob.factor_set(det, symbols) or frozenset()
        conds = frozenset(sp.expand(c) for c in loss.conditions)
        equals = bool(loss.complete and rank.full_rank and det_f and conds == det_f)
    explained = _explain_all(loss, rank, model, Op_r, symbols, equals)
    return Restriction({s.name: v for s, v in sym_values.items()}, Rm, rank, loss,
                       explained, det, equals)


def _at_point(model, O, O_num, values, Op, ud_syms) -> PointResult:
    params = {p.name: p for p in model.parameters}
    known = [*model.states, *model.inputs, *ud_syms, *model.parameters]
    sym_values = ob.resolve_names(values, known, "at")
    required = [*model.states, *model.inputs,
                *(s for s in ud_syms if s in O_num.free_symbols)]
    missing = [s.name for s in required if s not in sym_values]
    if missing:
        raise InputError(f"at: missing value(s) for {', '.join(missing)}", param="at")
    overrides = {s: v for s, v in sym_values.items() if s.name in params}
    O_at = _substituted(model, O, overrides) if overrides else O_num
    sub = model.parameter_substitution()
    sub.update({s: sp.Rational(repr(v)) for s, v in overrides.items()})
    point = {s: v for s, v in sym_values.items() if s.name not in params}
    point = {s: v for s, v in point.items() if s in O_at.free_symbols or s in required}
    pr = ob.rank_at(O_at, point)
    mets = {}
    if Op is not None:
        vals = {s: sp.Rational(repr(v)) for s, v in point.items()}
        Opv = sp.Matrix(Op).xreplace(sub).xreplace(vals)
        mets = {"det": float(M.det_Op(Opv)), "inv_cond": float(sp.N(M.inv_cond(Opv), 30)),
                "O_p": [[float(e) for e in Opv.row(i)] for i in range(2)]}
        mets["O1"], mets["O2"] = -mets["inv_cond"], -mets["det"] ** 2
    return PointResult(pr, mets)


METHODS = ("auto", "symbolic", "numeric")
MAX_ABS_VALUE = 1e12    # |value| accepted in --at / --when (beyond it: overflow, not physics)


def _checked_values(values, what: str):
    if values is None:
        return None
    big = [f"{k}={v:g}" for k, v in values.items() if abs(v) > MAX_ABS_VALUE]
    if big:
        raise InputError(f"{what}: {', '.join(big)} out of range (|value| at most "
                         f"{MAX_ABS_VALUE:g})", param=what)
    return values


def resolve_order(model: Model, order, method: str, max_order: int | None):
    """``(order or "auto", limit)``: the model's default is ``auto`` for a file that sets no
    order; fixed orders above the symbolic limit need the numeric method."""
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, not {method!r}",
                         param="method")
    if order is None:
        order = "auto" if getattr(model, "order_auto", False) else model.default_order
    limit_m = ident.SYMBOLIC_MAX_ORDER if method == "symbolic" else ident.NUMERIC_MAX_ORDER
    if max_order is not None:
        if isinstance(max_order, bool) or not isinstance(max_order, int) or \
                not 0 <= max_order <= limit_m:
            raise InputError(f"max_order must be an integer between 0 and {limit_m} for "
                             f"the {method} method, not {max_order!r}", param="max_order")
    if order == "auto":
        return "auto", max_order if max_order is not None else limit_m
    if isinstance(order, bool) or not isinstance(order, int):
        raise InputError(f"order must be an integer or 'auto', not {order!r}", param="order")
    if not 0 <= order <= limit_m:
        symbolic = method == "symbolic"
        raise InputError(f"order must be between 0 and {limit_m}"
                         + (" (symbolic method; method='numeric' goes to "
                            f"{ident.NUMERIC_MAX_ORDER})" if symbolic else "")
                         + f", not {order}", param=("order", "method") if symbolic else "order")
    if max_order is not None:  # it would be ignored: say so rather than run another order
        raise InputError(f"max_order bounds order='auto' only, not a fixed order ({order})",
                         param=("max_order", "order"))
    return order, order


def _lie_result(source, aug, order: int, input_derivatives: bool):
    """A :class:`LieResult` from the orders the symbolic source has computed."""
    from .lie import LieResult, input_derivative_symbols

    source.gradients(order)
    res = source.lie_results[:order + 1]
    ud = input_derivative_symbols(aug.model, order) if input_derivatives else []
    return LieResult(order=order, derivatives=tuple(v for v, _ in res),
                     gradients=tuple(g for _, g in res),
                     input_derivatives=tuple(tuple(ds) for ds in ud))


def _analysis(model, aug, order, checks, method, limit, input_derivatives, budget, seed):
    """Run :func:`identifiability.analyse` with the method asked for; ``auto`` starts
    symbolic and goes numeric when the expansion passes :data:`AUTO_SIZE_LIMIT` or the
    order passes the symbolic limit."""
    from .lie import ExpansionTooLarge

    varying = bool(input_derivatives)
    note = None
    sym_ok = order == "auto" or order <= ident.SYMBOLIC_MAX_ORDER
    if method == "symbolic" or (method == "auto" and sym_ok):
        size = ident.AUTO_SIZE_LIMIT if method == "auto" else None
        source = ident.SymbolicSource(aug, input_derivatives, budget, size_limit=size)
        lim = min(limit, ident.SYMBOLIC_MAX_ORDER) if method == "auto" else limit
        try:
            st = ident.analyse(source, aug, order, checks, seed=seed, limit=lim,
                               varying=varying, budget=budget)
            return st, source, None
        except ExpansionTooLarge as e:
            if method == "symbolic":
                raise
            note = (f"method auto: the symbolic expansion passed {e.limit} characters at "
                    f"order {e.order}, so the numeric method was used")
        except InputError as e:
            if method == "symbolic" or "still growing" not in str(e) or \
                    limit <= ident.SYMBOLIC_MAX_ORDER:
                raise
            note = (f"method auto: the rank was still growing at order "
                    f"{ident.SYMBOLIC_MAX_ORDER} (the symbolic limit), so the numeric "
                    "method was used")
    elif method == "auto":
        note = f"method auto: order {order} is above the symbolic limit, numeric method used"
    source = ident.NumericSource(aug, input_derivatives, budget)
    st = ident.analyse(source, aug, order, checks, seed=seed, limit=limit, varying=varying,
                       budget=budget)
    return st, source, note


def derive(model: Model, order: int | str | None = None, at=None, when=None,
           input_derivatives: bool = False, *, seed: int = 0,
           identity_points: int = IDENTITY_POINTS, identify=None, checks=(),
           method: str = "auto", max_order: int | None = None,
           timeout: float | None = None, budget: ident.Budget | None = None) -> Derivation:
    """The observability analysis of Secs. III-A to III-E for ``model``, with per-variable
    verdicts, identifiability, checks and unobservable directions
    (:mod:`obsanalysis.symbolic.identifiability`).

    Parameters
    ----------
    model : Model
    order : int or "auto", optional
        Largest Lie order l of eq. (7) (default ``model.default_order``; ``"auto"`` for a
        model file that sets no order).
    at : str or Mapping[str, float], optional
        A point (``"x_r=1,y_r=0,psi=0,u1=0.2,u2=0"``): every state and input (and input
        derivative that appears), optionally parameter overrides.
    when : str or Mapping[str, float], optional
        A restriction (``"u2=0"``): values of some states, inputs or parameters.
    input_derivatives : bool
        Treat inputs as time-varying (their derivatives become symbols).
    seed : int
        Seed of the random points (generic rank, zero tests, identity checks).
    identity_points : int
        Number of 50-digit random points for the identity checks.
    identify : "all", str or sequence of str, optional
        Parameters treated as constant unknowns (structural identifiability).
    checks : sequence of str
        Functions of the states and parameters to test (``--check``), whitelisted syntax.
    method : "auto", "symbolic" or "numeric"
        How O is evaluated (:mod:`obsanalysis.symbolic.identifiability`).
    max_order : int, optional
        Largest order ``order="auto"`` may reach (default the method's limit).
    timeout : float, optional
        Time budget in seconds; :class:`~obsanalysis.errors.BudgetExceeded` when spent.

    Returns
    -------
    Derivation
    """
    t0 = time.perf_counter()
    timing = {}
    if not isinstance(model, Model):
        raise InputError(f"derive needs a Model, not {type(model).__name__}")
    from .names import check as check_names

    check_names(model)   # a name a generated symbol could take never merges with it
    budget = budget if budget is not None else ident.Budget(timeout)
    order, limit = resolve_order(model, order, method, max_order)
    at_values = _checked_values(parse_values(at, "at"), "at")
    when_values = _checked_values(parse_values(when, "when"), "when")
    if when_values is not None and method == "numeric":
        raise InputError("when needs the symbolic method (rank-loss conditions), not "
                         "method='numeric'", param=("when", "method"))
    if isinstance(checks, str):
        checks = [checks]
    parsed_checks = ident.parse_checks(model, list(checks or ()))
    if order == "auto" and getattr(model, "unknown_inputs", ()):
        limit = min(limit, ident.UNKNOWN_INPUT_ORDER if max_order is None else max_order)
    aug = ident.augment(model, identify, order if order != "auto" else limit)
    rng = np.random.default_rng(seed)

    st, source, note = _analysis(model, aug, order, parsed_checks, method, limit,
                                  input_derivatives, budget, seed)
    order = st.order
    timing["structure_s"] = time.perf_counter() - t0
    am = aug.model
    if source.method == "numeric":
        if when_values is not None:
            raise InputError("when needs the symbolic method (rank-loss conditions); "
                             "this derivation used the numeric one", param="when")
        point = _numeric_at(aug, at_values, input_derivatives, order) \
            if at_values is not None else None
        Op = M.position_block(am) if am.position is not None and \
            am.range_output is not None else None
        metrics = M.metric_set(Op) if Op is not None else {}
        rank = _numeric_rank_result(st)
        loss = ob.RankLoss((), 0, 0, 0, False, False)
        explained = (f"generic rank {st.rank} of {st.n}" + ("" if st.rank == st.n else
                     ": not locally weakly observable at any generic point"),
                     "rank-loss conditions need the symbolic matrix: not computed by the "
                     "numeric method")
        timing["total_s"] = time.perf_counter() - t0
        return Derivation(model=am, order=order, input_derivatives=bool(input_derivatives),
                          input_derivative_symbols=(), O=None, O_numeric=None, rank=rank,
                          loss=loss, explained=explained, position_block=Op, metrics=metrics,
                          identities=None, at=point, when=None, timing=timing,
                          structure=st, augmented=aug, method_note=note)

    lie, ud_syms, O, O_num, symbols, all_syms = _symbolic_matrices(source, aug, order,
                                                                   input_derivatives)
    timing["lie_s"] = time.perf_counter() - t0 - timing["structure_s"]
    budget.check(order)
    rank = ob.generic_rank(O_num, symbols, rng=rng)
    if rank.rank != st.rank:
        raise ObsError(f"internal inconsistency: generic rank {rank.rank} by reduction, "
                       f"{st.rank} by the per-variable analysis")
    timing["rank_s"] = time.perf_counter() - t0 - timing["lie_s"] - timing["structure_s"]
    budget.check(order)
    Op = _position_block(am, lie)
    Op_num = ob.substitute_parameters(am, Op) if Op is not None else None
    loss, gave_up = _conditions(rank, symbols, rng, budget)
    decided = None
    if st.auto and gave_up is None and loss.conditions:
        # the conditions of the order that decides, not of the first full-rank truncation
        decided = _deciding_order(source, aug, order, rank, loss, input_derivatives, rng,
                                  budget)
        if decided.order != order:
            order = decided.order
            lie, ud_syms, O, O_num, symbols, all_syms = _symbolic_matrices(
                source, aug, order, input_derivatives)
            Op = _position_block(am, lie)
            Op_num = ob.substitute_parameters(am, Op) if Op is not None else None
        rank, loss = decided.rank, decided.loss
    # the model as written names the roles (an identified parameter is a state of the
    # augmented one)
    explained = _explain_all(loss, rank, model, Op_num, symbols)
    if decided is not None:
        explained += decided.notes
    if gave_up:
        explained = explained[:0 if rank.full_rank else 1] + (
            f"rank-loss conditions not computed: {gave_up}",)
    if st.auto and "stationary" in st.stopping and not rank.full_rank:
        explained = tuple(e.replace("with this order (try a larger --order)",
                                    "at any order (the rank is stationary from order "
                                    f"{st.order} on)") for e in explained)
    t1 = time.perf_counter()
    timing["conditions_s"] = t1 - t0 - sum(timing.values())

    metrics, identities = {}, None
    if Op is not None:
        metrics = M.metric_set(Op)
        try:
            identities = M.verify_identities(
                Op, n_points=identity_points, seed=seed, fixed=am.parameter_substitution(),
                forms=(metrics["inv_cond"], metrics["det"]))
        except ModelError:
            identities = None
    t2 = time.perf_counter()
    timing["metrics_s"] = t2 - t1
    budget.check(order)

    restriction = None
    if when_values is not None:
        restriction = _restriction(am, O, when_values, Op, all_syms, rng)
    point = None
    if at_values is not None:
        point = _at_point(am, O, O_num, at_values, Op, ud_syms)
    timing["at_when_s"] = time.perf_counter() - t2
    timing["total_s"] = time.perf_counter() - t0
    return Derivation(model=am, order=order, input_derivatives=bool(input_derivatives),
                      input_derivative_symbols=ud_syms, O=O, O_numeric=O_num, rank=rank,
                      loss=loss, explained=explained, position_block=Op, metrics=metrics,
                      identities=identities, at=point, when=restriction, timing=timing,
                      structure=st, augmented=aug, method_note=note)


def _symbolic_matrices(source, aug, order: int, input_derivatives: bool):
    """``(lie, input-derivative symbols, O, O with parameters substituted, ordered symbols,
    all symbols)`` at ``order`` from the symbolic source."""
    am = aug.model
    lie = _lie_result(source, aug, order, input_derivatives)
    ud_syms = tuple(s for ds in lie.input_derivatives for s in ds)
    O = ob.stack_gradients(lie)
    # the source evaluated O with the parameters substituted already: reuse that matrix
    O_num = ob.rationalise(sp.Matrix.vstack(*source.gradients(order)))
    symbols = ob.ordered_symbols(am, O_num, ud_syms)
    all_syms = [*am.states, *am.inputs, *ud_syms, *am.parameters]
    return lie, ud_syms, O, O_num, symbols, all_syms


EXTRA_CONDITION_ORDERS = 3   # orders past the chosen one at which the conditions are decided


@dataclass(frozen=True)
class Decided:
    """The rank-loss conditions at the order that decides them (:func:`_deciding_order`)."""

    order: int
    rank: ob.RankResult
    loss: ob.RankLoss
    notes: tuple


def _deciding_order(source, aug, k0: int, rank0, loss0, input_derivatives, rng, budget):
    """Raise the order past ``k0`` (where the generic rank is reached and certified) until
    the rank-loss conditions are decided.

    A condition of O_k0 is only a candidate: more rows can restore the rank on its set (a
    pendulum measured by its angle loses rank at ``sin(theta) = 0`` at order 2, not at
    order 3). The conditions of O_K are recomputed for K = k0+1, ... (at most
    :data:`EXTRA_CONDITION_ORDERS` more, within the symbolic limits); the order reported is
    the lowest one with the final set. A condition that is an input held constant (``u = 0``)
    is certified when, with it, the rank of O stops growing below the generic rank: the
    restricted system is autonomous, so its one-step criterion is exact. The others that
    remain are said to be those of the truncated matrix, with the order to look further.
    """
    from .lie import ExpansionTooLarge

    r = rank0.rank
    constant_inputs = set() if input_derivatives else set(aug.model.inputs)
    best = (k0, rank0, loss0)
    limit = min(k0 + EXTRA_CONDITION_ORDERS, ident.SYMBOLIC_MAX_ORDER)
    prev = ob.rationalise(sp.Matrix.vstack(*source.gradients(k0)))
    certified, stopped, reached = set(), None, k0
    cpu0 = time.process_time()   # all the further orders share one CONDITIONS_TIME_S
    for K in range(k0 + 1, limit + 1):
        left = CONDITIONS_TIME_S - (time.process_time() - cpu0)
        if left < 0.1:
            stopped = f"the {CONDITIONS_TIME_S:g} s of CPU time for further orders are spent"
            break
        try:
            budget.check(K)
            _, _, _, O_num, symbols, _ = _symbolic_matrices(source, aug, K, input_derivatives)
        except ExpansionTooLarge:
            stopped = "the symbolic expansion grows too large"
            break
        rank = ob.generic_rank(O_num, symbols, rng=rng)
        loss, why = _conditions(rank, symbols, rng, budget, seconds=left)
        if why is not None:
            stopped = why
            break
        reached = K
        if set(loss.conditions) != set(best[2].conditions):
            best = (K, rank, loss)
        if not best[2].conditions:
            break
        for c in best[2].conditions:
            if c in constant_inputs and c not in certified:
                lo = ob.generic_rank(ob.restrict(prev, {c: 0}), symbols, rng=rng).rank
                hi = ob.generic_rank(ob.restrict(O_num, {c: 0}), symbols, rng=rng).rank
                if lo == hi < r:
                    certified.add(c)
        if all(c in certified for c in best[2].conditions):
            break
        prev = O_num
    order, rank, loss = best
    notes = []
    gone = [c for c in loss0.conditions if c not in set(loss.conditions)]
    if gone:
        notes.append(f"rank-loss conditions decided at order {order} (the generic rank is "
                     f"reached at order {k0}): the rank is regained by order {order} where "
                     + ", ".join(f"{c} = 0" for c in gone) + " (a condition of the truncated "
                     f"matrix of order {k0} only)")
    if certified:
        notes.append(", ".join(f"{c} = 0" for c in sorted(certified, key=str)) +
                     ": certified (with it the rank stops growing below the generic rank: "
                     "the restricted system is autonomous, its one-step criterion exact)")
    open_ = [c for c in loss.conditions if c not in certified]
    if open_:
        why = f" ({stopped})" if stopped else ""
        named = ", ".join(f"{c} = 0" for c in open_)
        if len(named) > 120:
            named = "the conditions above" + (" not certified" if certified else "")
        notes.append(named + f": conditions of the truncated "
                     f"matrix up to order {reached}{why}; the rank may still be regained on "
                     f"them at a larger order (look further with --order {reached + 1} or "
                     "more)")
    return Decided(order, rank, loss, tuple(notes))


CONDITIONS_TIME_S = 5.0   # CPU-time limit of the rank-loss factoring (its cost can explode;
#                           the unicycle, the fish and the example and published models
#                           finish well inside it, the minors being taken in a ring)


CONDITIONS_MAX_RANK = 8   # reduced ranks above this are not factored: one r x r minor of
#                           polynomial entries can take minutes (HighDimNonLin of the SI.jl
#                           suite, reduced rank 16, ran past 3 min); the published and
#                           example models need at most 5


def _conditions(rank, symbols, rng, budget, seconds: float | None = None):
    """Rank-loss conditions within :data:`CONDITIONS_TIME_S` of CPU time (and the wall-clock
    budget); ``(loss, why not computed or None)``."""
    none = ob.RankLoss((), 0, 0, 0, False, False)
    if rank.reduced_rank > CONDITIONS_MAX_RANK:
        return none, (f"the reduced matrix has rank {rank.reduced_rank} (more than "
                      f"{CONDITIONS_MAX_RANK}): its maximal minors are too large to factor")
    try:
        with ident.cpu_time_limit(CONDITIONS_TIME_S if seconds is None else seconds):
            return ob.rank_loss_conditions(rank, symbols, rng=rng, budget=budget), None
    except BudgetExceeded:
        budget.check()   # the global budget spent: that is the error to report
        return none, (f"factoring the maximal minors took more than "
                      f"{CONDITIONS_TIME_S if seconds is None else seconds:.3g} s of CPU time")


def _numeric_rank_result(st) -> ob.RankResult:
    empty = ob.Reduction((), (), (), sp.zeros(0, 0))
    statement = (f"truncated Taylor series of the solution (Sedoglavic), no expansion; "
                 f"{st.field}; maximum over {st.points} random points")
    return ob.RankResult(rank=st.rank, n=st.n, reduced_rank=st.rank, method="numeric-series",
                         points=st.points, tolerance=None if st.exact else ob.RANK_RTOL,
                         margin=st.margin, reduction=empty, statement=statement)


def _numeric_at(aug, values, input_derivatives, order) -> PointResult:
    """Rank and singular values of O at a point by the series method (real field)."""
    from . import rowspace as rsp
    from . import taylor as T

    model = aug.model
    ud = [sp.Symbol(f"{u.name}_d{j}", real=True) for u in model.inputs
          for j in range(1, order + 1)] if input_derivatives else []
    params = {p.name: p for p in model.parameters}
    known = [*model.states, *model.inputs, *ud, *model.parameters]
    sym_values = ob.resolve_names(values, known, "at")
    missing = [s.name for s in (*model.states, *model.inputs, *ud) if s not in sym_values]
    if missing:
        raise InputError(f"at: missing value(s) for {', '.join(missing)}", param="at")
    sub = model.parameter_substitution()
    sub.update({s: sp.Rational(repr(v)) for s, v in sym_values.items() if s.name in params})
    f = [e.xreplace(sub) for e in model.f]
    h = [e.xreplace(sub) for e in model.h]
    import mpmath

    with mpmath.workdps(T.DPS):
        pt = {s: mpmath.mpf(repr(v)) for s, v in sym_values.items() if s.name not in params}
        try:
            sp_ = T.observability_blocks(model.states, f, h, model.inputs, T.Real(),
                                         np.random.default_rng(0), order,
                                         input_orders=bool(input_derivatives), point=pt)
        except T.Resample:
            raise InputError("the observability matrix is undefined (or not real) at the "
                             "given point") from None
        rows = [r for b in sp_.blocks for r in b]
        r = rsp.rank(rows, model.n, False)
        svals = ob.singular_values(rows)
    pr = ob.PointRank(values={s.name: float(v) for s, v in sym_values.items()
                              if s.name not in params}, rank=r, n=model.n,
                      singular_values=tuple(float(v) for v in svals), method="numeric-series",
                      tolerance=rsp.RANK_RTOL, matrix=tuple(tuple(float(v) for v in row)
                                                            for row in rows))
    return PointResult(pr, {})
