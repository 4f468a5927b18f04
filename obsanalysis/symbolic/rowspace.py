"""Row spaces of O at a point: rank, column deletion, membership of a gradient, kernel.

Over the exact field F_p (:class:`obsanalysis.symbolic.taylor.ModP`) by Gaussian elimination; over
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
the random point, see :mod:`obsanalysis.symbolic.observability`).

Over the reals, rows with a single nonzero entry (the unit rows of directly measured
states, common in models such as the fish with 17 outputs of 18 states) are eliminated
exactly before any singular value is computed (:func:`split_units`): such a row puts its
coordinate vector ``e_j`` in the row space, so column j can be zeroed in every other row
without changing the row space, and the rank is the number of such rows plus the rank of
what remains. The SVD then sees only the columns no unit row covers.
"""

from __future__ import annotations

import mpmath

from .precision import DPS, RANK_RTOL
from .taylor import P


def _rref_modp(rows, ncols):
    """Reduced row echelon form over F_p: (rows, pivot columns)."""
    if len(rows) > 16 and len(rows) * ncols > FAST_MIN_ENTRIES:
        return rref_fast(rows, ncols)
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


def split_units(rows, ncols: int):
    """``(unit columns, free columns, reduced rows)``: exact elimination of unit rows.

    Repeatedly takes a row with exactly one nonzero entry among the columns not yet
    eliminated: its coordinate vector ``e_j`` lies in the row space, so column j is zeroed
    in every other row (an elementary row operation that only touches column j) and the
    row is set aside. The remaining rows, restricted to the free columns, span a space
    whose dimension plus the number of unit columns is the rank of ``rows``; every kernel
    vector is zero in the unit columns. No arithmetic is done on any entry, so the split
    is exact in any field.
    """
    free = list(range(ncols))
    pending = [list(r) for r in rows]
    units = []
    changed = True
    while changed:
        changed = False
        keep = []
        for r in pending:
            nz = [j for j in free if r[j] != 0]
            if len(nz) == 1:
                units.append(nz[0])
                free.remove(nz[0])
                changed = True
            elif nz:
                keep.append(r)
        pending = keep
    return units, free, [[r[j] for j in free] for r in pending]


def _svd_rank(s, nrows: int, ncols: int) -> int:
    if not s or max(s) == 0:
        return 0
    tol = RANK_RTOL * max(nrows, ncols) * max(s)
    return sum(1 for v in s if v > tol)


def rank(rows, ncols: int, exact: bool) -> int:
    """Rank of the matrix ``rows`` (list of lists)."""
    if not rows or ncols == 0:
        return 0
    if exact:
        return len(_rref_modp(rows, ncols)[1])
    units, free, reduced = split_units(rows, ncols)
    if not reduced:
        return len(units)
    s, _ = _svd(reduced)
    return len(units) + _svd_rank(s, len(reduced), len(free))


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
    return _real_kernel(rows, ncols)[1]


def _real_kernel(rows, ncols: int):
    """``(rank, orthonormal kernel basis, margin)`` over the reals, unit rows split off
    first (:func:`split_units`); ``margin`` is the smallest kept singular value over the
    largest of the reduced, row-scaled matrix (None when no singular value decided)."""
    units, free, reduced = split_units(rows, ncols) if rows else ([], list(range(ncols)), [])
    nf = len(free)
    if nf == 0:
        return len(units), [], None
    s, V = _svd(reduced + [[0] * nf] * max(0, nf - len(reduced))) if reduced else ([], None)
    r = _svd_rank(s, len(reduced), nf)
    if r == 0:
        basis = [[mpmath.mpf(1) if j == i else mpmath.mpf(0) for j in range(nf)]
                 for i in range(nf)]
        margin = None
    else:
        # kernel = orthogonal complement of the row space: V rows beyond the rank
        order = sorted(range(len(s)), key=lambda i: -s[i])
        basis = [[V[i, j] for j in range(nf)] for i in order[r:]]
        margin = float(s[order[r - 1]] / s[order[0]])
    full = []
    for v in basis:
        w = [mpmath.mpf(0)] * ncols
        for j, c in zip(free, v):
            w[j] = c
        full.append(w)
    return len(units) + r, full, margin


def rational_reconstruction(a: int, bound: int = 2**30):
    """The fraction n/d with ``|n|, d <= bound`` congruent to ``a`` mod p, or None (Wang)."""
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
        r, basis, marg = _real_kernel(rows, ncols)
        cols = [all(abs(v[j]) < ZERO_COMPONENT for v in basis) for j in range(ncols)]
        gflags = []
        for g in grads:
            gn = mpmath.sqrt(sum(mpmath.mpf(x) ** 2 for x in g))
            gflags.append(gn == 0 or all(abs(sum(mpmath.mpf(a) * b for a, b in zip(g, v)))
                                         / gn < ZERO_COMPONENT for v in basis))
        return r, basis, cols, gflags, marg


# -- many rows over F_p: block-incremental elimination with exact matrix products ----------

FAST_MIN_ENTRIES = 4000   # matrices with more entries than this take rref_fast


class Echelon:
    """The reduced row echelon form over F_p of a growing set of rows.

    Rows are added a block at a time (:meth:`add`): the block is reduced against the basis
    in one product ``B - B[:, pivots] E`` (exact, :func:`.fastseries.matmul_mod`), its
    remaining rows are put in echelon form among themselves, and the basis is cleared in
    the new pivot columns by a second product. The form is the unique RREF of the row space,
    so ranks, pivots and kernels agree with :func:`_rref_modp`.
    """

    def __init__(self, ncols: int):
        import numpy as np

        self.n = ncols
        self.E = np.zeros((0, ncols), dtype=np.uint64)
        self.piv: list = []

    @property
    def rank(self) -> int:
        return len(self.piv)

    def add(self, rows) -> int:
        import numpy as np

        from . import fastseries as fs

        B = np.array([[int(v) % P for v in r] for r in rows], dtype=np.uint64).reshape(
            -1, self.n)
        if B.shape[0] == 0:
            return self.rank
        if self.piv:
            C = B[:, self.piv]
            B = fs.add_mod(B, fs.neg_mod(fs.matmul_mod(fs._limbs(C), fs._limbs(self.E))))
        new, npiv = _rref_modp([[int(v) for v in r] for r in B], self.n)
        if not npiv:
            return self.rank
        Nw = np.array(new, dtype=np.uint64)
        if self.piv:
            C = self.E[:, npiv]
            self.E = fs.add_mod(self.E, fs.neg_mod(fs.matmul_mod(fs._limbs(C),
                                                                 fs._limbs(Nw))))
        allrows = np.concatenate([self.E, Nw])
        allpiv = self.piv + npiv
        order = sorted(range(len(allpiv)), key=lambda i: allpiv[i])
        self.E = allrows[order]
        self.piv = [allpiv[i] for i in order]
        return self.rank

    def as_lists(self):
        return [[int(v) for v in r] for r in self.E], list(self.piv)


def rref_fast(rows, ncols: int, block: int = 16):
    """:func:`_rref_modp` by :class:`Echelon` (for large matrices)."""
    ech = Echelon(ncols)
    rows = list(rows)
    for i in range(0, len(rows), block):
        ech.add(rows[i:i + block])
        if ech.rank == ncols:
            break
    return ech.as_lists()


def rank_profile(blocks, ncols: int, exact: bool) -> list[int]:
    """Ranks of the prefixes ``blocks[0..k]`` for every k, by one incremental elimination
    over F_p (exact) or prefix by prefix (reals)."""
    if not exact:
        return [rank([r for b in blocks[:k + 1] for r in b], ncols, False)
                for k in range(len(blocks))]
    ech, out = Echelon(ncols), []
    for b in blocks:
        out.append(ech.add(b) if ech.rank < ncols else ech.rank)
    return out
