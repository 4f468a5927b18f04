"""Hostile input and damaged state: every README promise under attack.

Each case asserts the exit code, a one-line message naming what is wrong, that nothing
was written where it should not be, and that it ends within a bound (a subprocess
timeout, not a timing assertion). Damaged caches must be recomputed, not used.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from obsanalysis import results
from obsanalysis.cli import main
from obsanalysis.errors import InputError
from obsanalysis.nmpc.watchdog import drive
from obsanalysis.report.cache import DiskCache
from obsanalysis.results import CorruptResult, read_run, write_run
from obsanalysis.settings import make_settings

SIM = ["simulate", "--model", "unicycle", "--target", "static", "--metric", "O1",
       "--alpha", "0.5"]


def cli(*argv, timeout=60, env=None, cwd=None):
    """Run the command line in a subprocess; returns (rc, stdout, stderr)."""
    p = subprocess.run([sys.executable, "-m", "obsanalysis", *argv], capture_output=True,
                       text=True, timeout=timeout, env={**os.environ, **(env or {})},
                       cwd=cwd)
    return p.returncode, p.stdout, p.stderr


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def refused(capsys, argv, match: str):
    """``main(argv)`` gives exit 2 and one line containing ``match``."""
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert match in one_line(err), err


# -- configuration values -------------------------------------------------------------

BAD_CONFIGS = [
    ("[scenario]\nx0 = [nan, 0, 0]", "x0[0] must be a finite number"),
    ("[scenario]\nx0 = [inf, 0, 0]", "x0[0] must be a finite number"),
    ("[scenario]\nx0 = [1e308, 0, 0]", "x0[0] must be at most"),
    ("[scenario]\ninitial_range = inf", "initial_range must be a finite number"),
    ("[scenario]\nstate_std = {psi = nan}", "state_std.psi must be a finite number"),
    ("[scenario]\nstate_std = {psi = 1e300}", "state_std.psi must be at most"),
    ("[nmpc]\nhorizon = 1e6", "horizon"),
    ("[simulation]\nplant_substeps = 100000000", "plant_substeps must be an integer"),
    ("[ekf]\npredict_substeps = 0", "predict_substeps must be an integer"),
    ("[nmpc]\nmax_iter = 1000000000", "max_iter must be an integer"),
    ("[scenario]\nx0_spread = inf", "x0_spread must be a finite number"),
    ("[simulation]\nduration = 1e9", "at most 200000 steps"),
    ("[nmpc]\ntol = nan", "tol must be a finite number"),
    ("[scenario]\nrange_std = 1e300", "range_std must be at most"),
    ("[ekf]\nprocess_std = -1.0", "process_std must be a non-negative number"),
    ("[scenario]\ntarget_speed = inf", "target_speed must be a finite number"),
    ("[nmpc]\nsolve_time_limit = 0", "solve_time_limit must be a positive number"),
    ("[scenario]\nseed = 99999999999999999", "seed must be an integer"),
    ("[scenario]\nmodel_options = {bogus = 1}", "bogus is not an option of model 'unicycle'"),
    ("[scenario]\nmodel_options = {range_output = 5}", "range_output"),
    ("[supervisor]\nz_min = 1", "model 'unicycle' has no supervisor"),
    ("[scenario]\nu0 = [nan, 0]", "u0[0] must be a finite number"),
    ("nonsense_key = 1", "unknown configuration key"),
    ("dt = 0.1", "write it under [simulation]"),
    ("divergence_window = 3", "write it as window = ... under [divergence]"),
    ("[nmpc]\nseed = 3", "[nmpc] has no key 'seed': it belongs under [scenario]"),
    ("[nmpc]\nbogus = 3", "[nmpc] has no key 'bogus'"),
    ("nmpc = 3", "[nmpc] must be a table"),
]


@pytest.mark.parametrize("text,match", BAD_CONFIGS, ids=[c[0] for c in BAD_CONFIGS])
def test_bad_config_values_are_refused(tmp_path, capsys, text, match):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text + "\n")
    out = tmp_path / "out"
    refused(capsys, [*SIM, "--config", str(cfg), "--out", str(out)], match)
    assert not out.exists()


def test_duration_on_the_command_line_is_bounded(tmp_path, capsys):
    refused(capsys, [*SIM, "--duration", "1e9", "--out", str(tmp_path / "o")],
            "at most 200000 steps")
    refused(capsys, [*SIM, "--duration", "nan", "--out", str(tmp_path / "o")], "duration")
    assert not (tmp_path / "o").exists()


def test_fish_parameter_options_are_checked(capsys, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[scenario]\nmodel_options = {parameters = {nope = 1.0}}\n')
    refused(capsys, ["simulate", "--model", "fish", "--target", "static", "--metric", "O1",
                     "--alpha", "0.5", "--config", str(cfg), "--out", str(tmp_path / "o")],
            "unknown parameter 'nope'")


# -- config and model files that are not small UTF-8 regular files --------------------

def test_non_utf8_config(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(b"range_std = 0.1\n# \xff\xfe\n")
    refused(capsys, [*SIM, "--config", str(cfg), "--out", str(tmp_path / "o")], "not UTF-8")


def test_directory_and_device_as_config(tmp_path, capsys):
    refused(capsys, [*SIM, "--config", str(tmp_path), "--out", str(tmp_path / "o")],
            "config file is a directory")
    refused(capsys, [*SIM, "--config", "/dev/zero", "--out", str(tmp_path / "o")],
            "not a regular file")


def test_fifo_as_config_does_not_block(tmp_path):
    fifo = tmp_path / "c.toml"
    os.mkfifo(fifo)
    rc, _, err = cli(*SIM, "--config", str(fifo), "--out", str(tmp_path / "o"), timeout=30)
    assert rc == 2 and "not a regular file" in one_line(err)


def test_huge_config_file(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("# padding\n" * 200_000)
    refused(capsys, [*SIM, "--config", str(cfg), "--out", str(tmp_path / "o")], "too large")


# -- outputs ---------------------------------------------------------------------------

@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs /proc")
def test_unwritable_out_found_before_any_work(tmp_path, capsys):
    refused(capsys, [*SIM, "--out", "/proc/x"], "not writable")
    out = tmp_path / "study"
    refused(capsys, ["study", "--tables", "I", "--quick", "--out", str(out),
                     "--cache", "/proc/x"], "not writable")
    assert not out.exists()  # --out was not created before --cache was refused


def test_empty_out_is_refused(tmp_path, capsys):
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        refused(capsys, [*SIM, "--out", ""], "must not be empty")
    finally:
        os.chdir(cwd)
    assert list(tmp_path.iterdir()) == []


def test_out_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("keep me")
    refused(capsys, [*SIM, "--out", str(f / "sub")], "is not a directory")
    assert f.read_text() == "keep me"


def test_disk_full_is_one_line_exit_2(tmp_path, monkeypatch):
    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(results.os, "replace", full)
    with pytest.raises(InputError, match="no space left on device for .*x.json"):
        results.atomic_write_text(tmp_path / "x.json", "{}")
    assert list(tmp_path.iterdir()) == []  # the temporary is gone too


def test_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        write_run(tmp_path / "r", _summary(), _arrays())
        for p in (tmp_path / "r").iterdir():
            assert p.stat().st_mode & 0o777 == 0o644, p
    finally:
        os.umask(old)


def test_study_seed_count_is_bounded(tmp_path, capsys):
    refused(capsys, ["study", "--tables", "I", "--seeds", "100000000", "--out",
                     str(tmp_path / "s")], "--seeds must be a positive integer of at most")
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("argv,match", [
    (["sweep", "--model", "unicycle", "--target", "static", "--metric", "O1",
      "--noise", "-0.1"], "--noise: -0.1 is outside [1e-09, inf]"),
    (["report", "--fronts", "--ranges", "0,3", "--format", "html"],
     "--ranges: 0 is outside [1e-09, inf]"),
    (["sweep", "--model", "unicycle", "--target", "static", "--metric", "O1",
      "--ranges", "1e308"], "initial_range must be at most"),
    (["sweep", "--model", "unicycle", "--target", "static", "--metric", "O1",
      "--alphas", "0:1:1000", "--seeds", "1000"], "at most 100000"),
])
def test_grid_errors_are_one_line(tmp_path, capsys, argv, match):
    refused(capsys, [*argv, "--out", str(tmp_path / "o")], match)
    assert not (tmp_path / "o").exists()


# -- strict JSON -----------------------------------------------------------------------

def _strict(text: str):
    def bad(name):
        raise AssertionError(f"non-JSON token {name}")

    return json.loads(text, parse_constant=bad)


def test_json_never_holds_nan(tmp_path):
    s = _summary()
    s["ekf"]["nees_max"] = float("inf")
    s["solver"]["median_ms"] = np.float64("nan")
    write_run(tmp_path / "r", s, _arrays())
    doc = _strict((tmp_path / "r" / "summary.json").read_text())
    assert doc["ekf"]["nees_max"] is None
    assert _strict(results.dumps({"a": [1.0, float("nan")], "b": np.inf})) == {
        "a": [1.0, None], "b": None}


# -- the run cache: tampered and damaged entries are recomputed -------------------------

def _summary() -> dict:
    c = make_settings(**{"model": "unicycle", "duration": 1.0})
    return {"schema_version": results.SCHEMA_VERSION, "package_version": "x",
            "key": c.key("x"), "config": c.to_dict(),
            "estimation_error": {"max": 0.2, "mean": 0.1, "final": 0.1},
            "estimation_error_by_state": {"x_r": {"max": 0.2, "mean": 0.1, "final": 0.1}},
            "tracking_error": {"min": 1.0, "mean": 2.0, "final": 1.5},
            "solver": {"name": "fatrop", "median_ms": 0.5, "p95_ms": 1.0, "failures": 0,
                       "retries": 0, "killed": 0, "mean_iterations": 5.0, "n_solves": 5},
            "ekf": {"diverged": False, "divergence_time": None, "inconsistent": False,
                    "inconsistency_time": None, "filter_failed": False, "nees_mean": 1.0,
                    "nees_max": 3.0, "nees_bound": 13.8, "fraction_above_bound": 0.0},
            "wall_time_s": 0.1}


def _arrays(n: int = 6) -> dict:
    return {"t": np.arange(n) * 0.2, "x_true": np.zeros((n, 3)), "x_est": np.zeros((n, 3)),
            "P": np.zeros((n, 3, 3)), "pos_est": np.zeros((n, 2)), "P_pos": np.zeros((n, 2, 2)),
            "y": np.zeros((n, 1)), "y_pred": np.zeros((n, 1)), "innovations": np.zeros((n, 1)),
            "u": np.zeros((n - 1, 2)), "target": np.zeros((n, 2)),
            "tracker": np.zeros((n, 2)), "est_error": np.zeros(n), "track_error": np.ones(n),
            "nees": np.ones(n)}


def _rehash(d: Path, edit) -> None:
    """Edit a summary and write it back with a valid content hash (a careful forger)."""
    s = json.loads((d / "summary.json").read_text())
    edit(s)
    s["content_hash"] = results._content_hash(s)
    (d / "summary.json").write_text(json.dumps(s))


def test_intact_run_reads_back(tmp_path):
    s = _summary()
    write_run(tmp_path / "r", s, _arrays())
    got, arrays = read_run(tmp_path / "r", s["key"])
    assert got["tracking_error"]["mean"] == 2.0 and len(arrays["t"]) == 6


@pytest.mark.parametrize("damage", [
    "edit_value", "drop_key_rehashed", "string_value_rehashed", "foreign_trajectory",
    "truncated_trajectory", "trajectory_missing_array", "summary_is_directory",
    "run_dir_is_file", "wrong_key", "not_json",
])
def test_damaged_cache_entry_is_refused(tmp_path, damage):
    d = tmp_path / "r"
    s = _summary()
    write_run(d, s, _arrays())
    key = s["key"]
    if damage == "edit_value":
        txt = (d / "summary.json").read_text().replace('"mean": 2.0', '"mean": 999')
        (d / "summary.json").write_text(txt)
    elif damage == "drop_key_rehashed":
        _rehash(d, lambda s: s.pop("estimation_error"))
    elif damage == "string_value_rehashed":
        _rehash(d, lambda s: s["tracking_error"].update(mean="2.0"))
    elif damage == "foreign_trajectory":
        write_run(tmp_path / "other", _summary(), {**_arrays(), "track_error": np.zeros(6)})
        (d / "trajectory.npz").write_bytes((tmp_path / "other" / "trajectory.npz").read_bytes())
    elif damage == "truncated_trajectory":
        data = (d / "trajectory.npz").read_bytes()
        (d / "trajectory.npz").write_bytes(data[: len(data) // 2])
    elif damage == "trajectory_missing_array":
        a = _arrays()
        del a["nees"]
        write_run(d, s, a)
    elif damage == "summary_is_directory":
        (d / "summary.json").unlink()
        (d / "summary.json").mkdir()
    elif damage == "run_dir_is_file":
        import shutil

        shutil.rmtree(d)
        d.write_text("x")
    elif damage == "wrong_key":
        key = "0" * 20
    elif damage == "not_json":
        (d / "summary.json").write_text("{not json")
    with pytest.raises(CorruptResult):
        read_run(d, key)


def test_study_recomputes_damaged_entries(tmp_path):
    """The study's cache: a tampered entry is recomputed, and a directory or file in the
    way of an entry is replaced, instead of crashing the study."""
    from obsanalysis.study.pipeline import execute_cached

    cache = tmp_path / "runs"
    configs = [make_settings(**{"model": "unicycle", "duration": 0.6, "alpha": a})
               for a in (0.3, 0.6, 0.9)]
    first = execute_cached(configs, cache, jobs=1, progress=False)
    assert first["computed"] == 3
    k0, k1, k2 = first["keys"]
    _rehash(cache / k0, lambda s: s.pop("estimation_error"))
    (cache / k1 / "summary.json").unlink()
    (cache / k1 / "summary.json").mkdir()
    import shutil

    shutil.rmtree(cache / k2)
    (cache / k2).write_text("not a run")
    again = execute_cached(configs, cache, jobs=1, progress=False)
    assert again["computed"] == 3 and again["hits"] == 0 and not again["failed"]
    assert len(again["corrupt"]) == 3
    for k in (k0, k1, k2):
        s, _ = read_run(cache / k, k)
        assert s["estimation_error"]["mean"] == first["records"][k]["summary"][
            "estimation_error"]["mean"]


def test_report_cache_rejects_truncated_and_edited_entries(tmp_path):
    c = DiskCache(tmp_path)
    c.put("figures", "k", "<svg>" + "x" * 100 + "</svg>", "svg")
    assert c.get("figures", "k", "svg").endswith("</svg>")
    p = tmp_path / "figures" / "k.svg"
    p.write_text(p.read_text()[:-20])  # truncated
    assert c.get("figures", "k", "svg") is None
    c.put_json("derivations", "d", {"generic_rank": 3})
    q = tmp_path / "derivations" / "d.json"
    q.write_text(q.read_text().replace('"generic_rank": 3', '"generic_rank": 99'))
    assert c.get_json("derivations", "d") is None


# -- the compile cache -----------------------------------------------------------------

@pytest.mark.slow  # end to end (a compile, a sweep, a render): the fast tier's time
def test_damaged_compiled_library_is_rebuilt(tmp_path):
    """A truncated library (SIGBUS when loaded) and random bytes (a dlopen error) are
    both rebuilt, and the run succeeds, each time."""
    from obsanalysis.nmpc import library_intact

    env = {"OBSANALYSIS_CACHE": str(tmp_path / "cache")}
    argv = [*SIM, "--duration", "0.6"]
    rc, _, err = cli(*argv, "--out", str(tmp_path / "a"), env=env, timeout=300)
    assert rc == 0, err
    libs = sorted((tmp_path / "cache" / "nmpc").glob("*.so"))
    assert libs and all(library_intact(so) for so in libs)
    for i, damage in enumerate(("truncate", "random")):
        for so in libs:
            data = so.read_bytes()
            so.write_bytes(data[: len(data) // 3] if damage == "truncate"
                           else os.urandom(len(data)))
            assert not library_intact(so)
        rc, _, err = cli(*argv, "--out", str(tmp_path / f"b{i}"), env=env, timeout=300)
        assert rc == 0, err
        assert all(library_intact(so) for so in libs)


# -- bounded solves --------------------------------------------------------------------

def test_watchdog_rescues_a_solve_that_never_returns():
    release = threading.Event()

    def steps():
        got = []
        for k in range(5):
            got.append((yield k))
        return got

    def solve(k):
        if k == 2:
            release.wait(30)  # "hangs" (GIL released, as CasADi does)
            return "late"
        return f"ok{k}"

    t0 = time.monotonic()
    got = drive(steps(), solve, lambda k: f"rescued{k}", limit=0.3, poll=0.02)
    assert got == ["ok0", "ok1", "rescued2", "ok3", "ok4"]
    assert time.monotonic() - t0 < 10
    release.set()


def test_watchdog_passes_errors_and_runs_inline_without_limit():
    def steps():
        yield 1
        raise ValueError("inside the loop")

    with pytest.raises(ValueError, match="inside the loop"):
        drive(steps(), lambda r: r, lambda r: r, limit=1.0)

    def two():
        a = yield 1
        return a

    assert drive(two(), lambda r: r + 1, None, limit=None) == 2


def test_a_hung_solver_in_the_closed_loop_goes_to_ipopt(monkeypatch):
    """A primary solver that blocks (as FATROP can) costs one step at the time limit;
    that step is solved by IPOPT and counted, and the run finishes."""
    from obsanalysis.runtime import closed_loop

    c = make_settings(**{"model": "unicycle", "duration": 1.0, "solve_time_limit": 0.5,
                     "solver": "fatrop"})
    run = closed_loop.resolve(c)
    rc = run.settings
    b = closed_loop.build(run)
    real, calls, release = b.nmpc.solver, [], threading.Event()

    class Hangs:
        def __call__(self, **kw):
            calls.append(1)
            if len(calls) == 2:
                release.wait(30)
            return real(**kw)

        def stats(self):
            return real.stats()

    monkeypatch.setattr(b.nmpc, "solver", Hangs())
    try:
        summary, arrays = closed_loop.simulate(c)
    finally:
        release.set()
    s = summary["solver"]
    assert s["killed"] == 1 and s["abandoned_threads"] == 1 and s["name"] == "ipopt"
    assert s["failures"] == 0 and np.all(arrays["solver_ok"])
    assert closed_loop._build_key(rc) not in closed_loop._BUILT  # rebuilt next time


def test_non_finite_start_is_not_given_to_the_solver():
    from obsanalysis.runtime import closed_loop

    c = make_settings(**{"model": "unicycle", "duration": 1.0})
    run = closed_loop.resolve(c)
    b = closed_loop.build(run)
    res = b.nmpc.solve(np.array([np.nan, 1.0, 0.0]), np.zeros(2), 0.5,
                       np.zeros((b.nmpc.np, b.nmpc.N)))
    assert not res.ok and "non-finite" in res.status and np.all(np.isfinite(res.u))


# -- the Dask scheduler address ---------------------------------------------------------

class _Server:
    """A loopback TCP server that is not a Dask scheduler."""

    def __init__(self, mode: str):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self.mode, self.conns = mode, []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)
            if self.mode == "http":
                conn.sendall(b"HTTP/1.0 200 OK\r\nContent-Length: 2\r\n\r\nhi")


@pytest.mark.slow  # a 5 s handshake time-out, or worker processes killed and awaited
@pytest.mark.parametrize("mode", ["http", "silent"])
def test_scheduler_that_is_not_dask_fails_fast(tmp_path, mode):
    srv = _Server(mode)
    out = tmp_path / "o"
    t0 = time.monotonic()
    rc, _, err = cli("study", "--tables", "I", "--quick", "--out", str(out), "--scheduler",
                     f"tcp://127.0.0.1:{srv.port}", timeout=60)
    assert rc == 2
    line = one_line(err)
    assert f"127.0.0.1:{srv.port}" in line
    assert time.monotonic() - t0 < 40  # a subprocess bound, not a benchmark
    assert not out.exists()


@pytest.mark.parametrize("address,match", [
    ("garbage://x", "not an address such as"),
    ("tcp://127.0.0.1", "not an address such as"),
    ("tcp://127.0.0.1:99999", "not an address such as"),
])
def test_malformed_scheduler_address(tmp_path, address, match):
    rc, _, err = cli("study", "--tables", "I", "--quick", "--out", str(tmp_path / "o"),
                     "--scheduler", address, timeout=60)
    assert rc == 2 and match in one_line(err)
    assert not (tmp_path / "o").exists()


# -- processes and temporaries left behind ----------------------------------------------

def _children(pid: int) -> list[int]:
    out = []
    for st in Path("/proc").glob("[0-9]*/status"):
        try:
            text = st.read_text()
        except OSError:
            continue
        for line in text.splitlines():
            if line.startswith("PPid:") and int(line.split()[1]) == pid:
                out.append(int(st.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split()[2]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow  # a 5 s handshake time-out, or worker processes killed and awaited
@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs /proc")
def test_pool_workers_exit_when_the_study_is_killed(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "obsanalysis", "study", "--tables", "I",
                          "--quick", "--jobs", "2", "--out", str(tmp_path / "s")],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        kids = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(kids) < 2:
            time.sleep(0.5)
            kids = _children(p.pid)
        assert kids, "the study started no worker processes"
        time.sleep(3)  # let the workers import and start their watch
        kids = _children(p.pid)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(_alive(k) for k in kids):
        time.sleep(0.5)
    assert not any(_alive(k) for k in kids), kids


def test_stale_report_temporaries_are_removed(tmp_path):
    from obsanalysis.report.render import _remove_stale_temporaries, _temp_prefix

    dead = tmp_path / ".report.999999999.abc.html"
    dead.write_text("x")
    live = tmp_path / f"{_temp_prefix('report')}def.pdf"
    live.write_text("y")
    old = tmp_path / ".report.zz_old.html"
    old.write_text("z")
    os.utime(old, (time.time() - 2 * 86400,) * 2)
    keep = tmp_path / "report.html"
    keep.write_text("the report")
    _remove_stale_temporaries(tmp_path, "report")
    assert not dead.exists() and not old.exists()
    assert live.exists() and keep.read_text() == "the report"


def test_deeply_nested_config(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    refused(capsys, [*SIM, "--config", str(cfg), "--out", str(tmp_path / "o")],
            "nests arrays or tables too deeply")


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    sys.path.insert(0, str(Path(__file__).parent))
    from report_fixture import make_study

    root = tmp_path_factory.mktemp("study")
    make_study(root, tables=("I",))
    return root


def test_report_target_that_is_a_directory(tmp_path, small_study):
    from obsanalysis.report.render import render_report

    (tmp_path / "report.html").mkdir()
    with pytest.raises(InputError, match="report.html is a directory"):
        render_report(small_study, tmp_path, formats=("html",))
    assert (tmp_path / "report.html").is_dir()


def test_report_on_a_full_disk_is_one_line(tmp_path, small_study, monkeypatch):
    from obsanalysis.report import render

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(render.os, "replace", full)
    with pytest.raises(InputError, match="no space left on device"):
        render.render_report(small_study, tmp_path, formats=("html",))
    assert [p.name for p in tmp_path.iterdir()] in ([], ["report-cache"])


def test_simulate_into_a_run_dir_whose_summary_is_a_directory(tmp_path, capsys):
    (tmp_path / "o" / "summary.json").mkdir(parents=True)
    refused(capsys, [*SIM, "--duration", "1", "--out", str(tmp_path / "o")],
            "summary.json is a directory")
    assert (tmp_path / "o" / "summary.json").is_dir()


def test_study_with_bad_model_options_is_refused_before_running(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[simulation]\nduration = 1.0\n[scenario]\nmodel_options = {bogus = 1}\n")
    refused(capsys, ["study", "--tables", "I", "--config", str(cfg), "--out",
                     str(tmp_path / "s")], "bogus is not an option of model 'unicycle'")
    assert not (tmp_path / "s").exists()


def test_jobs_is_bounded(tmp_path, capsys):
    refused(capsys, ["study", "--tables", "I", "--jobs", "100000", "--out",
                     str(tmp_path / "s")], "--jobs must be at most 256")
    assert not (tmp_path / "s").exists()
