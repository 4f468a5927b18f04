"""Every NMPC solve bounded in time, at no cost per step.

FATROP 1.1.8 can loop for ever inside one solve (its inertia correction has no limit),
and a C call cannot be interrupted from Python. So the closed loop is a generator of
solve requests: :func:`drive` runs it in a worker thread while the calling thread only
watches the deadline of the solve in progress (it wakes every ``poll`` seconds; no
hand-off per step, so a step costs what it cost before). When a solve passes its
deadline, the watchdog abandons that thread (it is left to finish or spin on its own;
it can touch nothing any more), solves the pending step itself with ``rescue`` (IPOPT,
itself bounded by its iteration and wall-time limits) and resumes the loop in a new
worker thread. CasADi releases the GIL while a Function runs, so the watchdog runs
while a solver is stuck.

An abandoned thread keeps a core busy until it returns or the process ends; runs count
such steps (``killed``) so that this is never hidden.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Generator

POLL_S = 0.05


class Abandoned(Exception):
    """Raised in a worker thread whose solve was given up on: it must stop quietly."""


_START = object()


def drive(steps: Generator, solve: Callable, rescue: Callable, limit: float | None,
          poll: float = POLL_S):
    """Run ``steps`` to completion, each ``solve(request)`` bounded by ``limit`` seconds.

    Parameters
    ----------
    steps : generator
        Yields solve requests and receives their results; its return value is returned.
    solve : callable
        ``solve(request) -> result``; may block for ever. May raise :class:`Abandoned`
        once the watchdog has given up on it.
    rescue : callable
        ``rescue(request) -> result`` for a request whose solve passed ``limit``; runs in
        the calling thread and must be bounded by itself.
    limit : float or None
        Seconds per solve; ``None`` runs everything in this thread, unwatched.
    """
    if limit is None:
        try:
            req = next(steps)
            while True:
                req = steps.send(solve(req))
        except StopIteration as stop:
            return stop.value
    lock = threading.Lock()
    state = {"gen": 0, "armed": None, "done": False, "value": None, "error": None}

    def runner(gen: int, first):
        try:
            req = next(steps) if first is _START else steps.send(first)
            while True:
                with lock:
                    if state["gen"] != gen:
                        return
                    state["armed"] = (time.monotonic() + limit, req)
                try:
                    res = solve(req)
                except Abandoned:
                    return
                with lock:
                    if state["gen"] != gen:
                        return
                    state["armed"] = None
                req = steps.send(res)
        except StopIteration as stop:
            value, error = stop.value, None
        except BaseException as e:  # noqa: BLE001 - re-raised in the calling thread
            value, error = None, e
        with lock:
            if state["gen"] == gen:
                state["done"], state["value"], state["error"] = True, value, error

    def start(gen: int, first) -> threading.Thread:
        t = threading.Thread(target=runner, args=(gen, first), daemon=True,
                             name=f"obsanalysis-loop-{gen}")
        t.start()
        return t

    worker = start(0, _START)
    while True:
        worker.join(poll)
        with lock:
            if state["done"]:
                break
            armed = state["armed"]
            expired = armed is not None and time.monotonic() > armed[0]
            if expired:
                state["gen"] += 1
                state["armed"] = None
                gen = state["gen"]
        if expired:
            worker = start(gen, rescue(armed[1]))
        elif not worker.is_alive():  # pragma: no cover - a runner always reports
            raise RuntimeError("the closed-loop thread ended without a result")
    if state["error"] is not None:
        raise state["error"]
    return state["value"]


__all__ = ["Abandoned", "drive", "POLL_S"]
