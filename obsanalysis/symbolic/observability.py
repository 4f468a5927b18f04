"""The observability matrix (eq. 7), its rank and the conditions under which the rank drops.

This module is the face of three: the matrix itself and user points and restrictions here;
its reduction, generic rank and rank at a point in :mod:`obsanalysis.symbolic.rank`; the
rank-loss conditions in :mod:`obsanalysis.symbolic.rankloss`. Their public names are
importable from here (``from obsanalysis.symbolic import observability as ob``;
``ob.generic_rank``, ``ob.rank_loss_conditions``, ...).

* **The matrix.** ``O = [grad L^0 h; ...; grad L^l h]`` from the Lie derivatives
  (:mod:`obsanalysis.symbolic.lie`), parameters symbolic or substituted by exact rationals.
* **Reduction and generic rank** (:mod:`obsanalysis.symbolic.rank`): columns pivoted by
  constant unit rows are eliminated first, then the rank of what remains is taken in exact
  rational arithmetic at random rational points, or else from singular values at 50 digits
  at random real points; the rank at a generic point, with the probability argument there.
* **Rank-loss conditions** (:mod:`obsanalysis.symbolic.rankloss`): the factors shared by
  all nonzero maximal minors of the reduced matrix; the rank drops where one vanishes.
"""

from __future__ import annotations

import sympy as sp

from ..errors import InputError
from ..model import Model
from ..textvalues import parse_assignments
from .lie import LieResult, lie_derivatives
from .precision import DPS, RANK_RTOL
from .rank import (
    RANK_POINTS,
    PointRank,
    RankResult,
    Reduction,
    evaluate_at_random,
    exact_form,
    fraction_rank,
    generic_rank,
    numeric_function,
    numeric_rank,
    random_real_point,
    rank_at,
    rationalise,
    reduce_matrix,
    singular_values,
)
from .rankloss import MAX_MINORS, RankLoss, factor_set, rank_loss_conditions

# -- the matrix (eq. 7) -----------------------------------------------------------------

def stack_gradients(lie: LieResult) -> sp.Matrix:
    """``O = [grad L^0 h; grad L^1 h; ...; grad L^l h]`` (eq. 7) from a :class:`LieResult`."""
    return sp.Matrix.vstack(*lie.gradients)


def observability_matrix(model: Model, order: int | None = None,
                         input_derivatives: bool = False) -> sp.Matrix:
    """The observability matrix of eq. (7), ``(l+1) o x n``, parameters kept symbolic.

    Parameters
    ----------
    model : Model
    order : int, optional
        The largest Lie order l (default ``model.default_order``).
    input_derivatives : bool
        Inputs time-varying (see :func:`obsanalysis.symbolic.lie.lie_derivatives`).
    """
    order = model.default_order if order is None else order
    return stack_gradients(lie_derivatives(model, order, input_derivatives))


def substitute_parameters(model: Model, M: sp.Matrix) -> sp.Matrix:
    """``M`` with the model's parameters replaced by their exact rational values."""
    return rationalise(sp.Matrix(M).xreplace(model.parameter_substitution()))


def ordered_symbols(model: Model, M: sp.Matrix, extra=()) -> list[sp.Symbol]:
    """The free symbols of ``M``: states, inputs, ``extra``, parameters, then any others."""
    free = sp.Matrix(M).free_symbols
    order = [*model.states, *model.inputs, *extra, *model.parameters]
    known = [s for s in order if s in free]
    rest = sorted(free - set(known), key=lambda s: s.name)
    return known + rest


# -- user points and restrictions ----------------------------------------------------------

def resolve_names(values: dict[str, float], symbols, what: str) -> dict:
    """Map names to the given symbols; unknown names are an InputError naming them (and
    ``what``, the parameter that gave them)."""
    by_name = {s.name: s for s in symbols}
    unknown = [n for n in values if n not in by_name]
    if unknown:
        raise InputError(f"{what}: unknown symbol(s) {', '.join(unknown)}; known: "
                         f"{', '.join(by_name)}", param=what)
    return {by_name[n]: v for n, v in values.items()}


def restrict(O: sp.Matrix, values: dict) -> sp.Matrix:
    """``O`` with ``values`` (symbol -> number) substituted exactly (rationals)."""
    return sp.Matrix(O).xreplace({s: sp.Rational(repr(float(v))) for s, v in values.items()})


__all__ = ["DPS", "RANK_RTOL", "RANK_POINTS", "MAX_MINORS", "stack_gradients",
           "observability_matrix", "substitute_parameters", "ordered_symbols",
           "resolve_names", "restrict", "parse_assignments", "rationalise", "Reduction",
           "reduce_matrix", "RankResult", "generic_rank", "PointRank", "rank_at",
           "singular_values", "numeric_rank", "fraction_rank", "exact_form",
           "numeric_function", "evaluate_at_random", "random_real_point", "RankLoss",
           "rank_loss_conditions", "factor_set"]
