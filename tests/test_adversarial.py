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
from model_files import example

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
    s["ekf"]["nees_max"] = np.float64("inf")  # a number or null: written as null
    write_run(tmp_path / "r", s, _arrays())
    doc = _strict((tmp_path / "r" / "summary.json").read_text())
    assert doc["ekf"]["nees_max"] is None
    s["solver"]["median_ms"] = np.float64("nan")  # must be a number: refused, not written
    with pytest.raises(InputError, match="solver.median_ms"):
        write_run(tmp_path / "r2", s, _arrays())
    assert not (tmp_path / "r2").exists()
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
    elif damage == "trajectory_missing_array":  # forged: write_run refuses to write it
        a = _arrays()
        del a["nees"]
        data = results._npz_bytes(a)
        (d / "trajectory.npz").write_bytes(data)
        _rehash(d, lambda s: s["files"].update({"trajectory.npz": results.sha256(data)}))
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
    assert closed_loop._build_key(rc, run.plant) not in closed_loop._BUILT  # rebuilt next time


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
    with pytest.raises(InputError, match="no space left on device"):  # the HTML's write:
        render.render_report(small_study, tmp_path, formats=("html",), exports=False,
                             jobs=1)  # the exports would come after it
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


# -- hostile input, second round ------------------------------------------------------



def _rates(w_l, w_r):
    return [("w_l = [-3.0, 3.0]", f"w_l = {w_l}"), ("w_r = [-3.0, 3.0]", f"w_r = {w_r}")]


def test_asymmetric_rate_limits_are_applied_both_ways(tmp_path, capsys):
    path = example(tmp_path, edits=_rates("[-0.001, 3.0]", "[-3.0, 0.001]"))
    out = tmp_path / "run"
    assert main(["simulate", "--model", str(path), "--target", "static", "--metric", "O1",
                 "--alpha", "0.5", "--duration", "5", "--out", str(out)]) == 0
    z = np.load(out / "trajectory.npz")
    rate = np.diff(z["u"], axis=0) / 0.2
    assert rate[:, 0].min() >= -0.001 - 1e-9 and rate[:, 1].max() <= 0.001 + 1e-9, rate
    assert rate[:, 0].max() > 1.0 and rate[:, 1].min() >= -3.0 - 1e-9   # the rest is free


@pytest.mark.parametrize("w_l", ["[-0.2, -0.1]", "[0.1, 0.2]", "[0.0, 0.0]"])
def test_rate_limits_that_exclude_standing_still_name_the_key(tmp_path, capsys, w_l):
    path = example(tmp_path, edits=_rates(w_l, "[-3.0, 3.0]"))
    out = tmp_path / "run"
    rc = main(["simulate", "--model", str(path), "--target", "static", "--metric", "O1",
               "--alpha", "0.5", "--duration", "1", "--out", str(out)])
    err = one_line(capsys.readouterr().err)
    assert rc == 2 and "input_rate_limits.w_l" in err and "du_max" not in err, err
    assert not out.exists()


@pytest.mark.parametrize("solver", ["auto", "ipopt", "fatrop"])
def test_asymmetric_rate_limits_bind_every_solver_plan(tmp_path, solver):
    """The NLP itself has the asymmetric rate bounds (not only the clip of the loop):
    the whole plan of a successful solve keeps them."""
    from obsanalysis.runtime.closed_loop import build, resolve

    path = example(tmp_path, edits=_rates("[-0.001, 3.0]", "[-3.0, 0.001]"))
    run = resolve(make_settings({"nmpc": {"solver": solver}}, model=str(path),
                                target="static", metric="O1", alpha=0.5, seed=0))
    c = run.settings
    nm = build(run).nmpc
    p = np.repeat(np.asarray(nm.problem.mf.p_default, float)[:, None], c.N, axis=1)
    u_prev = np.array([1.0, 1.0])
    for x0 in ([5.0, 0.0, 0.0], [0.0, 5.0, 1.5]):   # w_l would fall at -3/s without them
        res = nm.solve(x0=np.array(x0), u_prev=u_prev, alpha=0.5, p_stage=p)
        assert res.ok, res.status
        rate = np.diff(np.vstack([u_prev, res.plan]), axis=0) / c.simulation.dt
        assert rate[:, 0].min() >= -0.001 - 1e-6 and rate[:, 1].max() <= 0.001 + 1e-6, rate
        assert rate[:, 0].max() <= 3.0 + 1e-6 and rate[:, 1].min() >= -3.0 - 1e-6, rate


def _sweep_json(**edits) -> dict:
    point = {"alpha": 0.5, "runs": 1, "missing": 0, "tracking_mean": 1.0,
             "tracking_ci95": [1.0, 1.0], "estimation_mean": 0.1,
             "estimation_ci95": [0.1, 0.1], "divergence_fraction": 0.0, "pareto": True,
             "objective": 1.1}
    d = {"schema_version": results.SCHEMA_VERSION, "model": "unicycle", "target": "static",
         "metric": "O1", "seeds": 1, "alphas": [0.5], "ranges": None, "noises": None,
         "points": [point], "best": dict(point), "weights": {"tracking": 1.0,
                                                            "estimation": 1.0},
         "divergence_map": [{"alpha": 0.5, "initial_range": None, "range_std": 0.1,
                             "runs": 1, "divergence_fraction": 0.0}]}
    for k, v in edits.items():
        if callable(v):
            v(d)
        else:
            d[k] = v
    return d


MALFORMED_SWEEPS = [
    ({"points": "x"}, "points: expected an array"),
    ({"points": [1, 2]}, "points[0]: expected a table"),
    ({"drop": lambda d: [p.pop("alpha") for p in d["points"]]}, "points[0]: no 'alpha' field"),
    ({"alpha": lambda d: d["points"][0].update(alpha="zz")}, "points[0].alpha: expected a "
                                                             "finite number"),
    ({"nan": lambda d: d["points"][0].update(tracking_mean=float("nan"))},
     "points[0].tracking_mean: expected a finite number"),
    ({"divergence_map": "x"}, "divergence_map: expected an array"),
    ({"weights": [1]}, "weights: expected a table"),
    ({"seeds": "x"}, "seeds: expected an integer"),
    ({"model": [1]}, "model: expected a string"),
    ({"ranges": "x"}, "ranges: expected an array"),
    ({"model_facts": {"states": 5}}, "model_facts.states: expected an array"),
]


@pytest.mark.parametrize("edits,match", MALFORMED_SWEEPS,
                         ids=[m for _, m in MALFORMED_SWEEPS])
def test_malformed_sweep_json_is_refused_before_anything_is_written(tmp_path, capsys, edits,
                                                                    match):
    sw = tmp_path / "sw"
    sw.mkdir()
    (sw / "sweep.json").write_text(json.dumps(_sweep_json(**edits)))
    out = tmp_path / "rep"
    rc = main(["report", "--sweeps", str(sw), "--out", str(out), "--format", "html"])
    err = one_line(capsys.readouterr().err)
    assert rc == 2 and "sweep.json: " + match in err, err
    assert not out.exists() and sorted(p.name for p in sw.iterdir()) == ["sweep.json"]
    from obsanalysis import api

    with pytest.raises(InputError, match=match.replace("[", r"\[").replace("]", r"\]")):
        api.render_report(None, out, formats=("html",), sweeps=[sw])
    assert not out.exists() and sorted(p.name for p in sw.iterdir()) == ["sweep.json"]


MALFORMED_STUDIES = [
    (lambda d: d["tables"][0].update(claims=5), "tables[0].claims: expected an array"),
    (lambda d: d.update(claims=5), "claims: expected an array"),
    (lambda d: d["tables"][0].update(alphas="x"), "tables[0].alphas: expected an array"),
    (lambda d: d["tables"][0].update(runs=5), "tables[0].runs: expected an array"),
    (lambda d: d["tables"][0].update(ours=5), "tables[0].ours: expected a table"),
    (lambda d: d.update(models=5), "models: expected a table"),
    (lambda d: d.update(seeds="x"), "seeds: expected an integer"),
    (lambda d: d["tables"][0]["claims"][0].update(robustness="x"),
     "tables[0].claims[0].robustness: expected a finite number"),
    (lambda d: d.update(tables=[{"id": "I"}]), "tables[0]: no 'model' field"),
    (lambda d: d["tables"][0]["claims"].append({"id": "C1", "text": "x"}),
     "no 'evidence' field"),
    (lambda d: d.update(claims=[{"id": "C1", "text": "x", "evidence": "y"}]),
     "claims[0]: no 'table' field"),
]


@pytest.mark.parametrize("edit,match", MALFORMED_STUDIES, ids=[m for _, m in MALFORMED_STUDIES])
def test_malformed_study_json_is_refused_before_anything_is_written(tmp_path, small_study,
                                                                    edit, match):
    import shutil

    from obsanalysis import api

    st = tmp_path / "st"
    shutil.copytree(small_study, st, ignore=shutil.ignore_patterns("report-cache"))
    d = json.loads((st / "study.json").read_text())
    edit(d)
    (st / "study.json").write_text(json.dumps(d))
    out = tmp_path / "rep"
    with pytest.raises(InputError, match=match.replace("[", r"\[").replace("]", r"\]")):
        api.render_report(st, out, formats=("html",))
    assert not out.exists() and not (st / "report-cache").exists()


@pytest.mark.parametrize("metric", ["O1", "O2", "O3"])
@pytest.mark.parametrize("nx", [3, 8])
def test_auto_with_solver_timeout_picks_the_isolated_solver(metric, nx):
    from obsanalysis.nmpc import presets

    assert presets.primary("auto", metric, nx, isolated=True) == list(presets.ISOLATED)
    assert presets.primary("auto", metric, nx, isolated=False)[0] == "sqp"


@pytest.mark.parametrize("model", ["unicycle", "file"])
def test_solver_timeout_with_auto_runs_on_small_models(tmp_path, capsys, model):
    spec = "unicycle" if model == "unicycle" else str(example(tmp_path))
    cfg = tmp_path / "c.toml"
    cfg.write_text('[nmpc]\nsolver = "auto"\nsolver_timeout = 5.0\n')
    out = tmp_path / "run"
    rc = main(["simulate", "--model", spec, "--target", "static", "--metric", "O1",
               "--alpha", "0.5", "--duration", "2", "--config", str(cfg), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["solver"]["name"] == "fatrop-stages"


@pytest.mark.parametrize("argv", [
    ["simulate", "--model", "unicycle", "--target", "static", "--metric", "O1",
     "--alpha", "0.5", "--out", "{tmp}/" + "a" * 300],
    ["simulate", "--model", "unicycle", "--target", "t" * 5000, "--metric", "O1",
     "--alpha", "0.5", "--out", "{tmp}/o"],
    ["sweep", "--model", "unicycle", "--target", "static", "--metric", "O1", "--alphas",
     "0:1:2", "--out", "{tmp}/" + "a" * 300],
    ["report", "--sweeps", "{tmp}/" + "a" * 300, "--out", "{tmp}/o"],
    ["study", "--tables", "I", "--cache", "{tmp}/" + "a" * 300, "--out", "{tmp}/o"],
])
def test_long_paths_and_values_are_one_short_line(tmp_path, capsys, argv):
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = one_line(capsys.readouterr().err)
    assert rc == 2 and len(err) < 400 and "internal error" not in err, err[:500]
    assert list(tmp_path.iterdir()) == []


EVIL_SVGS = [
    '<svg xmlns="http://www.w3.org/2000/svg"><script>alert(1)</script></svg>',
    '<svg xmlns="http://www.w3.org/2000/svg" onload="alert(1)"><path d="M0 0"/></svg>',
    '<svg xmlns="http://www.w3.org/2000/svg"><a href="javascript:alert(1)"><path/></a></svg>',
    '<svg xmlns="http://www.w3.org/2000/svg"><foreignObject><p>alert(1)</p></foreignObject>'
    '</svg>',
    '<svg xmlns="http://www.w3.org/2000/svg"><use href="http://evil.example/x.svg#alert(1)"/>'
    '</svg>',
    '<svg xmlns="http://www.w3.org/2000/svg"><style>@import url(http://evil/alert(1));</style>'
    '</svg>',
    '<svg xmlns="http://www.w3.org/2000/svg"><SCRIPT >alert(1)</SCRIPT></svg>',
]


def test_figure_cache_refuses_markup_the_math_cache_refuses(tmp_path, small_study):
    import base64
    import re
    import shutil

    from obsanalysis.report.figures import safe_svg
    from obsanalysis.report.render import render_report

    for evil in EVIL_SVGS:
        assert not safe_svg(evil), evil
    st = tmp_path / "st"
    shutil.copytree(small_study, st)
    render_report(st, tmp_path / "r1", formats=("html",), jobs=1)
    figs = sorted((st / "report-cache" / "figures").glob("*.svg"))
    assert figs and all(safe_svg(DiskCache(st / "report-cache").get("figures", f.stem, "svg"))
                        for f in figs)  # what matplotlib writes passes
    cache = DiskCache(st / "report-cache")
    for i, f in enumerate(figs):
        cache.put("figures", f.stem, EVIL_SVGS[i % len(EVIL_SVGS)], "svg")
    render_report(st, tmp_path / "r2", formats=("html",), jobs=1)
    exported = list((tmp_path / "r2" / "figures").glob("*.svg"))
    assert exported and not any("alert(" in p.read_text() for p in exported)
    html = (tmp_path / "r2" / "report.html").read_text()
    uris = re.findall(r"data:image/svg\+xml;base64,([A-Za-z0-9+/=]+)", html)
    assert uris and not any(b"alert(" in base64.b64decode(u) for u in uris)


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs /proc")
def test_interrupted_build_stops_the_compiler_and_leaves_no_temporary(tmp_path):
    """SIGINT while the C compiler runs: the compiler and its own children (cc1, as) are
    killed, the build's temporary directory is removed, no library is left."""
    marker = tmp_path / "pids"
    fake = tmp_path / "fakecc"
    fake.write_text('#!/bin/sh\nsleep 120 &\necho "$$ $!" > "$MARKER"\nwait\n')
    fake.chmod(0o755)
    cache = tmp_path / "cache"
    # Python's own SIGINT handler whatever this process inherited: a shell that starts
    # its tests in the background (job control off) hands them SIGINT ignored, and
    # Python keeps an inherited SIG_IGN (the child then never saw the interrupt)
    code = ("import signal\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "from obsanalysis.nmpc.cache import compile_cached\n"
            "compile_cached([('x', lambda d: open(d + 'x.c', 'w').write("
            "'int f(void){return 0;}'))], ('-O1',))\n")
    env = {**os.environ, "CC": str(fake), "MARKER": str(marker),
           "OBSANALYSIS_CACHE": str(cache), "PYTHONPATH": str(Path(__file__).parent.parent)}
    p = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (marker.exists() and marker.read_text()):
            time.sleep(0.1)
        pids = [int(x) for x in marker.read_text().split()]
        assert all(_alive(q) for q in pids)
        p.send_signal(signal.SIGINT)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(q) for q in pids):
        time.sleep(0.1)
    assert not any(_alive(q) for q in pids), pids
    assert list((cache / "nmpc").iterdir()) == []


def test_stale_build_directories_are_removed_by_the_next_build(tmp_path, monkeypatch):
    from obsanalysis.nmpc import cache as C

    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path))
    d = tmp_path / "nmpc"
    old, fresh = d / "build-old", d / "build-fresh"
    for p in (old, fresh):
        (p / "sub").mkdir(parents=True)
    past = time.time() - 2 * C.STALE_BUILD_S
    os.utime(old, (past, past))
    monkeypatch.setenv("CC", "/nonexistent-cc")
    monkeypatch.setattr(C.shutil, "which", lambda name: "/bin/false")
    C.compile_cached([("x", lambda d: Path(d, "x.c").write_text("int f(void){return 0;}"))],
                     ("-O1",))
    assert not old.exists() and fresh.exists()


@pytest.mark.parametrize("value,match", [
    ("abc", "OBSANALYSIS_CACHE_CAP must be a whole number of bytes"),
    ("-5", "OBSANALYSIS_CACHE_CAP must be a whole number of bytes"),
    ("1.5", "OBSANALYSIS_CACHE_CAP must be a whole number of bytes"),
    ("1", "OBSANALYSIS_CACHE_CAP must be at least"),
    ("nan", "OBSANALYSIS_CACHE_CAP must be a whole number of bytes"),
])
def test_cache_cap_is_checked_before_the_run(tmp_path, capsys, monkeypatch, value, match):
    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("OBSANALYSIS_CACHE_CAP", value)
    out = tmp_path / "o"
    refused(capsys, [*SIM, "--duration", "1", "--out", str(out)], match)
    assert not out.exists() and not (tmp_path / "cache").exists()


def test_prune_keeps_the_libraries_just_built(tmp_path, monkeypatch):
    from obsanalysis.nmpc import cache as C

    monkeypatch.setenv("OBSANALYSIS_CACHE", str(tmp_path))
    d = tmp_path / "nmpc"
    d.mkdir()
    libs = []
    for i in range(3):
        so = d / f"lib{i}.so"
        so.write_bytes(b"x" * 1000)
        os.utime(so, (i, i))
        libs.append(so)
    assert C.prune(cap=1, keep={libs[0]}) == [libs[1], libs[2]]
    assert libs[0].exists()
    monkeypatch.setenv("OBSANALYSIS_CACHE_CAP", "5e9")
    assert C.cache_cap() == 5 * 10**9


FILE_LIMITS = [
    (("range = 0.1", "range = 5000.0"), "noise.range"),
    (("compass = 0.02", "compass = 2000.0"), "noise.compass"),
    (("theta = 0.5\n", "theta = 0.5\n\n[initial_std]\nx_r = 5000.0\n"), "initial_std.x_r"),
    (("x_r = -5.0", "x_r = -2e6"), "initial_state.x_r"),
    (("w_l = [-2.0, 6.0]", "w_l = [-2e7, 6.0]"), "input_limits.w_l"),
    (("w_r = [-3.0, 3.0]", "w_r = [-3.0, 2e7]"), "input_rate_limits.w_r"),
]


@pytest.mark.parametrize("edit,key", FILE_LIMITS, ids=[k for _, k in FILE_LIMITS])
def test_model_file_limits_are_the_run_limits_and_name_the_file_key(tmp_path, capsys, edit,
                                                                     key):
    path = example(tmp_path, edits=[edit])
    out = tmp_path / "run"
    rc = main(["simulate", "--model", str(path), "--target", "static", "--metric", "O1",
               "--alpha", "0.5", "--duration", "1", "--out", str(out)])
    err = one_line(capsys.readouterr().err)
    assert rc == 2 and f"{key}:" in err, err
    assert not any(w in err for w in ("range_std", "state_std", "x0[", "u_min", "u_max",
                                      "du_max", "est_init_std")), err
    assert not out.exists()


@pytest.mark.parametrize("solver", ["auto", "ipopt", "fatrop"])
def test_a_failing_run_prints_its_one_error_line_only(tmp_path, solver):
    """A model that leaves the finite numbers: the NLP evaluations at NaN points are
    rejected quietly (no CasADi warning with a source path), then one error line."""
    path = example(tmp_path, edits=[("wheel_radius*(w_r - w_l)/track",
                                     "wheel_radius*(w_r - w_l)/track + 10*theta**3")])
    cfg = tmp_path / "c.toml"
    # auto: two stages, the same paths, and the SQP library of this new model compiles in
    # a quarter of the default horizon's time (FATROP's two-stage solves of this model run
    # to the 20 s limit: it keeps the default)
    horizon = "horizon = 0.4\n" if solver == "auto" else ""
    cfg.write_text(f'[nmpc]\nsolver = "{solver}"\n{horizon}')
    rc, out, err = cli("simulate", "--model", str(path), "--target", "static", "--metric",
                       "O1", "--alpha", "0.5", "--duration", "10", "--config", str(cfg),
                       "--out", str(tmp_path / "run"), timeout=300)
    # a first build announces its compile in one line of its own (nmpc.cache.building)
    err = "\n".join(ln for ln in err.splitlines() if not ln.startswith("compiling "))
    assert rc == 1 and "left the finite numbers" in one_line(err) and out == "", err
    assert not (tmp_path / "run").exists()


def test_numpy_warnings_do_not_precede_the_error_line(capsys, monkeypatch, tmp_path):
    from obsanalysis.errors import SolverError
    from obsanalysis.runtime import closed_loop

    def noisy(config):
        np.float64(1e308) * 10  # overflow: a RuntimeWarning with this file's path
        np.log(np.float64(-1.0))
        raise SolverError("the run failed")

    monkeypatch.setattr(closed_loop, "simulate", noisy)
    rc = main([*SIM, "--duration", "1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and one_line(err) == "error: the run failed", err


@pytest.mark.parametrize("kwargs,match", [
    ({"seed": 1.7}, "seed must be"),
    ({"seed": True}, "seed must be"),
    ({"seed": "3"}, "seed must be"),
    ({"alpha": "0.5"}, "alpha must be"),
    ({"alpha": True}, "alpha must be"),
    ({"alpha": float("nan")}, "alpha must be"),
    ({"duration": "5"}, "duration must be"),
    ({"duration": True}, "duration must be"),
])
def test_api_simulate_refuses_lenient_conversions(kwargs, match):
    from obsanalysis import api

    with pytest.raises(InputError, match=match):
        api.simulate("unicycle", **{"duration": 1.0, **kwargs})


def test_api_simulate_takes_numpy_integers_and_integral_values():
    from obsanalysis import api

    r = api.simulate("unicycle", seed=np.int64(2), alpha=np.float64(0.5), duration=1)
    assert r.summary["config"]["scenario"]["seed"] == 2


@pytest.mark.parametrize("kwargs,match", [
    ({"alphas": []}, "alphas: give at least one"),
    ({"alphas": ()}, "alphas: give at least one"),
    ({"alphas": [0.5, 0.5]}, "repeats a value"),
    ({"alphas": ["0.5"]}, "alphas: '0.5' is not a number"),
    ({"alphas": [True]}, "alphas: True is not a number"),
    ({"alphas": [1.5]}, "outside [0, 1]"),
    ({"alphas": 0.5}, "alphas must be"),
    ({"alphas": [0.5], "ranges": [-1.0]}, "ranges: -1 is outside"),
    ({"alphas": [0.5], "noises": ["x"]}, "noises: 'x' is not a number"),
    ({"alphas": [0.5], "seeds": 1.5}, "seeds"),
    ({"alphas": [0.5], "duration": "3"}, "duration must be"),
])
def test_api_sweep_refuses_empty_and_lenient_grids(tmp_path, kwargs, match):
    from obsanalysis import api

    out = tmp_path / "sw"
    kw = {"duration": 1.0, **kwargs}
    alphas = kw.pop("alphas")
    with pytest.raises(InputError, match=match.replace("[", r"\[").replace("]", r"\]")):
        api.run_sweep("unicycle", "static", "O1", alphas, out, **kw)
    assert not out.exists()


@pytest.fixture(scope="module")
def one_run():
    from obsanalysis import api

    return api.simulate("unicycle", duration=1.0)


def _edited(r, summary_edit=None, arrays_edit=None):
    import copy

    from obsanalysis.api import SimulationResult

    s, a = copy.deepcopy(r.summary), dict(r.trajectory)
    if summary_edit:
        summary_edit(s)
    if arrays_edit:
        arrays_edit(a)
    return SimulationResult(s, a)


@pytest.mark.parametrize("summary_edit,arrays_edit,match", [
    (lambda s: s["estimation_error"].update(max=float("nan")), None, "estimation_error.max"),
    (lambda s: s.pop("tracking_error"), None, "tracking_error is missing"),
    (lambda s: s.update(schema_version=99), None, "schema_version"),
    (lambda s: s["solver"].update(failures=1.5), None, "solver.failures"),
    (None, lambda a: a.pop("nees"), "arrays nees are missing"),
    (None, lambda a: a.update(est_error=a["est_error"][:-1]), "do not match t in length"),
    (None, lambda a: a.update(extra=np.array([object()], dtype=object)), "extra"),
])
def test_save_refuses_what_its_reader_would_refuse(tmp_path, one_run, summary_edit,
                                                   arrays_edit, match):
    r = _edited(one_run, summary_edit, arrays_edit)
    with pytest.raises(InputError, match=match):
        r.save(tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_saved_run_reads_back(tmp_path, one_run):
    from obsanalysis.api import SimulationResult

    d = one_run.save(tmp_path / "run")
    s, a = read_run(d)
    assert s["key"] == one_run.summary["key"] and set(a) == set(one_run.trajectory)
    SimulationResult(s, a).save(tmp_path / "again")  # a run read back saves again
    read_run(tmp_path / "again")


@pytest.mark.parametrize("text,match", [
    ("[nmpc]\nalpha = 1979-05-27", "alpha must be in [0, 1]"),
    ("[nmpc]\nalpha = 7.0", "alpha must be in [0, 1]"),
    ('[nmpc]\nmetric = "O9"', "unknown metric 'O9'"),
    ("[scenario]\ntarget = 5", "unknown target 5"),
    ('[scenario]\nmodel = "nope"', "unknown model 'nope'"),
    ("[simulation]\nduration = -1.0", "duration must be a positive number"),
    ('[scenario]\nseed = 1.5', "seed must be"),
])
def test_config_values_the_flags_override_are_still_checked(tmp_path, capsys, text, match):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text + "\n")
    for argv in ([*SIM, "--seed", "1", "--duration", "1"],
                 ["sweep", "--model", "unicycle", "--target", "static", "--metric", "O1",
                  "--alphas", "0.5", "--duration", "1"]):
        out = tmp_path / "out"
        rc = main([*argv, "--config", str(cfg), "--out", str(out)])
        err = one_line(capsys.readouterr().err)
        assert rc == 2 and match in err and "overrides" in err, err
        assert not out.exists()


def test_report_shows_claims_recomputed_from_the_runs(tmp_path):
    """A verdict or an interval edited in study.json (by hand, no run changed) is not what
    the report (Python API) shows: the claims are judged again on the runs."""
    import shutil

    from obsanalysis import api
    from obsanalysis.report.load import load_study, read_study
    from obsanalysis.study.tables import recheck

    sys.path.insert(0, str(Path(__file__).parent))
    from report_fixture import make_study

    st = tmp_path / "st"
    make_study(st, tables=("I",), seeds=3, missing=())
    judged = recheck(read_study(st), st)
    truth = {c["id"]: c["verdict"] for c in judged["tables"][0]["claims"]}
    ci = judged["tables"][0]["ensemble"]["ci95"]["tracking_error_mean"][0]
    raw = read_study(st)
    forged = {"holds": "does not hold", "does not hold": "holds",
              "within noise": "holds", "not judged": "holds"}
    raw["tables"][0]["claims"] = [dict(c, verdict=forged[c["verdict"]])
                                  for c in judged["tables"][0]["claims"]]
    raw["tables"][0]["ensemble"]["ci95"]["tracking_error_mean"][0] = [1e-160, 2e162]
    (st / "study.json").write_text(json.dumps(raw))
    again = recheck(read_study(st), st)
    assert {c["id"]: c["verdict"] for c in again["tables"][0]["claims"]} == truth
    assert again["tables"][0]["ensemble"]["ci95"]["tracking_error_mean"][0] == ci
    shown = load_study(st, again)
    assert {c["id"]: c["verdict"] for c in shown.claims} == truth
    # no derivations, no exports: neither shows a claim (the unicycle's symbolic derivation
    # cost most of this test)
    rep = api.render_report(st, tmp_path / "rep", formats=("html",), derivations=False,
                            exports=False, jobs=1)
    import re

    assert not re.search(r"\d{100}", rep.html.read_text())  # 2e162 prints in full
    shutil.rmtree(tmp_path / "rep")


@pytest.mark.parametrize("name", ["sweep.json", "study.json"])
def test_deeply_nested_results_file_is_one_line(tmp_path, capsys, name):
    from obsanalysis import api

    d = tmp_path / "d"
    d.mkdir()
    (d / name).write_text("[" * 100000 + "]" * 100000)
    out = tmp_path / "o"
    if name == "sweep.json":
        refused(capsys, ["report", "--sweeps", str(d), "--out", str(out)], "nest too deeply")
    else:
        with pytest.raises(InputError, match="nest too deeply"):
            api.render_report(d, out, formats=("html",))
    assert not out.exists()
