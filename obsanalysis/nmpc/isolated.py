"""An ``nlpsol`` solver run in a child process, so a solve that never returns can be stopped.

A call into a solver's C code cannot be interrupted from Python. FATROP 1.1.8's inertia
correction loop (``compute_search_dir``) has no iteration limit: when the Hessian or the
constraint Jacobian holds a NaN it raises the regularisation forever, and the whole closed
loop (and every run queued behind it) hangs. :class:`IsolatedSolver` loads the same
compiled NLP library in a child Python process and waits for each answer with a time
limit; past it the child is killed, a new one is started, and :class:`SolverTimeout` is
raised so the caller can fall back to another solver and record it.

The protocol is private to this module: length-prefixed pickles over the child's stdin
and a duplicate of its stdout (the child points its own fd 1 at stderr, so whatever C code
prints cannot corrupt the stream). Only this module's own messages are unpickled.
"""

from __future__ import annotations

import os
import pickle
import select
import struct
import subprocess
import sys
import time

import numpy as np

STARTUP_TIMEOUT = 120.0
"""Seconds a new child may take to import CasADi and load the library (first solve)."""

_OUTPUTS = ("x", "f", "g", "lam_x", "lam_g")
_STATS = ("success", "return_status", "iter_count", "unified_return_status")


class SolverTimeout(RuntimeError):
    """The child did not answer in time (it was killed)."""


class SolverDied(RuntimeError):
    """The child went away before answering (killed from outside, crashed)."""


def _write(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(struct.pack("<Q", len(data)) + data)
    stream.flush()


def _read_exact(fd: int, n: int, deadline: float | None) -> bytes:
    chunks, got = [], 0
    while got < n:
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise SolverTimeout("no answer in time")
        chunk = os.read(fd, n - got)
        if not chunk:
            raise SolverDied("the solver process died")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _read(fd: int, deadline: float | None):
    (n,) = struct.unpack("<Q", _read_exact(fd, 8, deadline))
    return pickle.loads(_read_exact(fd, n, deadline))


class IsolatedSolver:
    """``casadi.nlpsol(name, plugin, library, opts)`` in a child process, with a time limit.

    Called like the CasADi solver (keyword arguments ``x0``, ``p``, bounds, multipliers;
    returns ``x``, ``f``, ``g``, ``lam_x``, ``lam_g`` as arrays), with :meth:`stats` giving
    ``success``, ``return_status`` and ``iter_count``.

    Parameters
    ----------
    name, plugin, library, opts
        As for ``casadi.nlpsol`` with a compiled NLP library (a path).
    timeout : float
        Seconds a solve may take; past it the child is killed and restarted and
        :class:`SolverTimeout` raised. Choose it far above any normal solve time, so
        that only a solve that would never return is cut (then the runs stay
        deterministic). A child that dies is restarted too, and :class:`SolverDied`
        raised.
    """

    def __init__(self, name: str, plugin: str, library, opts: dict, timeout: float):
        self.spec = (name, plugin, str(library), opts)
        self.timeout = float(timeout)
        self.restarts = 0
        self._stats: dict = {}
        self._proc = None
        self._fresh = True
        self._start()

    def _start(self) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "obsanalysis.nmpc.isolated"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, bufsize=0)
        self._fresh = True  # its first answer includes importing CasADi
        _write(self._proc.stdin, self.spec)

    def _kill(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc.stdin.close()
            self._proc.stdout.close()
            self._proc = None

    def restart(self) -> None:
        """Kill the child and start a new one (it loads the library in the background)."""
        self._kill()
        self.restarts += 1
        self._start()

    def __call__(self, **args) -> dict:
        args = {k: np.asarray(v, float) for k, v in args.items()}
        limit = self.timeout + (STARTUP_TIMEOUT if self._fresh else 0.0)
        try:
            _write(self._proc.stdin, args)
            reply = _read(self._proc.stdout.fileno(), time.monotonic() + limit)
        except SolverTimeout:
            self._fail(f"killed: no answer within {limit:g} s")
            raise SolverTimeout(self._stats["return_status"]) from None
        except (SolverDied, OSError):  # EOF on its stdout, or a broken pipe to its stdin
            self._fail("the solver process died")
            raise SolverDied(self._stats["return_status"]) from None
        self._fresh = False
        if isinstance(reply, str):  # the child caught an exception (CasADi's RuntimeError)
            self._stats = {"success": False, "iter_count": 0, "return_status": reply}
            raise RuntimeError(reply)
        out, self._stats = reply
        return out

    def _fail(self, status: str) -> None:
        self._stats = {"success": False, "iter_count": 0, "return_status": status}
        self.restart()

    def stats(self) -> dict:
        return self._stats

    def close(self) -> None:
        """Stop the child (it also exits by itself when this process goes away)."""
        self._kill()

    def __del__(self):
        try:
            self._kill()
        except Exception:  # interpreter shutdown: the child sees EOF and exits
            pass


def _serve() -> None:
    """The child: build the solver from the spec on stdin, then answer solves until EOF."""
    out = os.fdopen(os.dup(1), "wb", buffering=0)
    os.dup2(2, 1)  # C code printing to stdout must not corrupt the answers
    import casadi as ca

    fd = sys.stdin.fileno()
    try:
        name, plugin, library, opts = _read(fd, None)
    except SolverDied:  # EOF before the spec
        return
    solver = ca.nlpsol(name, plugin, library, opts)
    while True:
        try:
            args = _read(fd, None)
        except SolverDied:  # EOF: the parent closed the pipe or died
            return
        t0 = time.perf_counter()
        try:
            sol = solver(**args)
        except RuntimeError as e:
            _write(out, f"exception: {e}")
            continue
        st = {k: v for k, v in solver.stats().items() if k in _STATS}
        st["t_solve_s"] = time.perf_counter() - t0  # in the child, without the transfer
        _write(out, ({k: np.asarray(sol[k]).ravel() for k in _OUTPUTS}, st))


if __name__ == "__main__":
    _serve()
