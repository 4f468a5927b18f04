"""Row spaces at a point: the exact split of unit rows agrees with the plain decomposition."""

import mpmath
import numpy as np
import pytest

from obsanalysis.symbolic import rowspace as rs
from obsanalysis.symbolic.taylor import P


def _matrix(rng, units, dense, ncols, rank_dense):
    """Unit rows at ``units`` (column, scale) and ``dense`` rows of rank ``rank_dense``."""
    rows = []
    for j, c in units:
        r = [mpmath.mpf(0)] * ncols
        r[j] = mpmath.mpf(c)
        rows.append(r)
    basis = rng.integers(-5, 6, size=(rank_dense, ncols))
    for _ in range(dense):
        coef = rng.integers(-3, 4, size=rank_dense)
        rows.append([mpmath.mpf(int(v)) for v in coef @ basis])
    return rows


def _plain(rows, ncols):
    """Rank and kernel by one SVD of the whole matrix (the method before the split)."""
    with mpmath.workdps(50):
        s, V = rs._svd(rows + [[0] * ncols] * max(0, ncols - len(rows)))
        r = rs._svd_rank(s, len(rows), ncols)
        order = sorted(range(len(s)), key=lambda i: -s[i])
        return r, [[V[i, j] for j in range(ncols)] for i in order[r:]]


@pytest.mark.parametrize("seed", range(6))
def test_split_units_matches_plain_svd(seed):
    rng = np.random.default_rng(seed)
    n = 7
    units = [(int(j), float(rng.uniform(0.5, 3))) for j in rng.choice(n, 3, replace=False)]
    rows = _matrix(rng, units, dense=4, ncols=n, rank_dense=2)
    rng.shuffle(rows)
    r0, k0 = _plain(rows, n)
    r1, k1, cols, _, _ = rs.analyse_rows(rows, n, False)
    assert r1 == r0 == rs.rank(rows, n, False)
    assert len(k1) == len(k0) == n - r1
    with mpmath.workdps(50):
        for v in k1:   # every split kernel vector is in the plain kernel: O v = 0
            assert max(abs(sum(a * b for a, b in zip(row, v))) for row in rows) < 1e-40
            assert all(v[j] == 0 for j, _ in units)
        # same column verdicts as the plain kernel
        plain_cols = [all(abs(v[j]) < rs.ZERO_COMPONENT for v in k0) for j in range(n)]
    assert cols == plain_cols


def test_cascading_units_and_empty_remainder():
    # row 2 becomes a unit row once row 1 eliminates column 0, then row 0 once row 2
    # eliminates column 2
    rows = [[0, 2, 3], [5, 0, 0], [4, 0, 7]]
    assert rs.split_units(rows, 3) == ([0, 2, 1], [], [])
    assert rs.rank(rows, 3, False) == 3
    rows = [[0, 2, 3, 1], [5, 0, 0, 0], [4, 0, 7, 0], [0, 1, 0, 1]]
    assert rs.split_units(rows, 4) == ([0, 2], [1, 3], [[2, 1], [1, 1]])
    r, basis, cols, gflags, margin = rs.analyse_rows([[1, 0], [0, 3]], 2, False, [[1, 1]])
    assert (r, basis, cols, gflags, margin) == (2, [], [True, True], [True], None)


def test_rank_deficient_with_units_gives_padded_kernel():
    rows = [[1, 0, 0], [0, 1, 1], [0, 2, 2]]
    r, basis, cols, gflags, _ = rs.analyse_rows(rows, 3, False, [[0, 1, 1], [0, 1, 0]])
    assert r == 2 and cols == [True, False, False] and gflags == [True, False]
    (v,) = basis
    assert v[0] == 0 and abs(v[1] + v[2]) < 1e-45
    # the exact field gives the same answers
    re, be, ce, ge, _ = rs.analyse_rows(rows, 3, True, [[0, 1, 1], [0, 1, 0]])
    assert (re, ce, ge) == (r, cols, gflags) and be == [[0, P - 1, 1]]
