"""FastFunction: the buffer path gives what an ordinary Function call gives, bit for bit."""

from __future__ import annotations

import casadi as ca
import numpy as np

from obsanalysis.runtime.fastcall import FastFunction


def _ordinary(fn, *args):
    res = fn(*args)
    return [np.asarray(r, float) for r in (res if isinstance(res, (list, tuple)) else [res])]


def test_matrix_arguments_are_read_column_major_and_results_keep_their_shape():
    A, x = ca.SX.sym("A", 3, 2), ca.SX.sym("x", 2)
    fn = ca.Function("f", [A, x], [A @ x, A.T @ A, ca.sin(A)])
    fast = FastFunction(fn)
    rng = np.random.default_rng(0)
    for _ in range(3):  # the buffers are reused: every call must see its own arguments
        a, v = rng.normal(size=(3, 2)), rng.normal(size=2)
        got, want = fast(a, v), _ordinary(fn, a, v)
        assert [g.shape for g in got] == [(3, 1), (2, 2), (3, 2)]
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)


def test_results_are_copies_not_views_of_the_buffer():
    x = ca.SX.sym("x", 2)
    fast = FastFunction(ca.Function("g", [x], [2 * x]))
    (first,) = fast(np.array([1.0, 2.0]))
    fast(np.array([5.0, 6.0]))
    np.testing.assert_array_equal(first.ravel(), [2.0, 4.0])


def test_a_sparse_output_takes_the_ordinary_call():
    x = ca.SX.sym("x", 3)
    fn = ca.Function("d", [x], [ca.diag(x)])  # 3 nonzeros of a 3 x 3 matrix
    fast = FastFunction(fn)
    assert fast._buf is None
    (got,) = fast(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(got, np.diag([1.0, 2.0, 3.0]))


def test_the_filter_and_plant_of_a_run_agree_with_ordinary_calls():
    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.settings import make_settings

    run = resolve(make_settings(model="unicycle", target="static", metric="O1",
                                alpha=0.5))
    b = build(run)
    rng = np.random.default_rng(1)
    z, xo = rng.normal(size=2), rng.normal(size=len(b.ekf.other))
    L = rng.normal(size=(2, 2))
    P, Q = L @ L.T + np.eye(2), 1e-3 * np.eye(2)
    u, p = rng.normal(size=2), np.asarray(b.mf.p_default, float)
    for fn, args in ((b.ekf.predict, (z, P, xo, u, p, Q)),
                     (b.F_plant, (rng.normal(size=3), u, p))):
        for g, w in zip(FastFunction(fn)(*args), _ordinary(fn, *args)):
            np.testing.assert_array_equal(g, w)


def test_bound_inputs_then_first_equals_the_full_call():
    """``bind`` holds inputs 1.. while ``first`` changes input 0 (the MHE's iterations);
    a Function with a sparse output (called the ordinary way) keeps them too."""
    A, x, b = ca.SX.sym("A", 2, 2), ca.SX.sym("x", 2), ca.SX.sym("b", 2)
    fn = ca.Function("f", [x, A, b], [A @ x + b, ca.dot(x, x)])
    fast = FastFunction(fn)
    rng = np.random.default_rng(1)
    a, bb = rng.normal(size=(2, 2)), rng.normal(size=2)
    fast.bind(a, bb)
    for _ in range(3):
        v = rng.normal(size=2)
        for g, w in zip(fast.first(v), _ordinary(fn, v, a, bb)):
            np.testing.assert_array_equal(g, w)
    sparse = ca.Function("s", [x, A, b], [ca.sparsify(ca.vertcat(x[0], 0))])
    fs = FastFunction(sparse)
    fs.bind(a, bb)  # the ordinary path keeps the bound inputs itself
    np.testing.assert_array_equal(fs.first(np.array([3.0, 4.0]))[0].ravel(), [3.0, 0.0])
