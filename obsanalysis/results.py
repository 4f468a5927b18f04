"""Run results on disk: ``summary.json`` + ``trajectory.npz``, written atomically, verified on read.

Each file is written to a temporary name in the target directory and moved into place
with ``os.replace``, the NPZ first and the summary last, so a directory with a
``summary.json`` always holds a complete run. The summary carries a SHA-256 of the NPZ
(``files``) and of itself (``content_hash``), and must fit :data:`SUMMARY_SCHEMA`: a run
that was edited, truncated, mixed with another run's arrays or written by an older
version is a :class:`CorruptResult`, which the caches treat as a miss and recompute.
Every JSON file is strict JSON: non-finite numbers become ``null``.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import math
import os
import shutil
import stat
import tempfile
from pathlib import Path

import numpy as np

from ._version import SCHEMA_VERSION
from .errors import InputError, ObsError

SUMMARY, TRAJECTORY = "summary.json", "trajectory.npz"
MAX_INPUT_BYTES = 1 << 20  # config and model files: 1 MiB is far beyond any real one


class CorruptResult(ObsError):
    """A results file that cannot be read back, fails its hash or has the wrong schema."""


class OlderSchema(CorruptResult):
    """A results file of an older schema version: complete, but lacking what this version
    records (the caches recompute it, the readers say what it lacks)."""


class OutputError(InputError):
    """An output that cannot be written (unwritable place, no space left): exit code 2."""


# -- inputs ----------------------------------------------------------------------------

def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "a socket" if stat.S_ISSOCK(mode) else "not a regular file"


def read_input_file(path, what: str, limit: int = MAX_INPUT_BYTES,
                    error: type[InputError] = InputError) -> str:
    """The UTF-8 text of a small regular file; ``error`` (one line naming ``what``) else.

    A FIFO, device or directory is refused before it is opened (reading one blocks or
    never ends), and so is a file larger than ``limit`` bytes.
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise error(f"{what} not found: {p}") from None
    except OSError as e:
        raise error(f"cannot read {what} {p}: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        if stat.S_ISDIR(st.st_mode):
            raise error(f"{what} is a directory: {p}")
        raise error(f"{what} {p} is {_kind(st.st_mode)}, not a regular file")
    if st.st_size > limit:
        raise error(f"{p}: {what} too large ({st.st_size} bytes, at most {limit})")
    try:
        with p.open("rb") as fh:
            data = fh.read(limit + 1)
    except OSError as e:
        raise error(f"cannot read {what} {p}: {e.strerror or e}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{p}: not UTF-8 text (byte {e.start})") from None


# -- outputs ---------------------------------------------------------------------------

def _umask() -> int:
    """The process umask (read without changing it where /proc allows)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def file_mode() -> int:
    """The mode of every file we write: 0666 under the umask, as ``open`` would give."""
    return 0o666 & ~_umask()


WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EROFS, errno.EPERM)
"""OSError numbers that mean "this place cannot be written" (a user's problem: exit 2)."""


def write_error(path, e: OSError) -> OutputError:
    if e.errno == errno.ENOSPC:
        return OutputError(f"no space left on device for {path}")
    if e.errno == errno.EDQUOT:
        return OutputError(f"disk quota exceeded for {path}")
    return OutputError(f"cannot write {path}: {e.strerror or e}")


def _probe(directory: Path, what: str, target) -> None:
    """Create and remove a temporary file in ``directory`` (``os.access`` says yes for root
    even on ``/proc``): the one writability probe; nothing is left behind either way."""
    try:
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".obsanalysis-probe.")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        why = {errno.ENOSPC: ": no space left on device", errno.EROFS: ": read-only file "
               "system", errno.EACCES: ": permission denied"}.get(e.errno, "")
        raise OutputError(f"{what} {target} is not writable{why}") from None


def check_path_name(path, what: str) -> None:
    """Refuse a path the system cannot even look up (a component longer than NAME_MAX, a
    symlink loop) with one line, instead of an OSError from the first ``exists()``."""
    try:
        os.stat(path)
    except OSError as e:
        if e.errno in (errno.ENAMETOOLONG, errno.ELOOP):
            shown = str(path) if len(str(path)) <= 80 else f"{str(path)[:60]}..."
            raise OutputError(f"{what} {shown}: {e.strerror.lower()}") from None


def check_writable(directory, what: str = "output directory") -> Path:
    """Refuse, before any work, an output directory that cannot be created or written.

    The nearest existing ancestor must be a directory in which a file can really be
    created (a temporary file is created and removed); nothing is created. ``what`` names
    the directory in the messages.
    """
    if directory is None or not str(directory).strip():
        raise OutputError(f"{what} must not be empty")
    check_path_name(directory, what)
    d = Path(directory)
    probe = d
    while not probe.exists() and not probe.is_symlink():
        probe = probe.parent
    if not probe.is_dir():
        raise OutputError(f"{what} {d}: {probe} is not a directory")
    _probe(probe, what, d)
    return d


def check_writable_file(path, what: str = "output file") -> Path:
    """Refuse, before any work, an output file that cannot be written: a directory, not a
    regular file, in a directory that does not exist or cannot be written; nothing is
    created. ``what`` names the file in the messages."""
    if path is None or not str(path).strip():
        raise OutputError(f"{what} must not be empty")
    check_path_name(path, what)
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{what}: {p} is a directory")
    if p.exists() and not p.is_file():
        raise OutputError(f"{what}: {p} is not a regular file")
    if not p.parent.is_dir():
        raise OutputError(f"{what}: directory {p.parent} does not exist")
    _probe(p.parent, what, p)
    return p


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``.

    Raises :class:`OutputError` (one line naming the path) when the place cannot be
    written or the disk is full; the previous file, if any, is untouched.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise write_error(path, e) from None
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def json_default(o):
    """``json.dumps`` fallback for the results files: numpy scalars and arrays, paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def finite_json(o):
    """``o`` with every non-finite float replaced by ``None`` (strict JSON has no NaN)."""
    if isinstance(o, dict):
        return {k: finite_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return finite_json(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def dumps(obj, indent: int | None = 1) -> str:
    """Strict JSON text of ``obj`` (non-finite numbers as ``null``)."""
    return json.dumps(finite_json(obj), indent=indent, default=json_default, allow_nan=False)


# -- integrity -------------------------------------------------------------------------

def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _content_hash(summary: dict) -> str:
    body = {k: v for k, v in summary.items() if k != "content_hash"}
    return sha256(json.dumps(body, sort_keys=True, allow_nan=False).encode())


_NUM, _OPT = "number", "number or null"
SUMMARY_SCHEMA = {
    "schema_version": int, "package_version": str, "key": str, "config": dict,
    "estimation_error": {"max": _NUM, "mean": _NUM, "final": _NUM},
    "estimation_error_by_state": dict,
    "tracking_error": {"min": _NUM, "mean": _NUM, "final": _NUM},
    "solver": {"name": str, "median_ms": _NUM, "p95_ms": _NUM, "failures": int,
               "retries": int, "killed": int, "mean_iterations": _NUM, "n_solves": int},
    "ekf": {"diverged": bool, "divergence_time": _OPT, "inconsistent": bool,
            "inconsistency_time": _OPT, "filter_failed": bool, "nees_mean": _OPT,
            "nees_max": _OPT, "nees_bound": _NUM, "fraction_above_bound": _NUM},
    "wall_time_s": _NUM,
    "files": {TRAJECTORY: str},
}
"""Keys every run summary has, with their types (extra keys are allowed)."""

TRAJECTORY_KEYS = ("t", "x_true", "x_est", "P", "pos_est", "P_pos", "y", "y_pred",
                   "innovations", "u", "target", "tracker", "est_error", "track_error",
                   "nees")
"""Arrays every ``trajectory.npz`` has; those of length K+1 share ``t``'s length."""

SCHEMA_CHANGES = {
    1: "the full estimate (x_est and P over every state, pos_est and P_pos the planar "
       "position), the measurements y, y_pred and innovations, and "
       "estimation_error_by_state",
}
"""Per older schema version of run files: what it lacks (said when one is read)."""


def _older_schema(p: Path, found) -> str:
    """The one line for a run summary of another schema version ``found``."""
    if isinstance(found, int) and not isinstance(found, bool) and found < SCHEMA_VERSION:
        lacks = "; ".join(SCHEMA_CHANGES[v] for v in range(found, SCHEMA_VERSION)
                          if v in SCHEMA_CHANGES)
        return (f"{p}: a schema-{found} run summary (written by an older version; this one "
                f"reads schema {SCHEMA_VERSION}): it lacks {lacks}; run it again")
    return f"{p}: not a schema-{SCHEMA_VERSION} run summary"


def _fits(value, kind) -> bool:
    if kind is _NUM or kind is _OPT:
        if value is None:
            return kind is _OPT
        return (isinstance(value, (int, float)) and not isinstance(value, bool)
                and math.isfinite(value))
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


def schema_problem(doc, schema=SUMMARY_SCHEMA, where: str = "") -> str | None:
    """The first way ``doc`` does not fit ``schema`` (a sentence), or None."""
    if not isinstance(doc, dict):
        return f"{where or 'document'} is not an object"
    for k, kind in schema.items():
        name = f"{where}.{k}" if where else k
        if k not in doc:
            return f"{name} is missing"
        if isinstance(kind, dict):
            problem = schema_problem(doc[k], kind, name)
            if problem:
                return problem
        elif not _fits(doc[k], kind):
            return f"{name} is {doc[k]!r}, not a {getattr(kind, '__name__', kind)}"
    return None


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _clear(path: Path) -> None:
    """Remove whatever occupies ``path`` (a file, link or directory)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def check_run_dir(directory) -> Path:
    """Refuse, before any work, a run directory that cannot be written
    (:func:`check_writable`), is a file, or whose ``summary.json`` or ``trajectory.npz``
    is a directory."""
    return _check_run_layout(check_writable(directory))


def _check_run_layout(d: Path) -> Path:
    if d.exists() and not d.is_dir():
        raise OutputError(f"output directory {d} is a file")
    for t in (d / TRAJECTORY, d / SUMMARY):
        if t.is_dir() and not t.is_symlink():
            raise OutputError(f"{t} is a directory: cannot write the run there")
    return d


def write_run(directory, summary: dict, arrays: dict, *, replace_damaged: bool = False) -> dict:
    """Write one run (NPZ first, summary last), with its hashes; returns the summary as
    written (with ``files`` and ``content_hash``: what :func:`read_summary` gives back).

    ``replace_damaged`` (caches): a file where the directory should be, or a directory
    where a file should be, is removed first; otherwise it is an :class:`OutputError`.
    """
    d = Path(directory)
    if replace_damaged:
        if d.exists() and not d.is_dir():
            _clear(d)
        for t in (d / TRAJECTORY, d / SUMMARY):
            if t.is_dir() and not t.is_symlink():
                _clear(t)
    _check_run_layout(d)  # the place itself was probed before the run (check_run_dir)
    objects = [k for k, v in arrays.items() if np.asarray(v).dtype.hasobject]
    problem = (f"arrays {', '.join(objects)} hold Python objects" if objects
               else _arrays_problem(arrays))
    if problem is None:
        data = _npz_bytes(arrays)
        summary = finite_json({**summary, "files": {TRAJECTORY: sha256(data)}})
        summary["content_hash"] = _content_hash(summary)
        problem = (f"schema_version is {summary.get('schema_version')!r}, not "
                   f"{SCHEMA_VERSION}" if summary.get("schema_version") != SCHEMA_VERSION
                   else schema_problem(summary))
    if problem:  # what read_run would refuse is not written
        raise InputError(f"run not written to {d}: {problem} (read_run would refuse it)")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(d, e) from None
    atomic_write_bytes(d / TRAJECTORY, data)
    atomic_write_text(d / SUMMARY, json.dumps(summary, indent=1, allow_nan=False))
    return summary


def read_summary(directory) -> dict:
    """A run's summary, verified: :class:`CorruptResult` if missing, unreadable, edited
    (its ``content_hash``) or not of :data:`SUMMARY_SCHEMA`."""
    p = Path(directory) / SUMMARY
    try:
        s = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise CorruptResult(f"{p}: {e}") from None
    if not isinstance(s, dict) or s.get("schema_version") != SCHEMA_VERSION:
        found = s.get("schema_version") if isinstance(s, dict) else None
        kind = OlderSchema if isinstance(found, int) and found < SCHEMA_VERSION else CorruptResult
        raise kind(_older_schema(p, found))
    if s.get("content_hash") != _content_hash(s):
        raise CorruptResult(f"{p}: content hash does not match (edited or damaged)")
    problem = schema_problem(s)
    if problem:
        raise CorruptResult(f"{p}: {problem}")
    return s


def read_trajectory(directory, summary: dict | None = None) -> dict:
    """A run's arrays, verified against the summary's hash of them and
    :data:`TRAJECTORY_KEYS`; :class:`CorruptResult` otherwise."""
    d = Path(directory)
    s = read_summary(d) if summary is None else summary
    p = d / TRAJECTORY
    try:
        data = p.read_bytes()
    except OSError as e:
        raise CorruptResult(f"{p}: {e.strerror or e}") from None
    if sha256(data) != s.get("files", {}).get(TRAJECTORY):
        raise CorruptResult(f"{p}: does not belong to its summary (hash differs)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - zip and format errors all mean "corrupt"
        raise CorruptResult(f"{p}: {e}") from None
    problem = _arrays_problem(arrays)
    if problem:
        raise CorruptResult(f"{p}: {problem}")
    return arrays


def _arrays_problem(arrays: dict) -> str | None:
    """How ``arrays`` would fail :func:`read_trajectory` (a sentence), or None."""
    missing = [k for k in TRAJECTORY_KEYS if k not in arrays]
    if missing:
        return f"arrays {', '.join(missing)} are missing"
    n = len(np.asarray(arrays["t"]))
    bad = [k for k in ("x_true", "x_est", "P", "pos_est", "P_pos", "y", "y_pred",
                       "innovations", "est_error", "track_error", "nees")
           if np.shape(arrays[k])[:1] != (n,)]
    if bad:
        return f"arrays {', '.join(bad)} do not match t in length"
    return None


def read_run(directory, key: str | None = None) -> tuple[dict, dict]:
    """A verified run ``(summary, arrays)``; with ``key``, it must be the run of that key."""
    s = read_summary(directory)
    if key is not None and s.get("key") != key:
        raise CorruptResult(f"{directory}: cache key does not match")
    return s, read_trajectory(directory, s)
