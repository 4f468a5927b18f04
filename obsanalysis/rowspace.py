"""Row spaces of O at a point: rank, column deletion, membership of a gradient, kernel.

Over the exact field F_p (:class:`obsanalysis.taylor.ModP`) by Gaussian elimination; over
the reals at 50 digits by singular values, a singular value counting as zero below
``RANK_RTOL * max(shape) * sigma_max`` after every row is scaled to unit length (row
scaling leaves the row space, hence rank, kernel and membership, unchanged, and evens out
the factorials and growth of high Lie orders).

The criteria (Hermann & Krener, "Nonlinear controllability and observability", IEEE TAC
22(5), 1977; the column-deletion form is that of STRIKE-GOLDD, Villaverde et al.,
"Structural identifiability of dynamic systems biology models", PLoS Comput Biol 12(10),
2016):

* variable z_j is locally (weakly) observable iff ``dz_j`` lies in the row space of O,
  i.e. iff no vector of the kernel of O has a nonzero j-th entry, i.e. iff deleting
  column j lowers the rank;
* a function g is locally observable iff ``grad g`` lies in the row space of O, i.e. iff
  appending ``grad g`` as a row does not raise the rank.

At a point where O has its generic rank these hold generically (with the probability of
the random point, see :mod:`obsanalysis.observability`).
"""

from __future__ import annotations

import mpmath

from .taylor import DPS, P

RANK_RTOL = 1e-30


def _rref_modp(rows, ncols):
    """Reduced row echelon form over F_p: (rows, pivot columns)."""
    A = [[int(v) % P for v in r] for r in rows]
    piv, r = [], 0
    for c in range(ncols):
        k = next((i for i in range(r, len(A)) if A[i][c]), None)
        if k is None:
            continue
        A[r], A[k] = A[k], A[r]
        inv = pow(A[r][c], -1, P)
        A[r] = [v * inv % P for v in A[r]]
        for i in range(len(A)):
            if i != r and A[i][c]:
                f = A[i][c]
                A[i] = [(a - f * b) % P for a, b in zip(A[i], A[r])]
        piv.append(c)
        r += 1
        if r == len(A):
            break
    return A[:r], piv


def _svd(rows):
    with mpmath.workdps(DPS):
        scaled = []
        for r in rows:
            n = mpmath.sqrt(sum(mpmath.mpf(v) ** 2 for v in r))
            if n != 0:
                scaled.append([mpmath.mpf(v) / n for v in r])
        if not scaled:
            return [], None
        n = len(scaled[0])
        scaled += [[mpmath.mpf(0)] * n for _ in range(max(0, n - len(scaled)))]
        A = mpmath.matrix(scaled)
        U, S, V = mpmath.svd_r(A)
        s = [S[i] for i in range(len(S))]
        return s, V


def rank(rows, ncols: int, exact: bool) -> int:
    """Rank of the matrix ``rows`` (list of lists)."""
    if not rows or ncols == 0:
        return 0
    if exact:
        return len(_rref_modp(rows, ncols)[1])
    s, _ = _svd(rows)
    if not s or max(s) == 0:
        return 0
    tol = RANK_RTOL * max(len(rows), ncols) * max(s)
    return sum(1 for v in s if v > tol)


def kernel_basis(rows, ncols: int, exact: bool) -> list[list]:
    """A basis of the kernel: for F_p the RREF basis (1 at one free column, 0 at the
    others); for the reals the right singular vectors of the zero singular values."""
    if exact:
        R, piv = _rref_modp(rows, ncols) if rows else ([], [])
        free = [c for c in range(ncols) if c not in piv]
        basis = []
        for fcol in free:
            v = [0] * ncols
            v[fcol] = 1
            for i, pc in enumerate(piv):
                v[pc] = (-R[i][fcol]) % P
            basis.append(v)
        return basis
    r = rank(rows, ncols, False)
    if r == ncols:
        return []
    # kernel = orthogonal complement of the row space: V rows beyond the rank
    s, V = _svd(rows + [[0] * ncols] * max(0, ncols - len(rows)))
    order = sorted(range(len(s)), key=lambda i: -s[i])
    return [[V[i, j] for j in range(ncols)] for i in order[r:]]


def rational_reconstruction(a: int, bound: int = 2**30):
    """The fraction n/d with |n|, d <= bound congruent to ``a`` mod p, or None (Wang)."""
    a = int(a) % P
    r0, r1, s0, s1 = P, a, 0, 1
    while r1 > bound:
        q = r0 // r1
        r0, r1 = r1, r0 - q * r1
        s0, s1 = s1, s0 - q * s1
    if s1 == 0 or abs(s1) > bound:
        return None
    from fractions import Fraction

    return Fraction(r1, s1) if s1 > 0 else Fraction(-r1, -s1)


ZERO_COMPONENT = 1e-20   # |entry| of a unit kernel vector (or projection) counted as zero


def analyse_rows(rows, ncols: int, exact: bool, grads=()):
    """``(rank, kernel basis, observable flag per column, flag per gradient, margin)`` at
    one point, from one decomposition: column j is observable iff every kernel vector has
    a zero j-th entry (the column-deletion criterion); a gradient is in the row space iff
    it is orthogonal to the kernel."""
    if exact:
        basis = kernel_basis(rows, ncols, True)
        r = ncols - len(basis)
        cols = [all(v[j] % P == 0 for v in basis) for j in range(ncols)]
        gflags = [all(sum(int(a) * b for a, b in zip(g, v)) % P == 0 for v in basis)
                  for g in grads]
        return r, basis, cols, gflags, None
    with mpmath.workdps(DPS):
        s, V = _svd(rows + [[0] * ncols] * max(0, ncols - len(rows)))
        if not s or max(s) == 0:
            return 0, [], [False] * ncols, [all(v == 0 for v in g) for g in grads], None
        order = sorted(range(len(s)), key=lambda i: -s[i])
        tol = RANK_RTOL * max(len(rows), ncols) * s[order[0]]
        r = sum(1 for v in s if v > tol)
        basis = [[V[i, j] for j in range(ncols)] for i in order[r:]]
        cols = [all(abs(v[j]) < ZERO_COMPONENT for v in basis) for j in range(ncols)]
        gflags = []
        for g in grads:
            gn = mpmath.sqrt(sum(mpmath.mpf(x) ** 2 for x in g))
            gflags.append(gn == 0 or all(abs(sum(mpmath.mpf(a) * b for a, b in zip(g, v)))
                                         / gn < ZERO_COMPONENT for v in basis))
        marg = float(s[order[r - 1]] / s[order[0]]) if r else None
        return r, basis, cols, gflags, marg
