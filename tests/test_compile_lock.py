"""The compile cache's lock: processes sharing an empty cache build each library once, and
a build killed half-way leaves no library behind (obsanalysis.nmpc.cache).

The fast tier keeps the two-process count and the lock's own semantics; the tests that
start more processes are in the slow tier."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
pytestmark = pytest.mark.skipif(shutil.which("gcc") is None or sys.platform == "win32",
                                reason="needs gcc and fcntl")

BUILD = ("from obsanalysis.nmpc.cache import compile_cached, library_intact\n"
         "libs = compile_cached([('x', lambda d: open(d + 'x.c', 'w').write("
         "'int f(void){return 42;}'))], ('-O1',))\n"
         "print('ok' if libs and library_intact(libs['x']) else 'none')\n")


def _slow_cc(tmp_path: Path, seconds: float) -> Path:
    """A C compiler that takes ``seconds`` longer than gcc (so two builds overlap)."""
    cc = tmp_path / "slowcc"
    cc.write_text(f'#!/bin/sh\nsleep {seconds}\nexec gcc "$@"\n')
    cc.chmod(0o755)
    return cc


def _env(tmp_path: Path, **extra) -> dict:
    return {**os.environ, "OBSANALYSIS_CACHE": str(tmp_path / "cache"),
            "PYTHONPATH": str(ROOT), **extra}


def test_two_processes_on_an_empty_cache_build_a_library_once(tmp_path):
    log = tmp_path / "builds.log"
    env = _env(tmp_path, CC=str(_slow_cc(tmp_path, 1.5)), OBSANALYSIS_BUILD_LOG=str(log))
    procs = [subprocess.Popen([sys.executable, "-c", BUILD], env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [o[0].strip() for o in outs] == ["ok", "ok"], outs
    lines = log.read_text().splitlines()
    assert len(lines) == 1, lines  # one compile between the two processes
    libs = list((tmp_path / "cache" / "nmpc").glob("*.so"))
    assert len(libs) == 1
    assert not list((tmp_path / "cache" / "nmpc").glob("*.lock"))  # removed on release


@pytest.mark.slow  # three Python processes with CasADi: 10-20 s on a loaded machine
def test_a_process_waits_for_a_build_in_progress_instead_of_loading_it(tmp_path):
    """The second process starts while the first one's compiler runs: it neither builds
    nor loads before the library is sealed."""
    from obsanalysis.nmpc import cache as C

    log = tmp_path / "builds.log"
    env = _env(tmp_path, CC=str(_slow_cc(tmp_path, 3)), OBSANALYSIS_BUILD_LOG=str(log))
    first = subprocess.Popen([sys.executable, "-c", BUILD], env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    d = tmp_path / "cache" / "nmpc"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(d.glob("*.lock")):
        time.sleep(0.05)
    assert list(d.glob("*.lock")), "the first build never took its lock"
    second = subprocess.run([sys.executable, "-c", BUILD], env=env, text=True,
                            capture_output=True, timeout=120)
    assert second.stdout.strip() == "ok", second.stderr
    assert first.communicate(timeout=120)[0].strip() == "ok"
    assert len(log.read_text().splitlines()) == 1
    so = next(d.glob("*.so"))
    assert C.library_intact(so)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow  # two Python processes with CasADi, for each signal
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_build_leaves_no_compiler_no_library_and_the_next_build_succeeds(
        tmp_path, sig):
    """SIGKILL or SIGTERM (neither runs any clean-up) while the compiler has written half
    its output: the compiler dies with its builder (nmpc/ccguard.py), no library is in the
    cache (the output is in the build's own directory), and the lock dies with the
    process."""
    marker = tmp_path / "pid"
    fake = tmp_path / "halfcc"
    # writes half a library to its -o argument, then hangs
    fake.write_text('#!/bin/sh\nwhile [ "$1" != "-o" ]; do shift; done\n'
                    'head -c 5000 /dev/urandom > "$2"\necho $$ > "$MARKER"\nexec sleep 120\n')
    fake.chmod(0o755)
    env = _env(tmp_path, CC=str(fake), MARKER=str(marker))
    p = subprocess.Popen([sys.executable, "-c", BUILD], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    cc_pid = 0
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (marker.exists() and marker.read_text()):
            time.sleep(0.05)
        cc_pid = int(marker.read_text())
        assert _alive(cc_pid)
        p.send_signal(sig)
        p.wait(timeout=30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and _alive(cc_pid):
            time.sleep(0.05)
        assert not _alive(cc_pid), "the compiler outlived its killed builder"
    finally:
        if p.poll() is None:
            p.kill()
        if cc_pid and _alive(cc_pid):
            os.kill(cc_pid, signal.SIGKILL)
    d = tmp_path / "cache" / "nmpc"
    assert not list(d.glob("*.so"))  # the half output never reached the cache
    log = tmp_path / "builds.log"
    again = subprocess.run([sys.executable, "-c", BUILD], text=True, capture_output=True,
                           timeout=120, env=_env(tmp_path, OBSANALYSIS_BUILD_LOG=str(log)))
    assert again.stdout.strip() == "ok", again.stderr  # the dead process's lock is gone
    assert len(log.read_text().splitlines()) == 1


def test_the_guard_returns_the_compilers_status(tmp_path):
    """The guard passes the compiler's exit status through (0, a failure, a signal) and,
    its stdin closed by a dead builder, kills the compiler's group."""
    from obsanalysis.nmpc.cache import GUARD

    def guard(*argv):  # its stdin held open, as the builder holds it
        g = subprocess.Popen([sys.executable, "-I", str(GUARD), *argv],
                             stdin=subprocess.PIPE, start_new_session=True)
        try:
            return g.wait(timeout=60)
        finally:
            g.stdin.close()

    assert guard("true") == 0 and guard("sh", "-c", "exit 3") == 3
    assert guard("sh", "-c", "kill -9 $$") == 1
    # stdin at end of file from the start: the builder is gone, the group is killed
    t0 = time.monotonic()
    g = subprocess.Popen([sys.executable, "-I", str(GUARD), "sleep", "60"],
                         stdin=subprocess.PIPE, start_new_session=True)
    g.stdin.close()
    assert g.wait(timeout=30) == -signal.SIGKILL and time.monotonic() - t0 < 30


def test_the_lock_is_exclusive_and_survives_removal_by_its_holder(tmp_path):
    from obsanalysis.nmpc.cache import _KeyLock

    so = tmp_path / "lib.so"
    a, b = _KeyLock(so), _KeyLock(so)
    assert a.acquire(block=False)
    assert not b.acquire(block=False)
    with pytest.raises(TimeoutError, match="waited"):
        b.acquire(block=True, timeout=0.2)
    a.release()
    assert not a.path.exists()
    assert b.acquire(block=False)
    b.release()
    a.release()  # idempotent


# ----------------------------------------------------------------------- recipe memos


def _source(calls: list, body: str = "int f(void){return 42;}"):
    def generate(prefix):
        calls.append(prefix)
        Path(prefix + "x.c").write_text(body)
    return generate


def test_a_recipe_built_before_is_handed_out_without_generating_its_c(tmp_path, monkeypatch):
    """The SQP's set-up builds its Function and generates its C only to find its library;
    with a recipe (what the C is generated from) the second time needs neither, and a
    different recipe, flags or NMPC sources never reuse the memo."""
    from obsanalysis.nmpc import cache

    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path / "cache"))
    calls = []
    first = cache.compile_cached([("x", _source(calls), b"recipe 1")], ("-O1",))
    assert len(calls) == 1 and cache.library_intact(first["x"])
    again = cache.compile_cached([("x", _source(calls), b"recipe 1")], ("-O1",))
    assert again == first and len(calls) == 1  # not generated again
    cache.compile_cached([("x", _source(calls), b"recipe 2")], ("-O1",))
    cache.compile_cached([("x", _source(calls), b"recipe 1")], ("-O0",))
    assert len(calls) == 3
    monkeypatch.setattr(cache, "_FINGERPRINT", b"other sources")
    cache.compile_cached([("x", _source(calls), b"recipe 1")], ("-O1",))
    assert len(calls) == 4


def test_a_memo_of_a_missing_or_damaged_library_or_naming_another_file_is_no_memo(
        tmp_path, monkeypatch):
    from obsanalysis.nmpc import cache

    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path / "cache"))
    calls = []
    so = cache.compile_cached([("x", _source(calls), b"r")], ("-O1",))["x"]
    so.write_bytes(so.read_bytes() + b"\0")  # damaged: its seal no longer matches
    again = cache.compile_cached([("x", _source(calls), b"r")], ("-O1",))["x"]
    assert len(calls) == 2 and again == so and cache.library_intact(so)  # built again
    (memo,) = (tmp_path / "cache" / "nmpc" / "recipes").iterdir()
    outside = tmp_path / "x_evil.so"
    outside.write_bytes(b"not a library")
    for name in ("../../x_evil.so", "y_1234.so", "x_1234.txt", ""):
        memo.write_text(name)
        assert cache.recalled(memo, "x") is None, name
        cache.compile_cached([("x", _source(calls), b"r")], ("-O1",))
    assert memo.read_text().strip() == so.name  # each time put right
    so.unlink()
    assert cache.compile_cached([("x", _source(calls), b"r")], ("-O1",))["x"] == so
    assert so.is_file() and len(calls) == 7
    assert cache.prune(cap=0) == [so] and not memo.exists()  # pruned with its library
