"""Rank-loss conditions: where the observability matrix (eq. 7) drops below its generic rank.

On the reduced matrix R of generic rank r (:mod:`obsanalysis.symbolic.rank`), a factor
shared by all nonzero r x r minors makes all of them vanish, so the rank drops where it is
zero. The smallest nonzero minor is factored (``factor_list``; ``sin``/``cos`` of a symbol
are generators tied by ``sin^2 + cos^2 = 1``; other non-rational subexpressions become
generators too) and a factor is kept when it divides every other nonzero minor exactly
(polynomial division). The kept factors, sign-normalised, are the rank-loss conditions.
They describe the rank-loss set completely (``complete``) when the factored minor has no
other non-constant factor; otherwise the rank may also drop on lower-dimensional sets
where all the remaining cofactors vanish, which a restriction (``when``) explores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations, product

import mpmath
import numpy as np
import sympy as sp

from .precision import DPS
from .rank import (
    RankResult,
    evaluate_at_random,
    exact_form,
    numeric_function,
    trig_form,
    trig_generators,
)

MAX_MINORS = 5000       # cap on maximal minors examined for rank-loss conditions
_ZERO_ABS = 1e-35       # numeric zero test for minors that are not polynomials
_ZERO_REL = 1e-30       # the same for a numerator, relative to its terms' magnitudes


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
            S, C = trig_generators(s)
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
    tf = trig_form(M)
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
            S, C = trig_generators(s)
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
