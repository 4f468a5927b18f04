"""Where runs execute: serially, on a local process pool, or on a Dask distributed cluster.

The executor is given its worker: a picklable top-level function of one configuration
(the pipeline passes :func:`obsanalysis.runtime.closed_loop.simulate`), shipped by
reference to spawned pool processes and Dask workers; this module imports nothing that
runs. Workers only compute: each returns ``(summary, arrays)`` for one configuration and
the calling process writes the cache, so a cluster needs no shared file system. Solvers
run in processes, never threads (IPOPT with MUMPS is not thread-safe). A run is a pure
function of its configuration, so every executor gives identical numbers.
"""

from __future__ import annotations

import ast
import multiprocessing as mp
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

from ..errors import InputError
from ..settings import Settings

RETRIES = 1  # a run whose worker died is retried this many times
MAX_JOBS = 256  # local worker processes: each holds CasADi and its NLPs (about 130 MB)


def default_jobs() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def _serial(configs, worker: Callable) -> Iterator:
    for i, c in enumerate(configs):
        yield i, worker(c), None


def _watch_parent(parent: int, period: float = 1.0) -> None:
    """Pool-worker initializer: exit as soon as the parent process is gone.

    A parent killed with SIGKILL cannot shut its pool down; without this its workers
    (and, through them, multiprocessing's resource tracker) would live for ever.
    """
    import threading
    import time

    def watch():
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)

    threading.Thread(target=watch, name="obsanalysis-parent-watch", daemon=True).start()


def _pool(configs, jobs: int, worker: Callable) -> Iterator:
    """A spawn-context process pool; a pool broken by a dying worker is rebuilt and only
    the runs it lost are retried (up to :data:`RETRIES` times each). ``worker`` (a
    picklable top-level function of one config) is what each process runs."""
    from concurrent.futures.process import BrokenProcessPool

    check_main_guard(jobs)  # before any process starts
    ctx = mp.get_context("spawn")  # no forked CasADi/IPOPT state
    todo, attempts = list(range(len(configs))), dict.fromkeys(range(len(configs)), 0)
    while todo:
        lost = []
        with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx,
                                 initializer=_watch_parent, initargs=(os.getpid(),)) as ex:
            pending = {ex.submit(worker, configs[i]): i for i in todo}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    try:
                        yield i, fut.result(), None
                    except BrokenProcessPool as e:
                        if attempts[i] < RETRIES:
                            attempts[i] += 1
                            lost.append(i)
                        else:
                            yield i, None, f"worker died: {e}"
                    except Exception as e:  # noqa: BLE001 - recorded per run, the rest go on
                        yield i, None, f"{type(e).__name__}: {e}"
        todo = lost


HANDSHAKE_S = 5.0  # s: a scheduler that has not answered its identity call by then is refused
SCHEMES = ("tcp", "tls")


def _identity(address: str, timeout: float) -> dict:
    """The scheduler's answer to Dask's ``identity`` call, all within ``timeout`` seconds.

    ``distributed.Client(timeout=...)`` bounds the TCP connection only: a live port that
    is not a scheduler (an HTTP server, a listener that never answers) hangs its
    handshake for ever, and some answers make it allocate absurd buffers. This probe
    bounds the whole exchange and turns every failure into an exception.
    """
    import asyncio

    from distributed.comm import connect as comm_connect

    async def probe():
        comm = await comm_connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    return asyncio.run(asyncio.wait_for(probe(), timeout))


def connect(address: str, timeout: float = HANDSHAKE_S):
    """A Dask ``Client`` for ``address``, after a bounded handshake: anything that is not
    a reachable Dask scheduler is one :class:`InputError` within about ``timeout`` s."""
    text = str(address).strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    host, _, port = rest.rpartition(":")
    if scheme not in SCHEMES or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"scheduler {address!r} is not an address such as "
                         "tcp://HOST:8786", param="scheduler")
    address = f"{scheme}://{rest}"
    try:  # after the address is checked: a typo is reported without importing Dask
        from distributed import Client
    except ImportError:  # pragma: no cover - a core dependency
        raise InputError("scheduler needs the 'distributed' package",
                         param="scheduler") from None
    try:
        info = _identity(address, timeout)
    except TimeoutError:  # asyncio.TimeoutError is TimeoutError since Python 3.11
        raise InputError(f"cannot reach the Dask scheduler at {address}: no answer "
                         f"within {timeout:g} s") from None
    except OSError as e:
        raise InputError(f"cannot reach the Dask scheduler at {address}: "
                         f"{e.strerror or e}") from None
    except Exception as e:  # noqa: BLE001 - whatever a foreign server makes the comm raise
        raise InputError(f"cannot reach the Dask scheduler at {address}: what answers "
                         f"there is not a Dask scheduler ({type(e).__name__})") from None
    if not isinstance(info, dict) or info.get("type") != "Scheduler":
        raise InputError(f"cannot reach the Dask scheduler at {address}: what answers "
                         "there is not a Dask scheduler")
    try:
        return Client(address, timeout=f"{timeout:g}s", set_as_default=False)
    except Exception as e:  # noqa: BLE001 - it answered a moment ago; say what changed
        raise InputError(f"cannot connect to the Dask scheduler at {address}: "
                         f"{type(e).__name__}: {e}") from None


def _dask(configs, client, worker: Callable) -> Iterator:
    from distributed import as_completed

    configs = list(configs)
    futures = {client.submit(worker, c, pure=False, retries=RETRIES): i
               for i, c in enumerate(configs)}
    for fut in as_completed(list(futures)):
        i = futures[fut]
        try:
            yield i, fut.result(), None
        except Exception as e:  # noqa: BLE001 - recorded per run, the sweep goes on
            yield i, None, f"{type(e).__name__}: {e}"


def _is_main_test(test) -> bool:
    """Whether an ``if`` test is ``__name__ == "__main__"`` (either way round)."""
    if not (isinstance(test, ast.Compare) and len(test.ops) == 1
            and isinstance(test.ops[0], ast.Eq)):
        return False
    sides = [test.left, test.comparators[0]]
    return (any(isinstance(x, ast.Name) and x.id == "__name__" for x in sides)
            and any(isinstance(x, ast.Constant) and x.value == "__main__" for x in sides))


def unguarded_call(depth: int = 1) -> tuple[str, int] | None:
    """``(script, line)`` when this call comes from a top-level statement of the script
    being run (``__main__``) that is not inside an ``if __name__ == "__main__":`` block;
    None otherwise (a guarded call, an interactive session or notebook, ``python -m``
    of a package's ``__main__``, a script whose source cannot be read).

    Spawned worker processes import the script again as ``__mp_main__``: an unguarded
    call would run again in every worker. The script is parsed (:mod:`ast`), never run.
    """
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    spec = getattr(main, "__spec__", None)
    if main is None or not path or (spec is not None
                                    and str(spec.name).split(".")[-1] == "__main__"):
        return None
    frame = sys._getframe(depth)
    while frame is not None and not (frame.f_code.co_name == "<module>"
                                     and frame.f_globals is vars(main)):
        frame = frame.f_back
    if frame is None:
        return None
    line = frame.f_lineno
    try:
        guarded = is_guarded(Path(path).read_text(encoding="utf-8"), line)
    except (OSError, SyntaxError, ValueError):
        return None
    return None if guarded else (str(path), line)


def unimportable_main() -> str | None:
    """The ``__file__`` of the script being run when spawned workers cannot import it
    again (``python - < script.py`` gives ``<stdin>``), else None.

    A spawned worker re-runs ``__main__`` from its ``__file__`` when it has no module
    spec; a name that is no file makes every worker die before its first run.
    """
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if main is None or not path or getattr(main, "__spec__", None) is not None:
        return None
    return None if Path(path).is_file() else str(path)


def is_guarded(source: str, line: int) -> bool:
    """Whether line ``line`` of Python ``source`` lies in the body of an
    ``if __name__ == "__main__":`` block (the source is parsed, never run)."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.If) and _is_main_test(node.test) and any(
                stmt.lineno <= line <= (stmt.end_lineno or stmt.lineno) for stmt in node.body):
            return True
    return False


def check_main_guard(jobs) -> None:
    """Refuse local worker processes (``jobs`` > 1) started from an unguarded top-level
    statement of a script (:func:`unguarded_call`), in one line, before anything runs:
    each worker would import the script and run it again, and every run would fail."""
    n = default_jobs() if jobs is None else jobs
    if n <= 1:
        return
    unreadable = unimportable_main()
    if unreadable is not None:
        raise InputError(
            f"jobs: {n} worker processes cannot start from a script read from "
            f"{unreadable} (each worker imports the script again from its file, and there "
            "is none); run it from a file, with the call under 'if __name__ == "
            "\"__main__\":', or pass jobs=1", param="jobs")
    where = unguarded_call(2)
    if where is not None:
        raise InputError(
            f"jobs: {n} worker processes cannot start from {where[0]} line {where[1]}, a "
            "top-level statement outside an 'if __name__ == \"__main__\":' block (each "
            "worker imports the script again and would run it again); put the call under "
            "that block, or pass jobs=1", param="jobs")


def check_jobs(jobs) -> None:
    """Refuse a bad ``jobs`` before anything is created."""
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise InputError(f"jobs must be at least 1, not {jobs}", param="jobs")
    if jobs is not None and jobs > MAX_JOBS:
        raise InputError(f"jobs must be at most {MAX_JOBS} local processes, not {jobs} "
                         "(use scheduler for a cluster)", param=("jobs", "scheduler"))


def prepare(jobs=None, scheduler: str | None = None, client=None):
    """Validate the executor choice up front: ``jobs``, and a reachable scheduler.

    Returns the Dask client to use (``None`` for the local pool).
    """
    check_jobs(jobs)
    if client is None and scheduler:
        client = connect(scheduler)
    if client is None:
        check_main_guard(jobs)
    return client


def execute(configs: Iterable[Settings], *, worker: Callable, jobs: int | None = None,
            scheduler: str | None = None, client=None) -> Iterator:
    """Yield ``(index, worker(config) or None, error or None)`` as runs finish.

    ``worker`` is a picklable top-level function of one configuration returning
    ``(summary, arrays)`` (:func:`obsanalysis.runtime.closed_loop.simulate`).
    ``scheduler`` (an address) or ``client`` (a ``distributed.Client``) selects Dask;
    otherwise ``jobs`` local processes (1: in this process).
    """
    configs = list(configs)
    if not configs:
        return iter(())
    if client is None and scheduler:
        client = connect(scheduler)
    if client is not None:
        return _dask(configs, client, worker)
    check_jobs(jobs)
    jobs = default_jobs() if jobs is None else jobs
    if jobs == 1 or len(configs) == 1:
        return _serial(configs, worker)
    return _pool(configs, min(jobs, len(configs)), worker)


__all__ = ["execute", "prepare", "check_jobs", "check_main_guard", "connect", "default_jobs",
           "unguarded_call", "unimportable_main"]
