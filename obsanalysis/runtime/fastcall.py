"""Numeric evaluation of a CasADi Function through its low-overhead buffer.

Calling a Function the ordinary way from Python converts every argument to a ``DM`` and
every result back, which for the EKF's 2-state predict costs many times its arithmetic.
:class:`FastFunction` writes the arguments into preallocated NumPy arrays that
``Function.buffer()`` reads in place and returns copies of its result arrays: the same
evaluation (bit for bit), without the conversions.

One instance per caller that owns it (a run's filter, a run's loop): the buffer is
state, so two threads must not share an instance.
"""

from __future__ import annotations

import casadi as ca
import numpy as np


class FastFunction:
    """``f(*args) -> tuple of ndarray`` for a Function ``f`` with dense inputs and outputs.

    Each result has the shape ``np.asarray`` gives the ``DM`` an ordinary call returns,
    ``(size1, size2)``; arguments are read column-major, as CasADi does. A Function with a
    sparse input or output is called the ordinary way (the buffer holds nonzeros only).

    Parameters
    ----------
    fn : casadi.Function
    """

    def __init__(self, fn: ca.Function):
        self.fn = fn
        n_in, n_out = fn.n_in(), fn.n_out()
        self._shapes = [(fn.size1_out(i), fn.size2_out(i)) for i in range(n_out)]
        dense = all(fn.sparsity_in(i).is_dense() for i in range(n_in)) and \
            all(fn.sparsity_out(i).is_dense() for i in range(n_out))
        self._buf = None
        if not dense:
            return
        self._in = [np.zeros(fn.nnz_in(i)) for i in range(n_in)]
        self._out = [np.zeros(fn.nnz_out(i)) for i in range(n_out)]
        self._buf, self._eval = fn.buffer()
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))

    def bind(self, *rest) -> None:
        """Hold the inputs after the first at ``rest`` for the :meth:`first` calls that
        follow (an iteration that changes only its unknowns writes only them)."""
        self._rest = rest
        if self._buf is not None:
            for a, v in zip(self._in[1:], rest, strict=True):
                a[:] = np.ravel(v, order="F")

    def first(self, x) -> tuple:
        """Evaluate with input 0 at ``x`` and the others as last :meth:`bind` set them."""
        if self._buf is None:
            return self(x, *self._rest)
        self._in[0][:] = np.ravel(x, order="F")
        self._eval()
        return tuple(o.reshape(s, order="F").copy() for o, s in zip(self._out, self._shapes))

    def __call__(self, *args) -> tuple:
        if self._buf is None:
            res = self.fn(*args)
            res = res if isinstance(res, (list, tuple)) else [res]
            return tuple(np.asarray(r, dtype=float) for r in res)
        for a, v in zip(self._in, args, strict=True):
            a[:] = np.ravel(v, order="F")
        self._eval()
        return tuple(o.reshape(s, order="F").copy() for o, s in zip(self._out, self._shapes))
