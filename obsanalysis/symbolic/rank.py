"""The generic rank of the observability matrix (eq. 7) and its rank at a point.

Ranks are never taken with SymPy's symbolic ``Matrix.rank()`` (unreliable: it must decide
whether symbolic pivots vanish). Instead:

* **Reduction first** (as the paper does to reach eq. 21). A row of O that is a constant
  multiple of a unit vector e_j (a directly measured state, e.g. ``grad psi``) pivots
  column j: subtracting multiples of it clears column j in every other row and leaves
  the other columns untouched, so ``rank O = #pivots + rank O[other rows, other
  columns]``, identically in the symbols. Pivoting is repeated until no constant unit
  row remains. The fish's 34 x 18 matrix reduces to its two position columns, i.e. O_p.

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
    ``RANK_RTOL * max(rows, cols) * sigma_max`` (``RANK_RTOL = 1e-30``,
    :mod:`obsanalysis.symbolic.precision`). Entries that are identically zero evaluate to
    ~1e-50 relative, genuine ones at a random point to many orders of magnitude above the
    threshold; the smallest kept singular value is reported as the margin.

The rank-loss conditions of the reduced matrix are :mod:`obsanalysis.symbolic.rankloss`;
the matrix itself, and the names its users import, :mod:`obsanalysis.symbolic.observability`.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import mpmath
import numpy as np
import sympy as sp

from ..errors import InputError, ObsError
from .precision import DPS, RANK_RTOL, WIDER_SCALES

RANK_POINTS = 3         # random points for the generic rank
_NUM_RANGE = 10**6      # numerators of random rationals in [-_NUM_RANGE, _NUM_RANGE]
_DEN_RANGE = 997        # denominators in [1, _DEN_RANGE]


def rationalise(M: sp.Matrix) -> sp.Matrix:
    """Replace every Float in ``M`` by the exact rational of its decimal repr."""
    floats = sp.Matrix(M).atoms(sp.Float)
    if not floats:
        return sp.Matrix(M)
    return sp.Matrix(M).xreplace({f: sp.Rational(repr(float(f))) for f in floats})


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
class TrigForm:
    """``M`` with sin/cos/tan of bare symbols replaced by generator symbols S_s, C_s."""

    matrix: sp.Matrix
    trig: dict          # angle symbol -> (S, C)
    back: dict          # S -> sin(s), C -> cos(s)


def trig_generators(s: sp.Symbol):
    return sp.Symbol(f"__sin_{s.name}", real=True), sp.Symbol(f"__cos_{s.name}", real=True)


def trig_form(M: sp.Matrix) -> TrigForm:
    """Replace ``sin(s)``, ``cos(s)``, ``tan(s)`` of bare symbols by generators."""
    trig, rep = {}, {}
    for a in sp.Matrix(M).atoms(sp.sin, sp.cos, sp.tan):
        s = a.args[0]
        if not s.is_Symbol:
            continue
        S, C = trig.setdefault(s, trig_generators(s))
        rep[a] = S if isinstance(a, sp.sin) else C if isinstance(a, sp.cos) else S / C
    back = {}
    for s, (S, C) in trig.items():
        back[S], back[C] = sp.sin(s), sp.cos(s)
    return TrigForm(sp.Matrix(M).xreplace(rep), trig, back)


def exact_form(M: sp.Matrix, tf: TrigForm | None = None):
    """A :class:`TrigForm` if ``M`` is rational in its symbols and in sin/cos of symbols
    (``tf``: ``M``'s trig form, when already made)."""
    tf = trig_form(M) if tf is None else tf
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


def _exact_point(tf: TrigForm, symbols, rng) -> dict:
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


def _exact_rank(tf: TrigForm, symbols, rng, points: int) -> int:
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
