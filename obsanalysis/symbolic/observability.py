"""The observability matrix (eq. 7), its rank and the conditions under which the rank drops.

Ranks are never taken with SymPy's symbolic ``Matrix.rank()`` (unreliable: it must decide
whether symbolic pivots vanish). Instead:

* **Generic rank.** The rank a matrix of analytic functions has on an open dense set,
  i.e. its rank at a generic point. Every r x r minor is an analytic function of the
  symbols; a minor that is not identically zero vanishes only on a set of measure zero
  (a proper analytic subvariety). Evaluating at a point drawn from a continuous
  distribution therefore gives the generic rank with probability one, and the rank at
  any point never exceeds the generic rank, so the maximum over several random points
  is the generic rank unless every point is unlucky.

  - *Exact* (``"exact"``): when the entries are rational functions of the symbols, with
    ``sin(s)``, ``cos(s)``, ``tan(s)`` of a bare symbol ``s`` allowed through the rational
    parametrisation of the circle ``(cos s, sin s) = ((1-t^2)/(1+t^2), 2t/(1+t^2))``, the
    matrix is evaluated in exact rational arithmetic at random rational points and the
    rank is exact. Each coordinate is drawn from at least ``2 * 10**6`` distinct
    rationals; after clearing denominators a nonzero minor is a polynomial of some degree
    D, so by the Schwartz-Zippel lemma it vanishes at such a point with probability at
    most ``D / (2 * 10**6)`` and at all ``k`` independent points with at most that to the
    power k.
  - *Numeric* (``"numeric"``): otherwise (``sqrt``, ``atan2``, ``asin``, ...), the
    singular values are computed with mpmath at :data:`DPS` (50) significant digits at
    several random real points; a singular value counts as zero when it is below
    ``RANK_RTOL * max(rows, cols) * sigma_max`` (``RANK_RTOL = 1e-30``). Entries that are
    identically zero evaluate to ~1e-50 relative, genuine ones at a random point to
    many orders of magnitude above the threshold; the smallest kept singular value is
    reported as the margin.

* **Reduction first** (as the paper does to reach eq. 21). A row of O that is a constant
  multiple of a unit vector e_j (a directly measured state, e.g. ``grad psi``) pivots
  column j: subtracting multiples of it clears column j in every other row and leaves
  the other columns untouched, so ``rank O = #pivots + rank O[other rows, other
  columns]``, identically in the symbols. Pivoting is repeated until no constant unit
  row remains. The fish's 34 x 18 matrix reduces to its two position columns, i.e. O_p.

* **Rank-loss conditions.** On the reduced matrix R of generic rank r, a factor shared
  by all nonzero r x r minors makes all of them vanish, so the rank drops where it is
  zero. The smallest nonzero minor is factored (``factor_list``; ``sin``/``cos`` of a
  symbol are generators tied by ``sin^2 + cos^2 = 1``; other non-rational subexpressions
  become generators too) and a factor is kept when it divides every other nonzero minor
  exactly (polynomial division). The kept factors, sign-normalised, are the rank-loss
  conditions. They describe the rank-loss set completely (``complete``) when the
  factored minor has no other non-constant factor; otherwise the rank may also drop on
  lower-dimensional sets where all the remaining cofactors vanish, which a restriction
  (``--when``) explores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from itertools import combinations, product

import mpmath
import numpy as np
import sympy as sp

from ..errors import InputError, ObsError
from ..model import Model
from ..textvalues import parse_assignments  # noqa: F401 - part of this API
from .lie import LieResult, lie_derivatives

DPS = 50                # mpmath precision (significant digits) for numeric ranks
RANK_RTOL = 1e-30       # relative singular-value threshold at DPS digits
RANK_POINTS = 3         # random points for the generic rank
MAX_MINORS = 5000       # cap on maximal minors examined for rank-loss conditions
_NUM_RANGE = 10**6      # numerators of random rationals in [-_NUM_RANGE, _NUM_RANGE]
_DEN_RANGE = 997        # denominators in [1, _DEN_RANGE]
_ZERO_ABS = 1e-35       # numeric zero test for minors that are not polynomials
_ZERO_REL = 1e-30       # the same for a numerator, relative to its terms' magnitudes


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


def rationalise(M: sp.Matrix) -> sp.Matrix:
    """Replace every Float in ``M`` by the exact rational of its decimal repr."""
    floats = sp.Matrix(M).atoms(sp.Float)
    if not floats:
        return sp.Matrix(M)
    return sp.Matrix(M).xreplace({f: sp.Rational(repr(float(f))) for f in floats})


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


# -- reduction ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Reduction:
    """Result of eliminating columns pivoted by constant unit rows (see module docstring).

    ``pivots`` are ``(row, column)`` pairs of O; ``rows`` and ``cols`` index the reduced
    matrix ``matrix = O[rows, cols]`` (rows that are zero in the kept columns dropped).
    """

    pivots: tuple
    rows: tuple
    cols: tuple
    matrix: sp.Matrix

    @property
    def n_pivots(self) -> int:
        return len(self.pivots)


def _is_constant_nonzero(e) -> bool:
    return e.is_number and e.is_zero is False


def reduce_matrix(O: sp.Matrix) -> Reduction:
    """Eliminate the columns pivoted by constant unit rows, repeatedly (eq. 21 for the fish).

    Parameters
    ----------
    O : sympy.Matrix

    Returns
    -------
    Reduction
        ``rank O = reduction.n_pivots + rank reduction.matrix`` identically.
    """
    O = sp.Matrix(O)
    cols = list(range(O.cols))
    pivots, pivot_rows = [], set()
    changed = True
    while changed:
        changed = False
        for i in range(O.rows):
            if i in pivot_rows:
                continue
            nz = [j for j in cols if O[i, j] != 0]
            if len(nz) == 1 and _is_constant_nonzero(O[i, nz[0]]):
                pivots.append((i, nz[0]))
                pivot_rows.add(i)
                cols.remove(nz[0])
                changed = True
    rows = [i for i in range(O.rows)
            if i not in pivot_rows and any(O[i, j] != 0 for j in cols)]
    sub = sp.Matrix(len(rows), len(cols), lambda a, b: O[rows[a], cols[b]])
    return Reduction(tuple(pivots), tuple(rows), tuple(cols), sub)


# -- exact and numeric evaluation ------------------------------------------------------

@dataclass(frozen=True)
class _TrigForm:
    """``M`` with sin/cos/tan of bare symbols replaced by generator symbols S_s, C_s."""

    matrix: sp.Matrix
    trig: dict          # angle symbol -> (S, C)
    back: dict          # S -> sin(s), C -> cos(s)


def _trig_generators(s: sp.Symbol):
    return sp.Symbol(f"__sin_{s.name}", real=True), sp.Symbol(f"__cos_{s.name}", real=True)


def _trig_form(M: sp.Matrix) -> _TrigForm:
    """Replace ``sin(s)``, ``cos(s)``, ``tan(s)`` of bare symbols by generators."""
    trig, rep = {}, {}
    for a in sp.Matrix(M).atoms(sp.sin, sp.cos, sp.tan):
        s = a.args[0]
        if not s.is_Symbol:
            continue
        S, C = trig.setdefault(s, _trig_generators(s))
        rep[a] = S if isinstance(a, sp.sin) else C if isinstance(a, sp.cos) else S / C
    back = {}
    for s, (S, C) in trig.items():
        back[S], back[C] = sp.sin(s), sp.cos(s)
    return _TrigForm(sp.Matrix(M).xreplace(rep), trig, back)


def exact_form(M: sp.Matrix, tf: _TrigForm | None = None):
    """A :class:`_TrigForm` if ``M`` is rational in its symbols and in sin/cos of symbols
    (``tf``: ``M``'s trig form, when already made)."""
    tf = _trig_form(M) if tf is None else tf
    free = tf.matrix.free_symbols
    if free & set(tf.trig):  # an angle appears outside sin/cos: no rational parametrisation
        return None
    gens = sorted(free, key=lambda s: s.name)
    if tf.matrix.atoms(sp.Float):
        return None
    if not all(e.is_rational_function(*gens) for e in tf.matrix):
        return None
    return tf


def _random_rational(rng: np.random.Generator) -> sp.Rational:
    p = int(rng.integers(-_NUM_RANGE, _NUM_RANGE + 1))
    q = int(rng.integers(1, _DEN_RANGE + 1))
    return sp.Rational(p, q)


def _exact_point(tf: _TrigForm, symbols, rng) -> dict:
    point = {}
    for s in symbols:
        if s in tf.trig:
            t = _random_rational(rng)
            S, C = tf.trig[s]
            point[S], point[C] = 2 * t / (1 + t**2), (1 - t**2) / (1 + t**2)
        else:
            point[s] = _random_rational(rng)
    return point


def _to_fractions(M: sp.Matrix):
    """Entries as Fractions, or None if one is not a finite rational number."""
    out = []
    for i in range(M.rows):
        row = []
        for j in range(M.cols):
            e = M[i, j]
            if not e.is_Rational:
                return None
            row.append(Fraction(int(e.p), int(e.q)))
        out.append(row)
    return out


def fraction_rank(rows) -> int:
    """Exact rank of a matrix of Fractions by Gaussian elimination."""
    A = [list(r) for r in rows]
    rank, ncols = 0, len(A[0]) if A else 0
    for c in range(ncols):
        piv = next((i for i in range(rank, len(A)) if A[i][c] != 0), None)
        if piv is None:
            continue
        A[rank], A[piv] = A[piv], A[rank]
        for i in range(rank + 1, len(A)):
            if A[i][c] != 0:
                k = A[i][c] / A[rank][c]
                A[i] = [a - k * b for a, b in zip(A[i], A[rank])]
        rank += 1
    return rank


def _heaviside(x, h0=None):
    if x == 0:
        raise ValueError("Heaviside at zero")
    return mpmath.mpf(1 if x > 0 else 0)


def _dirac_delta(x, k=0):
    if x == 0:
        raise ValueError("DiracDelta at zero")
    return mpmath.mpf(0)


# derivatives of abs, sign, min and max: locally constant away from zero (a generic point)
_STEP_FUNCTIONS = {"Heaviside": _heaviside, "DiracDelta": _dirac_delta}


def numeric_function(exprs, symbols):
    """An mpmath-evaluating function of ``symbols`` returning the list ``exprs``."""
    return sp.lambdify(list(symbols), list(exprs), modules=[_STEP_FUNCTIONS, "mpmath"])


def _finite_real(v) -> bool:
    if isinstance(v, mpmath.mpc):
        return False
    try:
        return bool(mpmath.isfinite(v))
    except TypeError:
        return False


def _eval_numeric(fun, values):
    """Evaluate ``fun`` at mpf ``values``; None if undefined, complex or not finite."""
    try:
        with np.errstate(all="ignore"):
            out = fun(*values)
    except (ZeroDivisionError, ValueError, OverflowError, TypeError, MemoryError):
        return None  # MemoryError: mpmath's exp of a huge argument (exp(exp(exp(...))))
    out = [mpmath.mpf(v) if isinstance(v, (int, float)) else v for v in out]
    if isinstance(out, list) and all(_finite_real(v) for v in out):
        return out
    return None


def random_real_point(symbols, rng, positive=False):
    """mpf values for ``symbols``: uniform in [-2, 2] (or [0.1, 2] if ``positive``)."""
    lo = 0.1 if positive else -2.0
    return [mpmath.mpf(float(rng.uniform(lo, 2.0))) for _ in symbols]


WIDER_SCALES = (10.0, 100.0, 1000.0)
"""Where no point of [-2, 2] is usable (a model defined on part of the space only, e.g.
``sqrt(psi - 5)``), the points are drawn again from boxes this many times wider."""


def evaluate_at_random(fun, symbols, rng, tries: int = 20):
    """Values of ``fun`` at a random real point where it is defined and real."""
    for scale in (1.0, *WIDER_SCALES):
        for k in range(tries):
            point = random_real_point(symbols, rng, positive=k >= tries // 2)
            vals = _eval_numeric(fun, [v * scale for v in point] if scale != 1 else point)
            if vals is not None:
                return vals
    raise InputError("could not find a random point where the expressions are defined and "
                     f"real (up to {WIDER_SCALES[-1]:g} times [-2, 2] in every variable)")


def singular_values(rows) -> list:
    """Singular values (descending, mpf) of a list-of-lists matrix at :data:`DPS` digits."""
    if not rows or not rows[0]:
        return []
    with mpmath.workdps(DPS):
        A = mpmath.matrix([[mpmath.mpf(v) for v in r] for r in rows])
        s = mpmath.svd_r(A, compute_uv=False)
        return sorted((s[i] for i in range(len(s))), reverse=True)


def numeric_rank(svals, shape) -> tuple[int, float]:
    """Rank from singular values with the tolerance of the module docstring; and that tolerance."""
    if not svals or svals[0] == 0:
        return 0, 0.0
    tol = RANK_RTOL * max(shape) * svals[0]
    return sum(1 for s in svals if s > tol), float(tol)


# -- generic rank ------------------------------------------------------------------------

@dataclass(frozen=True)
class RankResult:
    """Generic rank of O (see module docstring for the method and its probability argument).

    ``rank = reduction.n_pivots + reduced_rank``; ``method`` is ``"exact"`` or
    ``"numeric"``; ``margin`` is, for the numeric method, the smallest kept singular value
    of the reduced matrix relative to the largest (min over points).
    """

    rank: int
    n: int
    reduced_rank: int
    method: str
    points: int
    tolerance: float | None
    margin: float | None
    reduction: Reduction
    statement: str

    @property
    def full_rank(self) -> bool:
        return self.rank == self.n


def _exact_rank(tf: _TrigForm, symbols, rng, points: int) -> int:
    best, done, attempts = 0, 0, 0
    while done < points:
        attempts += 1
        if attempts > 10 * points:
            raise ObsError("observability matrix undefined at every random rational point")
        vals = _to_fractions(tf.matrix.xreplace(_exact_point(tf, symbols, rng)))
        if vals is None:
            continue
        best, done = max(best, fraction_rank(vals)), done + 1
    return best


def _numeric_rank(M: sp.Matrix, symbols, rng, points: int):
    fun = numeric_function(list(M), symbols)
    best, margin, tol = 0, None, None
    with mpmath.workdps(DPS):
        for _ in range(points):
            vals = evaluate_at_random(fun, symbols, rng)
            rows = [vals[i * M.cols:(i + 1) * M.cols] for i in range(M.rows)]
            s = singular_values(rows)
            r, tol = numeric_rank(s, M.shape)
            if r > best:
                best, margin = r, None
            if r == best and r > 0:
                m = float(s[r - 1] / s[0])
                margin = m if margin is None else min(margin, m)
    return best, tol, margin


def _statement(method: str, points: int, reduction: Reduction, tol) -> str:
    red = (f"{reduction.n_pivots} column(s) pivoted by constant unit rows eliminated first; "
           if reduction.pivots else "")
    if method == "exact":
        return (red + f"exact rational arithmetic at {points} random rational points "
                "(sin/cos of angles via the rational parametrisation of the circle); a "
                "nonzero minor of degree D vanishes at one such point with probability "
                "<= D/2e6 (Schwartz-Zippel)")
    if method == "numeric":
        return (red + f"singular values at {DPS} digits at {points} random real points, "
                f"zero below {RANK_RTOL:g} * max(shape) * sigma_max; a nonzero analytic "
                "minor vanishes only on a measure-zero set")
    return red + "no columns left after the reduction: rank from the pivots alone"


def generic_rank(O: sp.Matrix, symbols=None, *, rng=None, points: int = RANK_POINTS,
                 reduction: Reduction | None = None) -> RankResult:
    """Generic rank of ``O`` (eq. 7), exact where possible, else at 50 digits.

    Parameters
    ----------
    O : sympy.Matrix
        With parameters already substituted (:func:`substitute_parameters`).
    symbols : list of Symbol, optional
        The variables (default: the free symbols of O, by name).
    rng : numpy.random.Generator, optional
        Source of the random points (default seeded with 0, reproducible).
    points : int
        Number of random points.
    """
    O = sp.Matrix(O)
    rng = np.random.default_rng(0) if rng is None else rng
    red = reduce_matrix(O) if reduction is None else reduction
    R = red.matrix
    syms = list(symbols) if symbols is not None else sorted(O.free_symbols, key=lambda s: s.name)
    syms = [s for s in syms if s in R.free_symbols] + sorted(
        R.free_symbols - set(syms), key=lambda s: s.name)
    tol = margin = None
    if R.rows == 0 or R.cols == 0:
        r, method = 0, "pivots"
    elif not R.free_symbols:
        r, method = _constant_rank(R)
    else:
        tf = exact_form(R)
        if tf is not None:
            r, method = _exact_rank(tf, syms, rng, points), "exact"
        else:
            (r, tol, margin), method = _numeric_rank(R, syms, rng, points), "numeric"
    return RankResult(rank=red.n_pivots + r, n=O.cols, reduced_rank=r, method=method,
                      points=points, tolerance=tol, margin=margin, reduction=red,
                      statement=_statement(method, points, red, tol))


def _constant_rank(R: sp.Matrix):
    fr = _to_fractions(rationalise(R))
    if fr is not None:
        return fraction_rank(fr), "exact"
    with mpmath.workdps(DPS):
        rows = [[mpmath.mpf(sp.N(e, DPS)) for e in R.row(i)] for i in range(R.rows)]
        return numeric_rank(singular_values(rows), R.shape)[0], "numeric"


# -- rank at a point ---------------------------------------------------------------------

@dataclass(frozen=True)
class PointRank:
    """Rank and singular values of O at one point (``values`` by symbol name)."""

    values: dict
    rank: int
    n: int
    singular_values: tuple
    method: str
    tolerance: float | None
    matrix: tuple

    @property
    def full_rank(self) -> bool:
        return self.rank == self.n


def rank_at(O: sp.Matrix, point: dict) -> PointRank:
    """Rank of ``O`` at ``point`` (symbol -> number), exact if the entries come out rational.

    Singular values are always computed at :data:`DPS` digits. The user's floats are
    turned into the exact rationals of their decimal repr first.
    """
    O = sp.Matrix(O)
    exact = {s: sp.Rational(repr(float(v))) for s, v in point.items()}
    syms = list(point)
    missing = O.free_symbols - set(syms)
    if missing:
        raise InputError(f"point misses value(s) for {', '.join(sorted(map(str, missing)))}")
    E = O.xreplace(exact)
    fr = _to_fractions(E)
    with mpmath.workdps(DPS):
        if fr is not None:
            rows = [[mpmath.mpf(v.numerator) / v.denominator for v in r] for r in fr]
        else:
            vals = _eval_numeric(numeric_function(list(O), syms),
                                 [mpmath.mpf(repr(float(point[s]))) for s in syms])
            if vals is None:
                raise InputError("the observability matrix is undefined (or not real) at "
                                 "the given point")
            rows = [vals[i * O.cols:(i + 1) * O.cols] for i in range(O.rows)]
        s = singular_values(rows)
        if fr is not None:
            rank, method, tol = fraction_rank(fr), "exact", None
        else:
            (rank, tol), method = numeric_rank(s, O.shape), "numeric"
        matrix = tuple(tuple(float(v) for v in r) for r in rows)
    return PointRank(values={s.name: float(v) for s, v in point.items()}, rank=rank,
                     n=O.cols, singular_values=tuple(float(v) for v in s), method=method,
                     tolerance=tol, matrix=matrix)


# -- rank-loss conditions ----------------------------------------------------------------

@dataclass(frozen=True)
class RankLoss:
    """Factors shared by all nonzero maximal minors of the reduced matrix.

    The rank drops below the generic rank where any ``conditions[i] == 0``. ``complete``
    says whether that is the whole rank-loss set (some minor has no other factor);
    ``exhaustive`` whether every maximal minor was examined (at most :data:`MAX_MINORS`).
    """

    conditions: tuple
    minors_total: int
    minors_examined: int
    minors_nonzero: int
    complete: bool
    exhaustive: bool


def _lex_leading_coefficient(f, gens):
    """Coefficient of the lex-largest monomial (in ``gens`` order) of the expanded
    polynomial ``f``, read off its terms (a Poly costs about 1 ms per call here); None when
    ``f`` is not a polynomial in ``gens`` with numeric coefficients."""
    index = {g: i for i, g in enumerate(gens)}
    best = None
    for t in sp.Add.make_args(f):
        c, m = t.as_coeff_Mul()
        key = [0] * len(gens)
        for base, e in m.as_powers_dict().items():
            if base == 1:
                continue
            if base not in index or not (e.is_Integer and e > 0):
                return None
            key[index[base]] += int(e)
        if best is None or key > best[0]:
            best = (key, c)
    return best[1] if best is not None else None


class _Factoring:
    """Factor sets of polynomial-like expressions, with sin/cos of symbols as generators."""

    def __init__(self, order):
        self.order = list(dict.fromkeys(order))

    def _gens(self, expr):
        free = expr.free_symbols
        known = [s for s in self.order if s in free]
        return known + sorted(free - set(known), key=lambda s: s.name)

    def _relations(self, expr):
        rel = []
        for s in self.order:
            S, C = _trig_generators(s)
            if S in expr.free_symbols or C in expr.free_symbols:
                rel.append((S, C))
        return rel

    def normalise(self, f):
        """``f`` or ``-f``, whichever has a positive leading coefficient (lex, model order)."""
        f = sp.expand(f)
        lc = _lex_leading_coefficient(f, self._gens(f))
        return -f if lc is not None and lc.is_negative else f

    def _reduce_trig(self, f):
        for S, C in self._relations(f):
            if f.is_polynomial(C):
                f = sp.expand(sp.rem(sp.expand(f), C**2 + S**2 - 1, C))
        return f

    def normal_form(self, expr, polynomial: bool = False):
        """Expanded numerator of ``expr``, reduced modulo ``sin^2 + cos^2 = 1`` (degree in
        each cos generator at most one, a canonical form); 0 if ``expr`` vanishes."""
        num = expr if polynomial else sp.fraction(sp.together(expr))[0]
        return self._reduce_trig(sp.expand(num))

    def factors(self, expr, depth: int = 0, polynomial: bool = False):
        """frozenset of sign-normalised non-constant factors of ``expr``'s numerator,
        or None when ``expr`` is identically zero (modulo sin^2 + cos^2 = 1).
        ``polynomial=True`` promises that ``expr`` is a polynomial (skips ``together``)."""
        num = expr if polynomial else sp.fraction(sp.together(expr))[0]
        num = sp.expand(num)
        if num == 0:
            return None
        try:
            flist = _factor_list(num)
        except sp.PolynomialError:
            flist = [(num, 1)]
        return self.reduced([f for f, _k in flist], depth)

    def reduced(self, irreducible, depth: int = 0):
        """:meth:`factors` of the product of ``irreducible`` (factors from ``factor_list``),
        without factoring them again: each is only reduced modulo ``sin^2 + cos^2 = 1``
        (and refactored if that changed it) and sign-normalised."""
        out = set()
        for f in irreducible:
            g = self._reduce_trig(f)
            if g == 0:
                return None
            if not g.free_symbols:
                continue
            if depth < 2 and g is not f and sp.expand(g - f) != 0:
                sub = self.factors(g, depth + 1)
                if sub is None:
                    return None
                out |= sub
            else:
                out.add(self.normalise(g))
        return frozenset(out)


def _factor_list(num):
    """``[(factor, multiplicity)]`` of ``num`` over the integers, the constant dropped.

    A polynomial goes straight to ``Poly.factor_list``: ``sp.factor_list`` first brings any
    expression to a rational function (``together``), which for the small minors of most
    models costs more than the factoring itself. Anything else takes ``sp.factor_list``.
    """
    gens = sorted(num.free_symbols, key=lambda s: s.name)
    if gens and num.is_polynomial(*gens):
        return [(f.as_expr(), k) for f, k in _factor_poly(sp.Poly(num, *gens))]
    return sp.factor_list(num)[1]


def _factor_poly(p: sp.Poly) -> list:
    """``[(Poly factor, multiplicity)]`` of ``p`` over the integers, the constant dropped.

    Monomial factors and the integer content come off first (``terms_gcd``). Where the
    rest, ``q``, has degree one in a generator x, ``q = c * r`` with ``c`` the gcd of its
    coefficients in x and ``r`` primitive of degree one in x, which is irreducible (Gauss's
    lemma: a factor of degree 0 in x divides the content, 1); so only ``c``, with one
    generator fewer, is factored further, and nothing at all when the coefficient of x is a
    single term (``c`` then divides every term of ``q``: it is 1). Minors are often of
    degree one in some input or parameter: this skips the full multivariate factorisation
    (square-free part, Wang's algorithm) that costs most of the rank-loss conditions.
    """
    if p.is_ground:
        return []
    if not p.domain.is_ZZ:
        p = p.clear_denoms(convert=True)[1]
    exps, q = p.terms_gcd()
    out = [(sp.Poly(x, *p.gens), e) for x, e in zip(p.gens, exps) if e]
    q = q.primitive()[1]
    if q.is_ground:
        return out
    linear = [(sum(1 for m in q.monoms() if m[i] == 1), i)
              for i, x in enumerate(q.gens) if q.degree(x) == 1]
    if not linear or len(q.gens) == 1:
        return out + q.factor_list()[1]
    n_terms, i = min(linear)
    if n_terms == 1:
        return out + [(q, 1)]
    rest = q.gens[:i] + q.gens[i + 1:]
    parts = ({}, {})   # coefficients of x^0 and x^1, as polynomials in ``rest``
    for m, c in q.as_dict().items():
        parts[m[i]][m[:i] + m[i + 1:]] = c
    b, a = (sp.Poly.from_dict(d, *rest, domain=sp.ZZ) if d else sp.Poly(0, *rest, domain=sp.ZZ)
            for d in parts)
    c = a.gcd(b)
    r = q.exquo(sp.Poly(c.as_expr(), *q.gens, domain=sp.ZZ))
    return out + _factor_poly(c) + [(r, 1)]


def _numerically_zero(expr, symbols, rng) -> bool:
    fun = numeric_function([expr], symbols)
    with mpmath.workdps(DPS):
        for _ in range(2):
            (v,) = evaluate_at_random(fun, symbols, rng)
            if abs(v) > _ZERO_ABS:
                return False
    return True


def _unique_rows(R: sp.Matrix):
    seen, rows = set(), []
    for i in range(R.rows):
        key = tuple(R.row(i))  # structural equality, as srepr's (without printing)
        if key not in seen:
            seen.add(key)
            rows.append(i)
    return rows


def _atomise(M: sp.Matrix):
    """Replace non-rational subexpressions by generator symbols ``__g0, __g1, ...``, so that
    factoring is polynomial algebra; and the way back.

    Rational powers of one base share one generator: ``b**(p/q)`` for every exponent of
    ``b`` in ``M`` becomes ``g**(p*Q/q)`` with ``g = b**(1/Q)``, Q the least common
    denominator (so ``sqrt(r2)``, ``r2**(3/2)`` and ``r2**(-3/2)`` are ``g``, ``g**3`` and
    ``g**-3``, and a minor's numerator stays small). Other functions are generators of
    their own. The relation ``g**Q = b`` is not used, which is why minors of such matrices
    are also tested for zero numerically.
    """
    powers = {}
    for a in M.atoms(sp.Pow):
        if not a.exp.is_Integer and a.exp.is_Rational:
            powers.setdefault(a.base, []).append(a)
    other = [a for a in M.atoms(sp.Pow) if not a.exp.is_Rational]
    other += list(M.atoms(sp.Function))
    keys = sorted(list(powers) + other, key=sp.default_sort_key)
    rep, back = {}, {}
    for k, key in enumerate(keys):
        g = sp.Symbol(f"__g{k}", real=True)
        if key in powers:
            q = math.lcm(*(int(a.exp.q) for a in powers[key]))
            back[g] = key ** sp.Rational(1, q)
            rep.update({a: g ** int(a.exp * q) for a in powers[key]})
        else:
            back[g] = key
            rep[key] = g
    if not rep:
        return M, {}
    return M.xreplace(rep), back


def _minor(A: sp.Matrix):
    """Determinant by Laplace expansion for r <= 4 (no ``dotprodsimp``), else Berkowitz."""
    r = A.rows
    if r == 1:
        return A[0, 0]
    if r == 2:
        return A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    if r <= 4:
        return sp.Add(*[(-1) ** j * A[0, j] * _minor(A.minor_submatrix(0, j))
                        for j in range(r) if A[0, j] != 0])
    return A.det(method="berkowitz")


@dataclass(frozen=True)
class _Prepared:
    """A matrix in polynomial-friendly form: trig generators, then other atoms replaced."""

    matrix: sp.Matrix
    back: dict
    fac: _Factoring
    exact: bool
    polynomial: bool


def _prepare(M: sp.Matrix, symbols) -> _Prepared:
    tf = _trig_form(M)
    G, gback = _atomise(tf.matrix)
    order = list(symbols) + sorted(M.free_symbols - set(symbols), key=lambda s: s.name)
    order += [g for s in tf.trig for g in tf.trig[s]] + sorted(gback, key=lambda s: s.name)
    exact = not gback and exact_form(M, tf) is not None
    gens = sorted(G.free_symbols, key=lambda s: s.name)
    polynomial = all(e.is_polynomial(*gens) for e in G)
    back = {k: v.xreplace(tf.back) for k, v in gback.items()}
    back.update(tf.back)
    return _Prepared(G, back, _Factoring(order), exact, polynomial)


def _back(e, prep: _Prepared):
    return sp.expand(e.xreplace(prep.back).xreplace(prep.back))


def _divides(f, p) -> bool:
    """Whether polynomial ``f`` divides polynomial ``p`` (exact: one divisor is a Groebner
    basis of the ideal it generates, so the remainder is zero iff it divides)."""
    gens = sorted(f.free_symbols | p.free_symbols, key=lambda s: s.name)
    return sp.div(p, f, *gens)[1] == 0


def _domain_entries(M: sp.Matrix, polynomial: bool):
    """The entries of ``M`` in ``QQ[gens]`` (``polynomial``) or its fraction field, gens
    sorted by name (lex order: a cos generator before its sin, so ``cos^2`` leads
    ``cos^2 + sin^2 - 1``); ``(domain, polynomial ring, rows)``, or None when an entry is
    not a rational function with rational coefficients (e.g. it holds a Float)."""
    gens = sorted(M.free_symbols, key=lambda s: s.name)
    if not gens:
        return None
    K = sp.QQ[tuple(gens)] if polynomial else sp.QQ.frac_field(*gens)
    try:
        rows = [[K.from_sympy(M[i, j]) for j in range(M.cols)] for i in range(M.rows)]
    except (sp.CoercionFailed, sp.PolynomialError):
        return None
    return K, (K.ring if polynomial else K.field.ring), rows


def _small(prep: _Prepared, r: int) -> bool:
    """Whether the minors are cheaper by expression arithmetic than in a ring: 2 x 2 minors
    of polynomials of at most 4 terms (building the ring, its monomial code generated on
    first use, costs about 2 ms; such a minor less than 0.5 ms)."""
    return prep.polynomial and r <= 2 and all(len(sp.Add.make_args(e)) <= 4
                                              for e in prep.matrix)


class _RingMinors:
    """Maximal minors in the polynomial ring of the matrix's generators.

    The entries go once into the ring (or its fraction field) and every minor is taken
    there (``DomainMatrix.det``), numerator and denominator cancelled by exact gcds; zero
    tests modulo ``sin^2 + cos^2 = 1`` and divisibility are ring operations too. About 50x
    faster than ``together``, ``expand`` and ``rem`` on expression trees, whose cost explodes
    with the high Lie orders' entries (a 3-state model with a range output: 0.07 s against
    3 s for its six minors, which then took the 5 s limit with the other expression steps).
    """

    def __init__(self, prep: _Prepared, K, P, rows):
        self.prep, self.K, self.P, self.rows = prep, K, P, rows
        self._gens_at = None
        self.trig = []
        for s in prep.fac.order:
            S, C = _trig_generators(s)
            if S in P.symbols and C in P.symbols:
                S, C = P(S), P(C)
                self.trig.append(C ** 2 + S ** 2 - 1)

    def numerator(self, rs, cs):
        """``(numerator, minor)`` of rows ``rs`` and columns ``cs``; numerator in the ring."""
        from sympy.polys.matrices import DomainMatrix

        r = len(rs)
        d = DomainMatrix([[self.rows[i][j] for j in cs] for i in rs], (r, r), self.K).det()
        return (d if self.prep.polynomial else d.numer), d

    def vanishes(self, num) -> bool:
        """Whether ``num`` is zero modulo ``sin^2 + cos^2 = 1`` (the remainder by each
        relation, whose lex leading term is cos^2, is the canonical form)."""
        for g in self.trig:
            num = num.rem(g)
        return not num

    def divides(self, f, num) -> bool:
        """Whether the expression ``f`` divides ``num`` (one divisor is a Groebner basis)."""
        if not f.free_symbols <= set(self.P.symbols):
            return False
        return not num.rem(self.P.from_expr(f))

    def numerically_zero(self, num, order, rng) -> bool:
        """Whether ``num`` vanishes at two random real points (generators evaluated from
        the model's symbols ``order``): relative to the sum of its terms' magnitudes below
        :data:`_ZERO_REL`, i.e. cancelled to within the working precision. Needed when the
        generators are related (``sqrt(b)**2 = b``), which the ring does not know."""
        if self._gens_at is None:
            exprs = [self.prep.back.get(g, g).xreplace(self.prep.back) for g in self.P.symbols]
            self._gens_at = numeric_function(exprs, order)
        with mpmath.workdps(DPS):
            terms = [(mpmath.mpf(int(c.numerator)) / int(c.denominator), m)
                     for m, c in num.terms()]
            for _ in range(2):
                vals = evaluate_at_random(self._gens_at, order, rng)
                parts = [c * mpmath.fprod(v ** e for v, e in zip(vals, m) if e)
                         for c, m in terms]
                if abs(mpmath.fsum(parts)) > _ZERO_REL * mpmath.fsum(abs(t) for t in parts):
                    return False
        return True

    @staticmethod
    def size(num):
        """Sort key: number of terms, then the total degree of the largest."""
        return (len(num), max((sum(m) for m in num.monoms()), default=0))


def rank_loss_conditions(rank: RankResult, symbols=(), *, rng=None,
                         max_minors: int = MAX_MINORS, budget=None) -> RankLoss:
    """Rank-loss conditions: factors common to all maximal minors of the reduced matrix.

    The smallest nonzero minor is factored (``factor_list``, sin/cos of a symbol as
    generators, each factor reduced modulo ``sin^2 + cos^2 = 1``, signs normalised); a
    factor is kept when it divides every other nonzero minor exactly (polynomial
    division, far cheaper than factoring each). Every reported factor therefore makes
    every maximal minor vanish. ``complete`` holds when the factored minor has no other
    non-constant factor, so the conditions describe the whole rank-loss set.

    Parameters
    ----------
    rank : RankResult
        From :func:`generic_rank` (gives the reduced matrix and its generic rank r).
    symbols : sequence of Symbol
        Preferred variable order (states first) for sign normalisation.
    rng : numpy.random.Generator, optional
        For the numeric zero test of minors that are not rational functions.
    max_minors : int
        At most this many maximal minors are examined.
    budget : obsanalysis.symbolic.identifiability.Budget, optional
        Checked between minors (raises when the time budget is spent).
    """
    rng = np.random.default_rng(1) if rng is None else rng
    R, r = rank.reduction.matrix, rank.reduced_rank
    if r == 0:
        return RankLoss((), 0, 0, 0, True, True)
    prep = _prepare(R, symbols)
    free = R.free_symbols
    order = [s for s in prep.fac.order if s in free]
    rows = _unique_rows(prep.matrix)
    total = math.comb(len(rows), r) * math.comb(R.cols, r)
    dom = None if _small(prep, r) else _domain_entries(prep.matrix, prep.polynomial)
    ring = _RingMinors(prep, *dom) if dom is not None else None
    nonzero, examined = [], 0
    for rs, cs in product(combinations(rows, r), combinations(range(R.cols), r)):
        if examined >= max_minors:
            break
        examined += 1
        if budget is not None:
            budget.check()
        if ring is not None:
            num, minor = ring.numerator(rs, cs)
            if ring.vanishes(num) or (not prep.exact and ring.numerically_zero(num, order,
                                                                                  rng)):
                continue
        else:
            minor = _minor(prep.matrix.extract(list(rs), list(cs)))
            num = sp.expand(minor if prep.polynomial else sp.fraction(sp.together(minor))[0])
            if prep.fac.normal_form(num, polynomial=True) == 0 or (
                    not prep.exact and _numerically_zero(minor.xreplace(prep.back), order,
                                                         rng)):
                continue
        nonzero.append(num)
    if not nonzero:
        return RankLoss((), total, examined, 0, False, examined == total)
    if ring is not None:
        nonzero.sort(key=ring.size)
        first, divides = nonzero[0].as_expr(), ring.divides
    else:
        nonzero.sort(key=lambda e: (len(e.args) if e.is_Add else 1, sp.count_ops(e)))
        first, divides = nonzero[0], _divides
    flist = _factor_list(first)
    # per raw factor: its display factors (reduced, normalised); factored once, not again
    shown = {f: prep.fac.reduced([f]) or () for f, _k in flist if f.free_symbols}
    raw = {}   # display factor -> raw factor for division tests
    for f, fs in shown.items():
        for c in fs:
            raw.setdefault(c, f)
    for num in nonzero[1:]:
        if budget is not None:
            budget.check()
        raw = {c: f for c, f in raw.items() if divides(f, num)}
        if not raw:
            break
    complete = len(raw) == len({c for fs in shown.values() for c in fs})
    conds = sorted((_back(c, prep) for c in raw), key=sp.default_sort_key)
    exhaustive = examined == total
    return RankLoss(tuple(conds), total, examined, len(nonzero),
                    bool(complete and exhaustive), exhaustive)


def factor_set(expr, symbols=()):
    """Sign-normalised non-constant factors of ``expr`` (sin/cos of symbols as generators);
    None if ``expr`` is identically zero."""
    prep = _prepare(sp.Matrix([expr]), symbols)
    fs = prep.fac.factors(prep.matrix[0], polynomial=prep.polynomial)
    if fs is None:
        return None
    return frozenset(_back(f, prep) for f in fs)


# -- user points and restrictions ----------------------------------------------------------

def resolve_names(values: dict[str, float], symbols, option: str) -> dict:
    """Map names to the given symbols; unknown names are an InputError naming them."""
    by_name = {s.name: s for s in symbols}
    unknown = [n for n in values if n not in by_name]
    if unknown:
        raise InputError(f"{option}: unknown symbol(s) {', '.join(unknown)}; known: "
                         f"{', '.join(by_name)}")
    return {by_name[n]: v for n, v in values.items()}


def restrict(O: sp.Matrix, values: dict) -> sp.Matrix:
    """``O`` with ``values`` (symbol -> number) substituted exactly (rationals)."""
    return sp.Matrix(O).xreplace({s: sp.Rational(repr(float(v))) for s, v in values.items()})
