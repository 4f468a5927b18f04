"""The vectorised Taylor series over F_p (obsanalysis.symbolic.fastseries) against the
general evaluator of obsanalysis.symbolic.taylor, and the block-incremental echelon form
against the plain one. Timings are the benchmark's (benchmarks/bench_sijl.py), not here."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from obsanalysis.models import load_model
from obsanalysis.symbolic import fastseries as fs
from obsanalysis.symbolic import identifiability as I
from obsanalysis.symbolic import rowspace as rs
from obsanalysis.symbolic import taylor as T
from obsanalysis.symbolic.derivation import derive
from obsanalysis.symbolic.points import draw_point

ROOT = Path(__file__).resolve().parents[1]
RATIONAL = ["tests/models_published/siwr.toml", "tests/models_published/goodwin.toml",
            "tests/models_published/llw1987.toml", "benchmarks/sijl/Pharm.toml",
            "benchmarks/sijl/NFkB.toml", "benchmarks/sijl/Lincomp1.toml"]


def test_modular_products_are_exact():
    rng = np.random.default_rng(3)
    A = rng.integers(0, T.P, size=(4, 7), dtype=np.uint64)
    B = rng.integers(0, T.P, size=(7, 5), dtype=np.uint64)
    got = fs.matmul_mod(fs._limbs(A), fs._limbs(B))
    want = [[sum(int(A[i, k]) * int(B[k, j]) for k in range(7)) % T.P for j in range(5)]
            for i in range(4)]
    assert got.tolist() == want
    x, y = A[0], B[:, 0][:7]
    assert fs.mul_mod(x, y).tolist() == [int(a) * int(b) % T.P for a, b in zip(x, y)]


@pytest.mark.parametrize("path", RATIONAL)
@pytest.mark.parametrize("varying", [False, True])
def test_the_fast_series_equal_the_general_evaluator(path, varying):
    m = load_model(str(ROOT / path))
    aug = I.augment(m, "all" if m.parameters else None, 6)
    f, h = aug.numeric_f_h()
    assert fs.admissible([*f, *h])
    fld = T.ModP()
    pt = draw_point(fld, aug.variables, aug.model.inputs, 6, np.random.default_rng(5))
    slow = T.observability_blocks(aug.variables, f, h, aug.model.inputs, fld,
                                  np.random.default_rng(0), 6, atom_seed=pt.atom_seed,
                                  input_orders=varying and bool(m.inputs), point=pt.values,
                                  point_in_field=True)
    src = I.NumericSource(aug, varying and bool(m.inputs), I.Budget(None))
    fast, _ = src.blocks(pt, fld, 6)
    assert [[[int(v) % T.P for v in r] for r in b] for b in slow.blocks] == fast
    # resumed: the order raised on the same point extends, with the same rows
    more, _ = src.blocks(pt, fld, 8)
    assert more[:7] == fast


def test_functions_take_the_general_evaluator():
    x = sp.Symbol("x", real=True)
    assert not fs.admissible([sp.sin(x)]) and not fs.admissible([sp.sqrt(x)])
    assert fs.admissible([x ** -2 + sp.Rational(1, 3) * x])


def test_the_echelon_form_is_the_plain_one(monkeypatch):
    rnd = random.Random(2)
    P = T.P
    for m, n, r in [(40, 30, 20), (70, 90, 60), (25, 200, 5)]:
        A = [[rnd.randrange(P) for _ in range(r)] for _ in range(m)]
        B = [[rnd.randrange(P) for _ in range(n)] for _ in range(r)]
        M = [[sum(a * B[k][j] for k, a in enumerate(A[i])) % P for j in range(n)]
             for i in range(m)]
        fast = rs.rref_fast(M, n)
        monkeypatch.setattr(rs, "FAST_MIN_ENTRIES", 10**12)
        assert fast == rs._rref_modp(M, n)
        monkeypatch.undo()
        ech = rs.Echelon(n)
        for i in range(0, m, 7):
            ech.add(M[i:i + 7])
        E, piv = ech.as_lists()
        assert len(piv) == r and rs.rank_profile([[row] for row in M], n, True)[-1] == r
        # every row of M is a combination of the basis: adding it changes nothing
        assert ech.add(M[:3]) == r


def test_a_cyclic_chain_needs_order_n_minus_1():
    """The benchmark's chain x_i' = x_(i+1) - x_i^2/10, y = x_0, here with 40 states."""
    from benchmarks.bench_sijl import chain_model

    d = derive(chain_model(40), order="auto", method="numeric", max_order=40)
    assert (d.structure.rank, d.structure.order) == (40, 39)
