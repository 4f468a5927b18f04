"""The compile cache: generated C compiled once into shared libraries, keyed and checked.

A library is keyed by a hash of its C source, the compiler flags, the CasADi version
(and, for ``-march=native``, the CPU), moved into place atomically and sealed with a
``.sha256`` sidecar (:func:`_seal`); a library whose sidecar does not match is rebuilt
(:func:`library_intact`), and so is one that fails to load (:func:`load`). The cache is
pruned to :data:`CACHE_CAP_BYTES`, oldest first, after each build.

A compile (a library not in the cache) is announced before it starts, in one line on
stderr naming what it is for (:func:`building`, e.g. the NMPC's model, metric, solver and
stages) and the libraries; its seconds are added to that :class:`CompileRecord`, which the
closed loop reports as ``compile_time_s``.

Processes (pool workers, two commands on one machine) share the cache: each library is
built under an exclusive ``fcntl`` lock of its own (:class:`_KeyLock`), taken before the
build and held until the library is in place and sealed. A process that finds a library
missing or unsealed takes its lock (waiting while another process builds it), looks
again, and builds it only if it is still missing: so a library is built once, and nobody
loads one that is half written. A killed builder's lock goes with its process; its
compiler, run under a guard that kills it when the builder exits however it dies
(:mod:`.ccguard`), wrote into a temporary directory only: no compiler is left running
and no library half written.
:data:`BUILDS` counts the libraries this process compiled (benchmarks and tests).
"""

from __future__ import annotations

import contextlib
import contextvars
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca

from ..diskcache import user_cache_root

CACHE_CAP_BYTES = 2 * 1024**3
"""Size above which the oldest libraries are removed (``OBSANALYSIS_CACHE_CAP``, bytes)."""

CACHE_CAP_MIN = 64 * 1024**2
"""The smallest ``OBSANALYSIS_CACHE_CAP`` accepted (64 MiB: the fish's libraries)."""


def cache_cap() -> int:
    """``$OBSANALYSIS_CACHE_CAP`` (a whole number of bytes, ``2147483648`` or ``2e9``, at
    least :data:`CACHE_CAP_MIN`), else :data:`CACHE_CAP_BYTES`; ConfigError naming the
    variable otherwise."""
    from ..errors import ConfigError

    text = os.environ.get("OBSANALYSIS_CACHE_CAP")
    if text is None or not text.strip():
        return CACHE_CAP_BYTES
    try:
        value = float(text)
        ok = value.is_integer() and value >= 0
    except ValueError:
        ok = False
    if not ok:
        shown = text if len(text) <= 40 else text[:37] + "..."
        raise ConfigError(f"OBSANALYSIS_CACHE_CAP must be a whole number of bytes (e.g. "
                          f"2e9), not {shown!r}")
    if value < CACHE_CAP_MIN:
        raise ConfigError(f"OBSANALYSIS_CACHE_CAP must be at least {CACHE_CAP_MIN} bytes "
                          f"(64 MiB), not {text.strip()}")
    return int(value)


def cache_dir() -> Path:
    """Compiled NLPs: ``$OBSANALYSIS_CACHE/nmpc``, else ``~/.cache/obsanalysis/nmpc``."""
    return user_cache_root() / "nmpc"


@dataclass
class CompileRecord:
    """What the compiles inside one :func:`building` are for, and what they cost."""

    what: str
    seconds: float = 0.0  # spent compiling libraries that were not in the cache
    libraries: list = field(default_factory=list)  # their stems
    parent: CompileRecord | None = field(default=None, repr=False)


_BUILDING: contextvars.ContextVar = contextvars.ContextVar("obsanalysis_building",
                                                           default=None)


@contextmanager
def building(what: str):
    """Name what the compiles inside are for (``"auv_dvl O3: solver sqp, 20 stages"``);
    yields the :class:`CompileRecord` that totals their time (an enclosing record gets
    the time too)."""
    rec = CompileRecord(what, parent=_BUILDING.get())
    token = _BUILDING.set(rec)
    try:
        yield rec
    finally:
        _BUILDING.reset(token)


def notice(what: str, where: str, how: str = "") -> str:
    """The one line announcing a compile (also the study's, before its first runs)."""
    return (f"compiling {what} to C once ({where}){': ' + how if how else ''}; "
            f"later runs load them from the cache")


@contextmanager
def compiling(stems):
    """Announce the compile of the libraries ``stems`` on stderr before it starts and add
    its seconds to the current :func:`building` record (and the ones enclosing it)."""
    rec = _BUILDING.get()
    what = rec.what if rec is not None else "NMPC functions"
    print(notice(f"{what} [{', '.join(stems)}]", f"not in the cache {cache_dir()}"),
          file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        yield
    finally:
        dt = time.perf_counter() - t0
        while rec is not None:
            rec.seconds += dt
            rec.libraries.extend(stems)
            rec = rec.parent


def _cpu_signature() -> str:
    """The CPU model and instruction-set flags (Linux ``/proc/cpuinfo``), else the
    platform's description."""
    import platform

    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    wanted = ("model name", "flags", "Features", "CPU part")
    seen = [ln for ln in lines if ln.split(":")[0].strip() in wanted]
    return "\n".join(dict.fromkeys(seen)) or f"{platform.machine()} {platform.processor()}"


def _seal(so: Path) -> None:
    """Write ``so.sha256``, the checksum of a library just built (atomically)."""
    from ..results import atomic_write_text

    atomic_write_text(so.with_name(so.name + ".sha256"),
                      hashlib.sha256(so.read_bytes()).hexdigest() + "\n")


def library_intact(so: Path) -> bool:
    """Whether ``so`` is a library this cache built and nobody changed since.

    A truncated library makes ``dlopen`` succeed and the first call die of SIGBUS, and
    random bytes give a dlopen error: so a library is loaded only when the checksum
    written after its successful build (``so.sha256``) matches its bytes; otherwise it
    is rebuilt. The library is read (and hashed) once per build in a process.
    """
    try:
        want = so.with_name(so.name + ".sha256").read_text().strip()
        return hashlib.sha256(so.read_bytes()).hexdigest() == want
    except (OSError, UnicodeDecodeError):
        return False


def prune(cap: int | None = None, keep=()) -> list[Path]:
    """Remove the least recently used libraries (and sidecars) until the cache holds at
    most ``cap`` bytes (default :func:`cache_cap`), never those in ``keep`` (the ones a
    build just made, about to be loaded). Returns the removed libraries."""
    if cap is None:
        cap = cache_cap()
    keep = {Path(k) for k in keep}
    d = cache_dir()
    if not d.is_dir():
        return []
    libs = []
    for so in d.glob("*.so"):
        try:
            st = so.stat()
        except OSError:
            continue
        libs.append((max(st.st_atime, st.st_mtime), st.st_size, so))
    total = sum(size for _, size, _ in libs)
    removed = []
    for _, size, so in sorted(libs):
        if total <= cap:
            break
        if so in keep:
            continue
        for f in (so, so.with_name(so.name + ".sha256")):
            try:
                f.unlink()
            except OSError:
                pass
        total -= size
        removed.append(so)
    gone = {so.name for so in removed}
    for memo in (d / "recipes").glob("*") if gone else ():  # memos of removed libraries
        try:
            if memo.read_text(encoding="utf-8").strip() in gone:
                memo.unlink()
        except (OSError, UnicodeDecodeError):
            pass
    return removed


def compile_cached(sources, flags, link=()) -> dict | None:
    """C sources compiled to shared libraries in :func:`cache_dir`, cached by a hash.

    ``sources`` lists ``(stem, generate)`` pairs; ``generate(prefix)`` writes
    ``<prefix><stem>.c`` (``prefix`` a build directory ending in the path separator:
    :func:`generate_to`). A triple ``(stem, generate, recipe)`` also names what the C is
    generated from (``recipe``: bytes, see :func:`recalled`): when a library built from
    the same recipe is in the cache and intact, it is handed out without generating the C
    again (for the SQP loops, building the Function and generating its C is most of a
    set-up's time once the library exists). Nothing changes the process's working
    directory, so builds in other threads, and whatever they resolve against it, are
    undisturbed. Each library is keyed by a hash of its C, the flags (``flags`` before
    the source, ``link`` after it) and the CasADi version; missing ones are compiled in
    parallel, one job per core, moved into place atomically and sealed. Returns ``{stem:
    path}``, or ``None`` when there is no C compiler, the cache is not writable or a build
    fails. Flags naming ``native`` also key the library by this machine's CPU (a cache
    shared between machines must not hand one CPU's instructions to another).
    """
    cache_cap()  # a malformed OBSANALYSIS_CACHE_CAP is an error before any work
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        return None
    running, built = [], False
    try:
        d = cache_dir()
        d.mkdir(parents=True, exist_ok=True)
        _remove_stale_builds(d)
        with tempfile.TemporaryDirectory(dir=d, prefix="build-",
                                         ignore_cleanup_errors=True) as tmp:
            libs, todo = {}, []
            prefix = str(Path(tmp).resolve()) + os.sep
            memos = []  # (memo, stem) of the recipes to remember once built
            for stem, generate, *recipe in sources:
                cpu = _cpu_signature() if any("native" in f for f in flags) else ""
                memo = _memo(d, stem, recipe[0], flags, link, cpu) if recipe and \
                    recipe[0] is not None else None
                if memo is not None:
                    so = recalled(memo, stem)
                    if so is not None:
                        libs[stem] = so
                        continue
                    memos.append((memo, stem))
                generate(prefix)
                src = Path(tmp) / f"{stem}.c"
                key = hashlib.sha256(src.read_bytes() + repr(
                    (tuple(flags), tuple(link), ca.__version__, cpu)).encode())
                so = d / f"{stem}_{key.hexdigest()[:20]}.so"
                libs[stem] = so
                if not library_intact(so):
                    todo.append((src, so))
            jobs = max(1, os.cpu_count() or 1)
            announce = compiling([src.stem for src, _ in todo]) if todo else \
                contextlib.nullcontext()
            with announce, contextlib.ExitStack() as locks:
                try:
                    waiting = []  # (src, so) that another process is building
                    while todo or running or waiting:
                        while todo and len(running) < jobs:
                            src, so = todo.pop(0)
                            lock = _KeyLock(so)
                            if not lock.acquire(block=False):
                                waiting.append((src, so))
                                continue
                            locks.enter_context(lock)
                            if library_intact(so):  # built while we generated its C
                                lock.release()
                                continue
                            out = src.with_suffix(".so")
                            running.append((_start_compiler(
                                [cc, "-fPIC", "-shared", *flags, str(src), "-o", str(out),
                                 *link]), out, so, lock))
                        if not running:
                            if waiting:  # nothing of our own to build: wait for the others
                                src, so = waiting.pop(0)
                                lock = _KeyLock(so)
                                lock.acquire(block=True, timeout=LOCK_WAIT_S)
                                if library_intact(so):
                                    lock.release()
                                else:  # its builder failed or died: build it here
                                    lock.release()
                                    todo.append((src, so))
                            continue
                        proc, out, so, lock = running[0]
                        if proc.wait(timeout=600) != 0:
                            return None
                        proc.stdin.close()  # its guard has exited
                        running.pop(0)
                        os.replace(out, so)  # atomic: readers never see half a file
                        _seal(so)
                        lock.release()  # sealed: others may load it now
                        built = True
                        _count_build(so)
                finally:  # interrupted, failed or timed out: stop the others before the
                    _stop(running)  # temporary directory is removed (and the locks go)
        if built:
            prune(keep=libs.values())
        for memo, stem in memos:
            _remember(memo, libs[stem])
        USED.extend(so.name for so in libs.values())
        return libs
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return None
    finally:
        _stop(running)


def _sources_fingerprint() -> bytes:
    """A hash of this package's NMPC sources (``nmpc/**/*.py``): a recipe's memo holds only
    while the code that turns a recipe into C is the same."""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        h = hashlib.sha256()
        root = Path(__file__).resolve().parent
        for f in sorted(root.rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
        _FINGERPRINT = h.digest()
    return _FINGERPRINT


_FINGERPRINT: bytes | None = None


def _memo(d: Path, stem: str, recipe: bytes, flags, link, cpu: str) -> Path:
    digest = hashlib.sha256(recipe + repr((tuple(flags), tuple(link), ca.__version__, cpu))
                            .encode() + _sources_fingerprint()).hexdigest()[:24]
    return d / "recipes" / f"{stem}_{digest}"


def recalled(memo: Path, stem: str) -> Path | None:
    """The library a recipe's memo names, if it is in the cache and intact; else None.

    A memo is a one-line file named by a hash of the recipe (what the caller builds its
    Functions from: the NLP's serialisation, the options), the flags, the CasADi version,
    the CPU where the flags name ``native`` and the package's NMPC sources
    (:func:`_sources_fingerprint`); it holds the library's file name, which is itself keyed
    by the hash of its C. A memo that names anything else, or a library that is gone or
    damaged, is no memo: the C is generated and hashed as without one."""
    try:
        name = memo.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError):
        return None
    if not (name.startswith(f"{stem}_") and name.endswith(".so")) or "/" in name \
            or os.sep in name:
        return None
    so = memo.parent.parent / name
    return so if library_intact(so) else None


def _remember(memo: Path, so: Path) -> None:
    """Write a recipe's memo (best effort: an unwritable cache remembers nothing)."""
    from ..results import OutputError, atomic_write_text

    try:
        memo.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(memo, so.name + "\n")
    except (OSError, OutputError):
        pass


LOCK_WAIT_S = 1800
"""How long a process waits for another one's build of a library (the longest builds,
the fish's stage Hessians under load, take minutes) before it gives up on the cache."""

BUILDS: list[str] = []
"""The libraries this process compiled, in order (names; for benchmarks and tests)."""

USED: list[str] = []
"""Every library :func:`compile_cached` handed out in this process, in order (names):
what a build used (:func:`record_build`)."""


def _manifest(key: str) -> Path:
    digest = hashlib.sha256(repr((key, ca.__version__)).encode()).hexdigest()[:24]
    return cache_dir() / "builds" / f"{digest}.json"


def record_build(key: str, names) -> None:
    """Note that the build named ``key`` (a closed loop's build key with the package
    version) uses the libraries ``names`` (:data:`USED`); :func:`build_ready` reads it.
    Best effort: an unwritable cache records nothing."""
    import json

    from ..results import atomic_write_text

    try:
        path = _manifest(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(sorted(set(names))) + "\n")
    except OSError:
        pass


def build_ready(key: str) -> bool:
    """Whether the build named ``key`` was recorded (:func:`record_build`) and all its
    libraries are in the cache and intact: then it compiles nothing."""
    import json

    try:
        names = json.loads(_manifest(key).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    d = cache_dir()
    return isinstance(names, list) and all(library_intact(d / str(n)) for n in names)


def _count_build(so: Path) -> None:
    BUILDS.append(so.name)
    log = os.environ.get("OBSANALYSIS_BUILD_LOG")
    if log:  # one line per library built, appended (tests count builds across processes)
        with open(log, "a", encoding="utf-8") as f:
            f.write(f"{os.getpid()} {so.name}\n")


class _KeyLock:
    """An exclusive ``fcntl.flock`` on ``<library>.lock`` beside a library, removed on
    release.

    Removing a lock file while others wait on it is safe because a process that got the
    lock checks that the file it locked is still the one at the path (else it locks the
    new one): at most one process holds the lock of a key at a time. Without ``fcntl``
    (not POSIX) the lock is a no-op and concurrent builders rely on the atomic rename.
    """

    def __init__(self, so: Path):
        self.path = so.with_name(so.name + ".lock")
        self.fd: int | None = None

    def acquire(self, block: bool = True, timeout: float = LOCK_WAIT_S) -> bool:
        """Take the lock (``block``: waiting at most ``timeout`` s, then TimeoutError);
        False when not blocking and another process holds it."""
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return True
        import time

        deadline = time.monotonic() + timeout
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                if not block:
                    return False
                if time.monotonic() > deadline:
                    raise TimeoutError(f"waited {timeout:g} s for the build of "
                                       f"{self.path.stem}") from None
                time.sleep(0.05)
                continue
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:  # removed by its last holder meanwhile
                same = False
            if same:
                self.fd = fd
                return True
            os.close(fd)  # a stale file: lock the one at the path now

    def release(self) -> None:
        """Remove the lock file and drop the lock (idempotent)."""
        if self.fd is None:
            return
        try:
            os.unlink(self.path)
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


STALE_BUILD_S = 3600
"""A build directory older than this was left by a process that was killed (a build
waits at most 600 s for its compiler): removed by the next build."""


def _remove_stale_builds(d: Path) -> None:
    import time

    now = time.time()
    for p in [*d.glob("build-*"), *d.glob("tmp*")]:  # tmp*: before the prefix
        try:
            if p.is_dir() and now - p.stat().st_mtime > STALE_BUILD_S:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass


GUARD = Path(__file__).with_name("ccguard.py")
"""The compiler's guard (:mod:`obsanalysis.nmpc.ccguard`), run as a script."""


def _start_compiler(argv: list[str]) -> subprocess.Popen:
    """Start ``argv`` under its guard, in a session of its own: the guard's stdin is a
    pipe that only this process holds, so when this process exits, killed or not, the
    guard kills the compiler's process group (no compiler outlives its builder);
    :func:`_stop` kills the same group on an interrupt or a failed sibling build."""
    # an embedded interpreter has no executable to run the guard: the compiler alone
    guarded = [sys.executable, "-I", str(GUARD), *argv] if sys.executable else argv
    return subprocess.Popen(guarded, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def _stop(running: list) -> None:
    """Kill each compiler's process group (the driver and what it started) and reap it."""
    import signal

    while running:
        proc = running.pop()[0]
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except OSError:  # already gone
            pass
        try:
            proc.wait(timeout=10)
        except subprocess.SubprocessError:  # pragma: no cover - SIGKILL is not ignored
            pass
        if proc.stdin is not None:
            proc.stdin.close()


def load(name: str, so: Path, rebuild) -> ca.Function | None:
    """``casadi.external(name, so)``; a library that fails to load is removed and built
    again once by ``rebuild() -> path or None``. ``None`` if that fails too."""
    for attempt in range(2):
        try:
            return ca.external(name, str(so))
        except RuntimeError:
            if attempt:
                return None
            for f in (so, so.with_name(so.name + ".sha256")):
                try:
                    f.unlink()
                except OSError:
                    pass
            so = rebuild()
            if so is None:
                return None
    return None


def generate_to(stem: str, functions, opts: dict | None = None):
    """A ``generate(prefix)`` for :func:`compile_cached`: ``functions`` (CasADi Functions)
    in one C file ``<prefix><stem>.c``, written through CasADi's code generator with a
    directory prefix (never the working directory)."""
    def generate(prefix: str) -> None:
        cg = ca.CodeGenerator(f"{stem}.c", dict(opts or {}))
        for fn in functions() if callable(functions) else functions:
            cg.add(fn)
        cg.generate(prefix)

    return generate


def nlp_dependencies(solver: ca.Function) -> list:
    """What ``solver.generate_dependencies`` writes, as Functions: the NLP's oracle and
    its derived functions (objective, constraints and their derivatives), in CasADi's
    order; :func:`generate_to` writes the same bytes without a working directory."""
    return [solver.oracle(), *(solver.get_function(n) for n in solver.get_function())]


def compiled_nlp(solver: ca.Function, flags=("-O1",)) -> Path | None:
    """The NLP functions of ``solver`` compiled to a shared library, cached by a hash.

    The C source CasADi generates for the NLP (objective, constraints and their
    derivatives) is hashed with the compiler flags and the CasADi version, so the library
    is rebuilt exactly when the model, metric, horizon, step or bounds structure change.
    Returns ``None`` (and the caller keeps the interpreted functions) when no C compiler
    is found, the cache is not writable or compilation fails: never a prerequisite.
    """
    libs = compile_cached([("nlp", generate_to("nlp", lambda: nlp_dependencies(solver)))],
                          flags)
    return None if libs is None else libs["nlp"]


def compiled_functions(functions, flags=("-O1",)) -> dict | None:
    """``functions`` (small CasADi Functions) compiled to C, one cached library each.

    Functions shared between NLPs (the dynamics of the O1 and the O2 problem) are built
    once. Returns ``{name: casadi.external}``, or ``None`` (the caller keeps the
    interpreted functions) when there is no C compiler or a build fails.
    """
    def sources():
        return [(fn.name(), generate_to(fn.name(), [fn])) for fn in functions]

    libs = compile_cached(sources(), flags)
    if libs is None:
        return None
    out = {}
    for name, so in libs.items():
        fn = load(name, so, lambda n=name: (compile_cached(sources(), flags) or {}).get(n))
        if fn is None:
            return None
        out[name] = fn
    return out
