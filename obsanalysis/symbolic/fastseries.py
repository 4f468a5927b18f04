"""The Taylor-series evaluation of O at scale: vectorised series arithmetic over F_p.

The scheme of :mod:`.taylor` (Sedoglavic) for rational models in the exact field F_p,
``p = 2^61 - 1``, reorganised for many variables:

* **Online coefficients, not Picard iteration.** The dynamics and outputs are compiled once
  into a tape of binary operations (``add``, ``mul``, constant multiple, ``inv``). At
  step k every node's Taylor coefficient k is computed from coefficients ``<= k`` of its
  operands (a product ``c_k = sum_j a_j b_(k-j)``; an inverse ``c_k = -(sum_(j>=1) b_j
  c_(k-j)) / b_0``), and the states advance by ``x_(k+1) = F_k / (k + 1)``. Each
  coefficient is computed once: work ``O(order^2)`` per product, not ``O(order^3)``.
* **Forward mode in one block.** Every coefficient carries its gradient in all N variables
  at once (a row of length N); the tangent of a product coefficient is two
  vector-matrix products over the operands' histories.
* **Vectorised over the field.** Nodes of one depth and kind are processed together. The
  convolutions are matrix products done exactly in float64 BLAS: each residue (< 2^61)
  is split into three 21-bit limbs, so every partial sum of limb products stays below
  ``2^53`` for up to 2048 coefficients; the nine limb products are recombined modulo p
  in uint64 with the Mersenne reduction ``2^61 = 1``.
* **Resumable.** The evaluation of a point keeps its histories, so raising the order
  (``--order auto``) extends it instead of starting again, and stops as soon as the
  caller has what it needs.

Used by :class:`obsanalysis.symbolic.identifiability.NumericSource` for models built from
``+ - * /`` and integer powers (every model of the SI.jl suite); anything else (sin, exp,
sqrt, the real field) takes the general evaluator of :mod:`.taylor`.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import sympy as sp

from .taylor import P, Resample

M = np.uint64(P)
MAX_COEFFICIENTS = 2048          # exactness of the limb products (see module docstring)
_MASK21 = np.uint64((1 << 21) - 1)


# -- arithmetic modulo p on uint64 arrays -------------------------------------------------------

def _reduce(x):
    """x < 2^64 (uint64) to [0, p)."""
    r = (x & M) + (x >> np.uint64(61))
    return np.where(r >= M, r - M, r)


def _shiftmod(x, e: int):
    """x * 2^e mod p for x < 2^64 (uint64), any e >= 0."""
    e %= 61
    if e == 0:
        return _reduce(x)
    lo = (x << np.uint64(e)) & M
    hi = x >> np.uint64(61 - e)
    return _reduce(lo + hi)


def _limbs(a, dtype=np.float64):
    a = np.asarray(a, dtype=np.uint64)
    return [(a & _MASK21).astype(dtype), ((a >> np.uint64(21)) & _MASK21).astype(dtype),
            (a >> np.uint64(42)).astype(dtype)]


def _combine(parts):
    """Sum over (s, t) of parts[s][t] * 2^(21 (s + t)) mod p; parts exact integers < 2^53."""
    acc = [None] * 5
    for s in range(3):
        for t in range(3):
            v = parts[s][t]
            v = np.rint(v).astype(np.uint64) if v.dtype != np.uint64 else v
            acc[s + t] = v if acc[s + t] is None else acc[s + t] + v
    out = _shiftmod(acc[0], 0)
    for q in range(1, 5):
        out = _reduce(out + _shiftmod(acc[q], 21 * q))
    return out


def matmul_mod(A_limbs, B_limbs):
    """(A @ B) mod p from the limbs of A and B (lists of three float64 arrays); the three
    limbs of A are stacked so that each limb of B is read once."""
    m = A_limbs[0].shape[-2]
    A3 = np.concatenate(A_limbs, axis=-2)
    R = [np.matmul(A3, B_limbs[t]) for t in range(3)]
    return _combine([[R[t][..., s * m:(s + 1) * m, :] for t in range(3)] for s in range(3)])


def mul_mod(a, b):
    """Elementwise a * b mod p (broadcasting), a, b < p."""
    al, bl = _limbs(a), _limbs(b)
    return _combine([[al[s] * bl[t] for t in range(3)] for s in range(3)])


def add_mod(a, b):
    return _reduce(np.asarray(a, np.uint64) + np.asarray(b, np.uint64))


def neg_mod(a):
    a = np.asarray(a, np.uint64)
    return np.where(a == 0, a, M - a)


# -- the tape -------------------------------------------------------------------------------------

class Unsupported(Exception):
    """The expression needs the general evaluator (a function, a fractional power)."""


def _const(q) -> int:
    q = Fraction(q)
    den = q.denominator % P
    if den == 0:
        raise Resample("denominator vanishes modulo p")
    return (q.numerator % P) * pow(den, -1, P) % P


class Tape:
    """Binary operations in topological order; nodes are ``(op, a, b)``:
    ``("x", i)`` state i, ``("u", j)`` input j, ``("c", v)`` a constant, ``("add", a, b)``,
    ``("mul", a, b)``, ``("cmul", a, v)`` (v a field constant), ``("inv", a)``."""

    def __init__(self, states, inputs):
        self.nodes: list = []
        self.memo: dict = {}
        self.sidx = {s: i for i, s in enumerate(states)}
        self.uidx = {u: j for j, u in enumerate(inputs)}
        for i in range(len(states)):
            self._add(("x", i))
        for j in range(len(inputs)):
            self._add(("u", j))

    def _add(self, node) -> int:
        if node in self.memo:
            return self.memo[node]
        self.nodes.append(node)
        self.memo[node] = len(self.nodes) - 1
        return len(self.nodes) - 1

    def const(self, v: int) -> int:
        return self._add(("c", int(v) % P))

    def compile(self, e) -> int:
        if e.is_Symbol:
            if e in self.sidx:
                return self.sidx[e]
            if e in self.uidx:
                return len(self.sidx) + self.uidx[e]
            raise Unsupported(f"unknown symbol {e}")
        if e.is_Rational:
            return self.const(_const(Fraction(int(e.p), int(e.q))))
        if e.is_Add:
            ids = [self.compile(a) for a in e.args]
            out = ids[0]
            for i in ids[1:]:
                out = self._add(("add", out, i))
            return out
        if e.is_Mul:
            coeff, rest = e.as_coeff_Mul()
            ids = [self.compile(a) for a in sp.Mul.make_args(rest)]
            out = ids[0]
            for i in ids[1:]:
                out = self._add(("mul", out, i))
            if coeff != 1:
                if not coeff.is_Rational:
                    raise Unsupported(str(coeff))
                out = self._add(("cmul", out, _const(Fraction(int(coeff.p), int(coeff.q)))))
            return out
        if e.is_Pow and e.exp.is_Integer:
            n = int(e.exp)
            base = self.compile(e.base)
            if n == 0:
                return self.const(1)
            res, b, m = None, base, abs(n)
            while m:
                if m & 1:
                    res = b if res is None else self._add(("mul", res, b))
                m >>= 1
                if m:
                    b = self._add(("mul", b, b))
            return self._add(("inv", res)) if n < 0 else res
        raise Unsupported(type(e).__name__)


def admissible(exprs) -> bool:
    """Whether every expression is built from ``+ - * /``, integer powers and rationals."""
    for e in exprs:
        if e.atoms(sp.Function) or any(not pw.exp.is_Integer for pw in e.atoms(sp.Pow)):
            return False
        if any(not n.is_Rational for n in e.atoms(sp.Number)) or e.atoms(sp.NumberSymbol):
            return False
    return True


def _levels(nodes):
    lev = []
    for nd in nodes:
        if nd[0] in ("x", "u", "c"):
            lev.append(0)
        elif nd[0] in ("cmul", "inv"):
            lev.append(lev[nd[1]] + 1)
        else:
            lev.append(max(lev[nd[1]], lev[nd[2]]) + 1)
    return lev


def _index(pos: list):
    """A slice where the positions are consecutive (a view, no copy), else the list."""
    if pos and pos == list(range(pos[0], pos[0] + len(pos))):
        return slice(pos[0], pos[0] + len(pos))
    return pos


# -- the evaluation at one point ---------------------------------------------------------------

class Series:
    """The Taylor coefficients (and their gradients in the N states) of every node of the
    tape at one point, extended on demand (:meth:`extend`); see the module docstring."""

    def __init__(self, states, f, h, inputs, z0: dict, u0: dict, input_coefficients=None,
                 capacity: int = 64):
        self.N = len(states)
        tape = Tape(states, inputs)
        self.f_ids = [tape.compile(e) for e in f]
        self.h_ids = [tape.compile(e) for e in h]
        self.nodes = tape.nodes
        self.n_nodes = len(self.nodes)
        lev = _levels(self.nodes)
        self.groups = []      # per level: {op: (node ids, a ids, b ids or consts)}
        for L in range(1, max(lev, default=0) + 1):
            by = {}
            for i, nd in enumerate(self.nodes):
                if lev[i] == L:
                    by.setdefault(nd[0], []).append(i)
            self.groups.append({op: self._group(op, ids) for op, ids in by.items()})
        # nodes whose coefficient history is needed: operands of mul/inv, inv nodes
        need = set()
        for nd in self.nodes:
            if nd[0] == "mul":
                need.update((nd[1], nd[2]))
            elif nd[0] == "inv":
                need.add(nd[1])
        need.update(i for i, nd in enumerate(self.nodes) if nd[0] == "inv")
        self.hist_ids = sorted(need)
        self.hpos = {n: i for i, n in enumerate(self.hist_ids)}
        self.cap = 0
        self.K = -1                       # coefficients 0..K computed
        self.z0 = [int(z0[s]) % P for s in states]
        self.u0 = [int(u0[u]) % P for u in inputs]
        self.u_coef = input_coefficients  # per input: list of coefficients (None: constant)
        self.inv0 = {}
        self.cur_val = np.zeros(self.n_nodes, dtype=np.uint64)
        self.cur_tan = np.zeros((self.n_nodes, self.N), dtype=np.uint64)
        self.F_prev = None
        self.rows: list = []              # per order k: the o x N block (uint64)
        self._grow(capacity)

    @staticmethod
    def _group(op, ids):
        return ids

    def _grow(self, cap: int) -> None:
        if cap <= self.cap:
            return
        cap = max(cap, min(2 * self.cap, getattr(self, "cap_limit", 1 << 30)))
        H = len(self.hist_ids)
        hv = np.zeros((H, cap), dtype=np.uint64)
        hl = [np.zeros((H, cap, self.N), dtype=np.float64) for _ in range(3)]
        if self.cap:
            hv[:, :self.cap] = self.hist_val
            for t in range(3):
                hl[t][:, :self.cap] = self.hist_tan[t]
        self.hist_val, self.hist_tan, self.cap = hv, hl, cap

    def extend(self, K: int, tick=None) -> None:
        """Compute coefficients up to K (rows of O up to order K)."""
        if K >= MAX_COEFFICIENTS:
            raise ValueError(f"at most {MAX_COEFFICIENTS - 1} orders in the fast evaluator")
        self._grow(K + 1)
        while self.K < K:
            self._step(self.K + 1)
            self.K += 1
            if tick is not None:
                tick(self.K)

    def _store(self, ids, k):
        hp = [self.hpos[i] for i in ids if i in self.hpos]
        if not hp:
            return
        src = [i for i in ids if i in self.hpos]
        self.hist_val[hp, k] = self.cur_val[src]
        lim = _limbs(self.cur_tan[src])
        for t in range(3):
            self.hist_tan[t][hp, k] = lim[t]

    def _step(self, k: int) -> None:
        N = self.N
        cv, ct = self.cur_val, self.cur_tan
        # leaves: states, inputs, constants
        xs = np.arange(N)
        if k == 0:
            cv[:N] = np.array(self.z0, dtype=np.uint64)
            ct[:N] = 0
            ct[xs, xs] = 1
        else:
            ik = np.uint64(pow(k, -1, P))
            fv, ft = self.F_prev
            cv[:N] = mul_mod(fv, ik)
            ct[:N] = mul_mod(ft, ik)
        nu = len(self.u0)
        for j in range(nu):
            if k == 0:
                cv[N + j] = self.u0[j]
            else:
                coefs = self.u_coef[j] if self.u_coef is not None else None
                cv[N + j] = coefs[k] if coefs is not None and k < len(coefs) else 0
        ct[N:N + nu] = 0
        consts = [i for i, nd in enumerate(self.nodes) if nd[0] == "c"]
        if consts:
            cv[consts] = [self.nodes[i][1] if k == 0 else 0 for i in consts]
            ct[consts] = 0
        self._store(list(range(N + nu)) + consts, k)
        for groups in self.groups:
            for op, ids in groups.items():
                self._op(op, ids, k)
                self._store(ids, k)
        self.F_prev = (cv[self.f_ids].copy(), ct[self.f_ids].copy())
        fk = np.uint64(math.factorial(k) % P)
        self.rows.append(mul_mod(ct[self.h_ids], fk))

    def _conv(self, ia, ib, k, lo: int = 0, b_own=None):
        """Coefficient k of the products a*b for the pairs (ia, ib), value and tangent,
        summing j = lo..k of a_j b_(k-j) (operands' histories hold coefficients <= k)."""
        pa = _index([self.hpos[i] for i in ia])
        pb = _index([self.hpos[i] for i in ib])
        hv, ht = self.hist_val, self.hist_tan
        A = hv[pa, lo:k + 1]                       # a_j, j = lo..k
        Brev = hv[pb, :k + 1 - lo][:, ::-1]        # b_(k-j), j = lo..k
        val = matmul_mod([x[:, None, :] for x in _limbs(A)],
                         [x[:, :, None] for x in _limbs(Brev)])[:, 0, 0]
        # tangent: sum_j a_j Tb_(k-j) + b_(k-j) Ta_j (twice the first for a square)
        Arev = hv[pa, lo:k + 1][:, ::-1]           # a_(k-m), m = 0..k-lo
        Tb = [ht[t][pb, :k + 1 - lo] for t in range(3)]
        t1 = matmul_mod([x[:, None, :] for x in _limbs(Arev)], Tb)[:, 0, :]
        if list(ia) == list(ib):
            return val, add_mod(t1, t1)
        Ta = [ht[t][pa, lo:k + 1] for t in range(3)]
        t2 = matmul_mod([x[:, None, :] for x in _limbs(Brev)], Ta)[:, 0, :]
        return val, add_mod(t1, t2)

    def _op(self, op, ids, k):
        cv, ct = self.cur_val, self.cur_tan
        nodes = self.nodes
        if op == "add":
            a = [nodes[i][1] for i in ids]
            b = [nodes[i][2] for i in ids]
            cv[ids] = add_mod(cv[a], cv[b])
            ct[ids] = add_mod(ct[a], ct[b])
        elif op == "cmul":
            a = [nodes[i][1] for i in ids]
            c = np.array([nodes[i][2] for i in ids], dtype=np.uint64)
            cv[ids] = mul_mod(cv[a], c)
            ct[ids] = mul_mod(ct[a], c[:, None])
        elif op == "mul":
            a = [nodes[i][1] for i in ids]
            b = [nodes[i][2] for i in ids]
            cv[ids], ct[ids] = self._conv(a, b, k)
        elif op == "inv":
            b = [nodes[i][1] for i in ids]
            if k == 0:
                inv = []
                for bi in b:
                    v = int(cv[bi])
                    if v == 0:
                        raise Resample("division by zero at the random point")
                    inv.append(pow(v, -1, P))
                self.inv0.update(zip(ids, inv))
            iv = np.array([self.inv0[i] for i in ids], dtype=np.uint64)
            niv = neg_mod(iv)
            if k == 0:
                cv[ids] = iv
                # d(1/b) = -(1/b)^2 db
                ct[ids] = mul_mod(ct[b], mul_mod(niv, iv)[:, None])
                return
            # c_k = -inv * sum_(j>=1) b_j c_(k-j); the history of c holds c_0..c_(k-1)
            hb = [self.hpos[i] for i in b]
            hc = [self.hpos[i] for i in ids]
            hv, ht = self.hist_val, self.hist_tan
            Bj = hv[hb, 1:k + 1]                           # b_j, j = 1..k
            Crev = hv[hc, :k][:, ::-1]                     # c_(k-j), j = 1..k
            s = matmul_mod([x[:, None, :] for x in _limbs(Bj)],
                           [x[:, :, None] for x in _limbs(Crev)])[:, 0, 0]
            ck = mul_mod(niv, s)
            cv[ids] = ck
            # Tc_k = -inv (sum_(j>=1) b_j Tc_(k-j) + sum_(j>=0) c_(k-j) Tb_j), c_k now known
            Tc = [ht[t][hc, :k][:, ::-1] for t in range(3)]   # Tc_(k-j)
            t1 = matmul_mod([x[:, None, :] for x in _limbs(Bj)],
                            [np.ascontiguousarray(x) for x in Tc])[:, 0, :]
            Call = np.concatenate([ck[:, None], hv[hc, :k][:, ::-1]], axis=1)  # c_(k-j)
            Tb = [ht[t][hb, :k + 1] for t in range(3)]
            t2 = matmul_mod([x[:, None, :] for x in _limbs(Call)], Tb)[:, 0, :]
            ct[ids] = mul_mod(add_mod(t1, t2), niv[:, None])
        else:  # pragma: no cover
            raise ValueError(op)

    def blocks(self, K: int) -> list:
        """Rows of O of orders 0..K as lists of Python ints (o x N each)."""
        return [[[int(v) for v in row] for row in self.rows[k]] for k in range(K + 1)]
