"""The observability matrix at a point without symbolic expansion: truncated Taylor series.

This is the evaluation scheme of Sedoglavic's algorithm (A. Sedoglavic, "A probabilistic
algorithm to test local algebraic observability in polynomial time", J. Symbolic
Computation 33(5), 2002). For ``xdot = f(x, u)``, ``y = h(x)`` with the initial state
``x(0) = z`` the output's Taylor coefficients are ``y_k = L_f^k h(z) / k!`` (inputs held
constant; with time-varying inputs ``u(t) = sum u_j t^j / j!`` they are the extended Lie
derivatives at the input derivatives ``u_j``). So the rows ``k! * d y_k / d z`` are exactly
the rows of the observability matrix O (eq. 7) at ``z``.

The solution ``x(t)`` is computed as a truncated power series by Picard iteration
(iteration j makes coefficients 0..j exact), every coefficient carried as a *dual number*
``(value, d value / d z)`` (forward-mode differentiation), so ``d y_k / d z`` comes out
without any symbolic expression being built. The work is polynomial in the order and the
number of variables, not exponential as an expansion of nested Lie derivatives can be.

Two fields of numbers:

* :class:`ModP` (exact): integers modulo the Mersenne prime ``p = 2**61 - 1``. A random
  point is drawn in F_p; the rank of O over F_p at a uniformly random point of F_p^N
  equals its generic rank except with probability at most ``D / p`` per point
  (Schwartz-Zippel, D the degree of a nonzero maximal minor after clearing denominators;
  the reduction mod p of a rational point is uniform). ``sqrt`` (and half-integer powers)
  use the modular square root (``p = 3 mod 4``); a point where it does not exist is
  redrawn. ``sin``, ``cos``, ``tan`` and ``exp`` of arguments ``g`` are allowed when the
  gradients of all their arguments are linearly independent at a random point: then the
  arguments are Q-linearly independent modulo constants and, by Ax's theorem (J. Ax, "On
  Schanuel's conjectures", Annals of Mathematics 93, 1971), the atoms ``exp(g)``,
  ``exp(i g)`` satisfy no algebraic relation over the rational functions other than
  ``sin^2 + cos^2 = 1``; so their values at t = 0 are drawn as an independent random point
  (on the circle for a sin/cos pair), with derivatives ``d sin g = cos g dg``, ...
  The exact field decides the generic rank of the model as an algebraic (complex-analytic)
  system; it equals the real generic rank whenever the model is real on an open set (the
  minors are analytic, so vanishing on an open real set means vanishing identically). It
  does not notice a model that is nowhere real, e.g. ``sqrt(-x**2 - 1)``.
* :class:`Real` (numeric): mpmath reals at :data:`DPS` digits with the true function
  values, for everything else (``log``, ``atan``, ``atan2``, ``asin``, ``acos``, ``abs``,
  ``sign``, ``min``, ``max``, other fractional powers, transcendental constants).

Expressions are translated node by node from SymPy trees built by the model-file parser
(never from text).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from fractions import Fraction

import mpmath
import numpy as np
import sympy as sp

from ..errors import ObsError
from .precision import DPS

P = 2**61 - 1           # Mersenne prime of the exact field; P % 4 == 3


EXP_MAX_ARG = 10_000
"""Largest ``|g|`` of an ``exp(g)`` evaluated (``exp(1e4)`` has 4343 digits); beyond it
the point is redrawn: a nested ``exp(exp(...))`` would need memory without bound."""


class Resample(ObsError):
    """The random point is unusable (division by zero, no square root, outside a domain)."""


# -- fields --------------------------------------------------------------------------------

class ModP:
    """The exact field F_p (see module docstring)."""

    exact = True
    name = "integers modulo the prime 2^61 - 1 (exact)"
    p = P

    def const(self, q) -> int:
        q = Fraction(q)
        den = q.denominator % self.p
        if den == 0:
            raise Resample("denominator vanishes modulo p")
        return (q.numerator % self.p) * pow(den, -1, self.p) % self.p

    def reduce(self, a):
        return a % self.p

    def inv(self, a):
        a = int(a) % self.p
        if a == 0:
            raise Resample("division by zero at the random point")
        return pow(a, -1, self.p)

    def random(self, rng) -> int:
        return int(rng.integers(1, self.p))

    def is_zero(self, a) -> bool:
        return int(a) % self.p == 0

    def sqrt(self, a):
        a = int(a) % self.p
        r = pow(a, (self.p + 1) // 4, self.p)
        if r * r % self.p != a:
            raise Resample("no square root modulo p at the random point")
        return r

    def circle(self, rng):
        """A random point (S, C) with S^2 + C^2 = 1: ``(2t/(1+t^2), (1-t^2)/(1+t^2))``."""
        t = self.random(rng)
        d = self.inv(1 + t * t)
        return 2 * t * d % self.p, (1 - t * t) * d % self.p

    def fun0(self, name, ctx, arg):
        """Value at t = 0 of an atom (independent random values, see module docstring)."""
        if name in ("sin", "cos"):
            S, C = ctx.trig0(arg)
            return S if name == "sin" else C
        if name == "exp":
            return ctx.exp0(arg)
        raise ObsError(f"{name} is not available in the exact field")  # pragma: no cover


class Real:
    """mpmath reals at :data:`DPS` digits (see module docstring)."""

    exact = False
    name = f"reals at {DPS} significant digits (mpmath)"

    def const(self, q):
        q = Fraction(q)
        return mpmath.mpf(q.numerator) / q.denominator

    def reduce(self, a):
        return a

    def inv(self, a):
        if a == 0:
            raise Resample("division by zero at the random point")
        return 1 / a

    def random(self, rng):
        return mpmath.mpf(float(rng.uniform(0.1, 2.0))) * (1 if rng.random() < 0.5 else -1)

    def is_zero(self, a) -> bool:
        return a == 0

    def sqrt(self, a):
        if a <= 0:
            raise Resample("square root of a non-positive number at the random point")
        return mpmath.sqrt(a)


# -- jets: truncated series with dual-number coefficients -------------------------------------

class Ctx:
    """One evaluation: the field, the number N of differentiation variables, the series
    length, and the caches of atom values at t = 0."""

    def __init__(self, field, n_vars: int, seed: int = 0):
        self.F = field
        self.N = n_vars
        self.seed = int(seed)
        self.atoms: dict = {}   # per pass: jets shared by several atoms (sin/cos pairs)
        self.init: dict = {}    # for the whole evaluation: atom values drawn at t = 0

    def atom_rng(self, key):
        """A generator for the value of atom ``key`` at t = 0: depends on the point's seed
        and the atom only, not on the order in which atoms are met."""
        return np.random.default_rng((self.seed, zlib.crc32(sp.srepr(key).encode())))

    def trig0(self, arg):
        key = ("trig", arg)
        if key not in self.init:
            self.init[key] = self.F.circle(self.atom_rng(key))
        return self.init[key]

    def exp0(self, arg):
        key = ("exp", arg)
        if key not in self.init:
            self.init[key] = self.F.random(self.atom_rng(key))
        return self.init[key]

    def zeros(self, L):
        return np.full((L, self.N + 1), self.F.const(0), dtype=object)

    # jets are object arrays (L, N+1); scalars (field elements) are constants
    def add(self, a, b):
        ja, jb = isinstance(a, np.ndarray), isinstance(b, np.ndarray)
        if not ja and not jb:
            return self.F.reduce(a + b)
        if ja and jb:
            L = min(len(a), len(b))
            return self.F.reduce(a[:L] + b[:L])
        j, s = (a, b) if ja else (b, a)
        out = j.copy()
        out[0, 0] = self.F.reduce(out[0, 0] + s)
        return out

    def scale(self, a, s):
        if not isinstance(a, np.ndarray):
            return self.F.reduce(a * s)
        return self.F.reduce(a * s)

    def mul(self, a, b):
        ja, jb = isinstance(a, np.ndarray), isinstance(b, np.ndarray)
        if not (ja and jb):
            return self.scale(b, a) if not ja else self.scale(a, b)
        L = min(len(a), len(b))
        out = self.zeros(L)
        av, bv = a[:L, 0], b[:L, 0]
        ag, bg = a[:L, 1:], b[:L, 1:]
        for k in range(L):
            ra, rb = av[:k + 1], bv[k::-1]
            out[k, 0] = np.dot(ra, rb)
            out[k, 1:] = np.dot(ra, bg[k::-1]) + np.dot(rb, ag[:k + 1])
        return self.F.reduce(out)

    def dual_mul(self, x, y):
        """Product of two dual numbers (1-D arrays of length N+1)."""
        out = np.empty_like(x)
        out[0] = x[0] * y[0]
        out[1:] = x[0] * y[1:] + y[0] * x[1:]
        return self.F.reduce(out)

    def conv_at(self, a, b, k, lo=0):
        """Dual-number coefficient k of a*b, summing i = lo..k of a_i b_{k-i}."""
        ra, rb = a[lo:k + 1], b[k - lo::-1] if k - lo >= 0 else b[:0]
        out = np.empty(self.N + 1, dtype=object)
        out[0] = np.dot(ra[:, 0], rb[:, 0])
        out[1:] = np.dot(ra[:, 0], rb[:, 1:]) + np.dot(rb[:, 0], ra[:, 1:])
        return self.F.reduce(out)

    def dual_inv(self, x):
        v = self.F.inv(x[0])
        out = np.empty_like(x)
        out[0] = v
        out[1:] = -(v * v) * x[1:]
        return self.F.reduce(out)

    def inv(self, b):
        if not isinstance(b, np.ndarray):
            return self.F.inv(b)
        L = len(b)
        out = self.zeros(L)
        c0 = self.dual_inv(b[0])
        out[0] = c0
        for k in range(1, L):
            s = self.conv_at(b, out, k, lo=1)
            out[k] = self.F.reduce(-self.dual_mul(c0, s))
        return out

    def power_int(self, a, n: int):
        if n < 0:
            return self.inv(self.power_int(a, -n))
        if not isinstance(a, np.ndarray):
            return self.F.reduce(a ** n) if not self.F.exact else pow(int(a), n, self.F.p)
        result, base = None, a
        while n:
            if n & 1:
                result = base if result is None else self.mul(result, base)
            n >>= 1
            if n:
                base = self.mul(base, base)
        return result if result is not None else self.F.const(1)

    def power_rational(self, a, alpha: Fraction):
        """``a**alpha`` for a rational alpha by the recurrence of ``A B' = alpha A' B``."""
        if alpha.denominator == 1:
            return self.power_int(a, int(alpha))
        if self.F.exact and alpha.denominator != 2:
            raise ObsError("only half-integer powers in the exact field")  # pragma: no cover
        al = self.F.const(alpha)
        a0 = a[0, 0] if isinstance(a, np.ndarray) else a
        if self.F.exact:
            r = self.F.sqrt(a0)
            v0 = pow(r, int(alpha.numerator), self.F.p) if alpha.numerator >= 0 else \
                pow(self.F.inv(r), -int(alpha.numerator), self.F.p)
        else:
            if a0 <= 0:
                raise Resample("fractional power of a non-positive number")
            v0 = mpmath.power(a0, mpmath.mpf(alpha.numerator) / alpha.denominator)
        if not isinstance(a, np.ndarray):
            return v0
        L = len(a)
        out = self.zeros(L)
        d0 = self.F.reduce(al * v0 * self.F.inv(a0))      # d(a^alpha)/da at a0
        out[0, 0] = v0
        out[0, 1:] = self.F.reduce(d0 * a[0, 1:])
        inv_a0 = self.dual_inv(a[0])
        for k in range(1, L):
            s = np.zeros(self.N + 1, dtype=object) + self.F.const(0)
            for j in range(1, k + 1):
                c = self.F.reduce(al * j - (k - j))
                s = s + c * self.dual_mul(a[j], out[k - j])
            s = self.F.reduce(s * self.F.inv(self.F.const(k)))
            out[k] = self.dual_mul(s, inv_a0)
        return out

    def exp_like(self, a, b0):
        """``B`` with ``B' = A' B`` and initial dual value ``b0``."""
        L = len(a)
        out = self.zeros(L)
        out[0] = b0
        for k in range(1, L):
            s = np.zeros(self.N + 1, dtype=object) + self.F.const(0)
            for j in range(1, k + 1):
                s = s + j * self.dual_mul(a[j], out[k - j])
            out[k] = self.F.reduce(s * self.F.inv(self.F.const(k)))
        return out

    def sincos(self, a, s0, c0):
        L = len(a)
        S, C = self.zeros(L), self.zeros(L)
        S[0, 0], C[0, 0] = s0, c0
        S[0, 1:] = self.F.reduce(c0 * a[0, 1:])
        C[0, 1:] = self.F.reduce(-s0 * a[0, 1:])
        for k in range(1, L):
            ss = np.zeros(self.N + 1, dtype=object) + self.F.const(0)
            cc = ss.copy()
            for j in range(1, k + 1):
                ss = ss + j * self.dual_mul(a[j], C[k - j])
                cc = cc - j * self.dual_mul(a[j], S[k - j])
            ik = self.F.inv(self.F.const(k))
            S[k], C[k] = self.F.reduce(ss * ik), self.F.reduce(cc * ik)
        return S, C

    def deriv(self, a):
        """``A'`` (one coefficient shorter)."""
        if not isinstance(a, np.ndarray):
            return self.F.const(0)
        ks = np.arange(1, len(a), dtype=object).reshape(-1, 1)
        return self.F.reduce(a[1:] * ks)

    def integrate(self, d, b0, L):
        """``B`` of length L with ``B' = d`` and initial dual value ``b0``."""
        out = self.zeros(L)
        out[0] = b0
        for k in range(1, L):
            if isinstance(d, np.ndarray):
                if k - 1 < len(d):
                    out[k] = self.F.reduce(d[k - 1] * self.F.inv(self.F.const(k)))
            elif k == 1:
                out[1, 0] = d
        return out

    def by_derivative(self, a, v0, dphi0, dphi_jet):
        """``phi(A)`` from its value ``v0``, ``phi'(a0)`` and the jet of ``phi'(A) A'``."""
        L = len(a)
        b0 = np.empty(self.N + 1, dtype=object)
        b0[0] = v0
        b0[1:] = self.F.reduce(dphi0 * a[0, 1:])
        return self.integrate(dphi_jet, b0, L)


# -- SymPy expressions on jets -------------------------------------------------------------

_REAL_ONLY = (sp.log, sp.atan, sp.atan2, sp.asin, sp.acos, sp.Abs, sp.sign, sp.Min, sp.Max,
              sp.sinh, sp.cosh, sp.tanh, sp.Heaviside, sp.DiracDelta)


def exact_admissible(exprs, variables, rng) -> bool:
    """Whether the exact field can evaluate ``exprs`` (see module docstring)."""
    exprs = list(exprs)
    for e in exprs:
        if e.atoms(*_REAL_ONLY):
            return False
        for n in e.atoms(sp.Number, sp.NumberSymbol):
            if not n.is_Rational:
                return False
        for pw in e.atoms(sp.Pow):
            if pw.exp.is_Rational and pw.exp.q not in (1, 2):
                return False
            if not pw.exp.is_Rational:
                return False
        for fn in e.atoms(sp.Function):
            if not isinstance(fn, (sp.sin, sp.cos, sp.tan, sp.exp)):
                return False
    args = []
    for e in exprs:
        for a in e.atoms(sp.sin, sp.cos, sp.tan, sp.exp):
            arg = a.args[0] if not isinstance(a, sp.exp) else a.args[0]
            if arg not in args:
                args.append(arg)
    if not args:
        return True
    if any(not a.free_symbols for a in args):
        return False
    syms = sorted(set().union(*(a.free_symbols for a in args)), key=lambda s: s.name)
    if len(args) > len(syms):
        return False
    point = {s: sp.Rational(int(rng.integers(-10**6, 10**6)), int(rng.integers(1, 997)))
             for s in syms}
    try:
        G = sp.Matrix([[sp.diff(a, s).xreplace(point) for s in syms] for a in args])
        return all(e.is_Rational for e in G) and G.rank() == len(args)
    except (ZeroDivisionError, TypeError):
        return False


class Evaluator:
    """Evaluate SymPy expressions on jets; ``values`` maps symbols to jets or scalars."""

    def __init__(self, ctx: Ctx, values: dict):
        self.ctx = ctx
        self.values = values
        self.memo: dict = {}

    def __call__(self, e):
        if e in self.memo:
            return self.memo[e]
        v = self._eval(e)
        self.memo[e] = v
        return v

    def _eval(self, e):
        c, F = self.ctx, self.ctx.F
        if e.is_Symbol:
            if e not in self.values:
                raise ObsError(f"no value for {e}")  # pragma: no cover - caller's duty
            return self.values[e]
        if e.is_Rational:
            return F.const(Fraction(int(e.p), int(e.q)))
        if e.is_Number or isinstance(e, sp.NumberSymbol):
            if F.exact:
                raise ObsError(f"constant {e} in the exact field")  # pragma: no cover
            return mpmath.mpf(sp.N(e, DPS + 10))
        if e.is_Add:
            out = F.const(0)
            for a in e.args:
                out = c.add(out, self(a))
            return out
        if e.is_Mul:
            out = F.const(1)
            for a in e.args:
                out = c.mul(out, self(a))
            return out
        if e.is_Pow:
            base = self(e.base)
            if not e.exp.is_Rational:
                if F.exact:
                    raise ObsError("symbolic exponent in the exact field")  # pragma: no cover
                return self._eval(sp.exp(e.exp * sp.log(e.base)))
            return c.power_rational(base, Fraction(int(e.exp.p), int(e.exp.q)))
        return self._function(e)

    def _scalar(self, e):
        """Value of a constant atom (no jet)."""
        F = self.ctx.F
        if F.exact:
            raise ObsError(f"constant {e} in the exact field")  # pragma: no cover
        v = sp.N(e.xreplace({s: sp.Float(self.values[s], DPS) for s in e.free_symbols}),
                 DPS + 10)
        if not v.is_real or not v.is_finite:
            raise Resample(f"{e} undefined or not real at the random point")
        return mpmath.mpf(v)

    def _function(self, e):  # noqa: C901 - one branch per function
        c, F = self.ctx, self.ctx.F
        args = [self(a) for a in e.args]
        jets = [isinstance(a, np.ndarray) for a in args]
        if not any(jets):
            if F.exact:
                if isinstance(e, (sp.sin, sp.cos)):
                    return F.fun0(type(e).__name__, c, e.args[0])
                if isinstance(e, sp.tan):
                    s = F.fun0("sin", c, e.args[0])
                    return s * F.inv(F.fun0("cos", c, e.args[0])) % F.p
                if isinstance(e, sp.exp):
                    return F.fun0("exp", c, e.args[0])
            return self._real_scalar(e, args)
        a = args[0]
        if isinstance(e, (sp.sin, sp.cos, sp.tan)):
            key = ("trig", e.args[0])
            if key not in c.atoms:
                if F.exact:
                    s0, c0 = c.trig0(e.args[0])
                else:
                    s0, c0 = mpmath.sin(a[0, 0]), mpmath.cos(a[0, 0])
                c.atoms[key] = c.sincos(a, s0, c0)
            S, C = c.atoms[key]
            if isinstance(e, sp.sin):
                return S
            if isinstance(e, sp.cos):
                return C
            return c.mul(S, c.inv(C))
        if isinstance(e, sp.exp):
            if F.exact:
                v0 = c.exp0(e.args[0])
            else:
                if abs(a[0, 0]) > EXP_MAX_ARG:
                    raise Resample("exp overflows at the random point")
                v0 = mpmath.exp(a[0, 0])
            b0 = np.empty(c.N + 1, dtype=object)
            b0[0] = v0
            b0[1:] = F.reduce(v0 * a[0, 1:])
            return c.exp_like(a, b0)
        x0 = a[0, 0]
        da = c.deriv(a)
        if isinstance(e, sp.log):
            if x0 <= 0:
                raise Resample("log of a non-positive number")
            return c.by_derivative(a, mpmath.log(x0), 1 / x0, c.mul(da, c.inv(a)))
        if isinstance(e, sp.atan):
            g = c.inv(c.add(1, c.mul(a, a)))
            return c.by_derivative(a, mpmath.atan(x0), 1 / (1 + x0 * x0), c.mul(da, g))
        if isinstance(e, (sp.asin, sp.acos)):
            if not -1 < x0 < 1:
                raise Resample("asin/acos outside (-1, 1)")
            sgn = 1 if isinstance(e, sp.asin) else -1
            g = c.power_rational(c.add(1, c.scale(c.mul(a, a), -1)), Fraction(-1, 2))
            v0 = mpmath.asin(x0) if sgn == 1 else mpmath.acos(x0)
            return c.by_derivative(a, v0, sgn / mpmath.sqrt(1 - x0 * x0),
                                   c.scale(c.mul(da, g), sgn))
        if isinstance(e, sp.atan2):
            Y, X = args
            Y, X = self._as_jet(Y, len(a) if jets[0] else len(args[1])), \
                self._as_jet(X, len(a) if jets[0] else len(args[1]))
            y0, x0 = Y[0, 0], X[0, 0]
            r2 = c.add(c.mul(X, X), c.mul(Y, Y))
            num = c.add(c.mul(X, c.deriv(Y)), c.scale(c.mul(Y, c.deriv(X)), -1))
            d = c.mul(num, c.inv(r2))
            if x0 == 0 and y0 == 0:
                raise Resample("atan2(0, 0)")
            b0 = np.empty(c.N + 1, dtype=object)
            den = 1 / (x0 * x0 + y0 * y0)
            b0[0] = mpmath.atan2(y0, x0)
            b0[1:] = (X[0, 0] * Y[0, 1:] - Y[0, 0] * X[0, 1:]) * den
            return c.integrate(d, b0, min(len(X), len(Y)))
        if isinstance(e, (sp.sinh, sp.cosh, sp.tanh)):
            E = self(sp.exp(e.args[0]))
            Ei = c.inv(E)
            if isinstance(e, sp.sinh):
                return c.scale(c.add(E, c.scale(Ei, -1)), mpmath.mpf(1) / 2)
            if isinstance(e, sp.cosh):
                return c.scale(c.add(E, Ei), mpmath.mpf(1) / 2)
            return c.mul(c.add(E, c.scale(Ei, -1)), c.inv(c.add(E, Ei)))
        if isinstance(e, sp.Abs):
            if x0 == 0:
                raise Resample("abs at zero")
            return c.scale(a, 1 if x0 > 0 else -1)
        if isinstance(e, (sp.sign, sp.Heaviside, sp.DiracDelta)):
            return self._step(e, x0)
        if isinstance(e, (sp.Min, sp.Max)):
            vals = [(v[0, 0] if isinstance(v, np.ndarray) else v) for v in args]
            best = (min if isinstance(e, sp.Min) else max)(vals)
            if vals.count(best) > 1:
                raise Resample("min/max tie")
            return args[vals.index(best)]
        raise ObsError(f"no series rule for {type(e).__name__}")  # pragma: no cover

    @staticmethod
    def _step(e, x0):
        """sign, Heaviside, DiracDelta (from derivatives of abs, min, max): locally
        constant away from zero, where a generic point never is."""
        if x0 == 0:
            raise Resample(f"{type(e).__name__} at zero")
        if isinstance(e, sp.sign):
            return mpmath.mpf(1 if x0 > 0 else -1)
        if isinstance(e, sp.Heaviside):
            return mpmath.mpf(1 if x0 > 0 else 0)
        return mpmath.mpf(0)

    def _as_jet(self, v, L):
        if isinstance(v, np.ndarray):
            return v
        out = self.ctx.zeros(L)
        out[0, 0] = v
        return out

    def _real_scalar(self, e, args):
        fn = {sp.sin: mpmath.sin, sp.cos: mpmath.cos, sp.tan: mpmath.tan, sp.exp: mpmath.exp,
              sp.log: mpmath.log, sp.atan: mpmath.atan, sp.asin: mpmath.asin,
              sp.acos: mpmath.acos, sp.sinh: mpmath.sinh, sp.cosh: mpmath.cosh,
              sp.tanh: mpmath.tanh, sp.Abs: abs}.get(type(e))
        if isinstance(e, (sp.exp, sp.sinh, sp.cosh)) and abs(args[0]) > EXP_MAX_ARG:
            raise Resample(f"{type(e).__name__} overflows at the random point")
        try:
            if fn is not None:
                v = fn(*args)
            elif isinstance(e, sp.atan2):
                v = mpmath.atan2(*args)
            elif isinstance(e, (sp.sign, sp.Heaviside, sp.DiracDelta)):
                v = self._step(e, args[0])
            elif isinstance(e, sp.Min):
                v = min(args)
            elif isinstance(e, sp.Max):
                v = max(args)
            else:
                raise ObsError(f"no rule for {type(e).__name__}")  # pragma: no cover
        except (ValueError, ZeroDivisionError, OverflowError, MemoryError) as err:
            raise Resample(str(err) or type(err).__name__) from None
        if isinstance(v, mpmath.mpc) or not mpmath.isfinite(v):
            raise Resample(f"{e} undefined or not real at the random point")
        return v


# -- the observability matrix at a point ------------------------------------------------------

@dataclass
class SeriesPoint:
    """O at one point: ``rows[k]`` is the o x N block ``grad L^k h`` (field elements)."""

    field: object
    point: dict
    blocks: list
    checks: list


def observability_blocks(states, f, h, inputs, field, rng, order: int, *,
                         input_orders: bool = False, point: dict | None = None,
                         checks=(), budget=None, point_in_field: bool = False,
                         atom_seed: int | None = None) -> SeriesPoint:
    """Blocks ``grad L^k h`` (k = 0..order) of O at a random (or the given) point.

    Parameters
    ----------
    states : sequence of Symbol
        The differentiation variables z (states, augmented ones included), length N.
    f, h : sequence of sympy.Expr
        Dynamics (length N) and outputs, in the symbols of ``states`` and ``inputs`` only
        (parameters substituted).
    inputs : sequence of Symbol
        Known inputs: constants (random values) or, with ``input_orders``, series with
        random Taylor coefficients (their derivatives up to ``order``).
    field : ModP or Real
    point : dict, optional
        Symbol -> value (exact rationals or floats; field elements if ``point_in_field``)
        instead of random values; the input derivatives ``u_d1, ...`` may be given in it.
    atom_seed : int, optional
        Seed of the atom values at t = 0 in the exact field (default drawn from ``rng``).
    checks : sequence of sympy.Expr
        Functions whose gradient at the same point is returned too (``checks``).
    budget : callable, optional
        Called with the order reached after each Picard iteration (may raise).
    """
    N = len(states)
    ctx = Ctx(field, N, int(rng.integers(2**62)) if atom_seed is None else atom_seed)

    def value(sym):
        if point is not None and point_in_field:
            return point[sym]
        if point is not None:
            if sym not in point:
                raise ObsError(f"no value for {sym}")  # pragma: no cover
            return field.const(Fraction(point[sym])) if field.exact else \
                mpmath.mpf(point[sym]) if not isinstance(point[sym], mpmath.mpf) else point[sym]
        return field.random(rng)

    z0 = []
    for i, s in enumerate(states):
        row = np.full(N + 1, field.const(0), dtype=object)
        row[0] = value(s)
        row[i + 1] = field.const(1)
        z0.append(row)
    L = order + 1
    uvals = {}
    for u in inputs:
        u0 = value(u)
        if input_orders:
            jet = ctx.zeros(L)
            jet[0, 0] = u0
            for j in range(1, L):
                name = sp.Symbol(f"{u.name}_d{j}", real=True)
                uj = value(name) if point is not None and name in point else \
                    field.random(rng) if point is None else field.const(0)
                jet[j, 0] = field.reduce(uj * field.inv(field.const(math.factorial(j))))
            uvals[u] = jet
        else:
            uvals[u] = u0
    x = [row.reshape(1, -1).copy() for row in z0]
    for j in range(1, L):
        vals = dict(uvals)
        vals.update({s: xs for s, xs in zip(states, x)})
        ev = Evaluator(ctx, {k: (v[:j] if isinstance(v, np.ndarray) else v)
                             for k, v in vals.items()})
        ctx.atoms = {}
        F = [ev(e) for e in f]
        x = [ctx.integrate(Fi, z0[i], j + 1) for i, Fi in enumerate(F)]
        if budget is not None:
            budget(j)
    vals = dict(uvals)
    vals.update({s: xs for s, xs in zip(states, x)})
    ctx.atoms = {}
    ev = Evaluator(ctx, vals)
    Y = [ev(e) for e in h]
    blocks = []
    for k in range(L):
        fk = field.const(math.factorial(k))
        rows = []
        for y in Y:
            if isinstance(y, np.ndarray) and k < len(y):
                rows.append([field.reduce(v * fk) for v in y[k, 1:]])
            else:
                rows.append([field.const(0)] * N)
        blocks.append(rows)
    grads = []
    if checks:
        ctx.atoms = {}
        ev0 = Evaluator(ctx, {s: xs[:1] for s, xs in zip(states, x)} |
                        {u: (v[:1] if isinstance(v, np.ndarray) else v)
                         for u, v in uvals.items()})
        for g in checks:
            gv = ev0(g)
            grads.append(list(gv[0, 1:]) if isinstance(gv, np.ndarray)
                         else [field.const(0)] * N)
    pt = {s: r[0] for s, r in zip(states, z0)}
    return SeriesPoint(field, pt, blocks, grads)
