"""Run results on disk: ``summary.json`` + ``trajectory.npz``, written atomically.

Each file is written to a temporary name in the target directory and moved into place
with ``os.replace``, the NPZ first and the summary last, so a directory with a
``summary.json`` always holds a complete run.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from . import SCHEMA_VERSION
from .errors import InputError, ObsError

SUMMARY, TRAJECTORY = "summary.json", "trajectory.npz"


class CorruptResult(ObsError):
    """A results file that cannot be read back or has the wrong schema."""


def check_writable(directory) -> Path:
    """Refuse, before any work, an output directory that cannot be created or written."""
    d = Path(directory)
    probe = d
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"output path {d} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"output directory {d} is not writable")
    return d


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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


def write_run(directory, summary: dict, arrays: dict) -> Path:
    """Write one run (NPZ first, summary last)."""
    import io

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(d / TRAJECTORY, buf.getvalue())
    atomic_write_text(d / SUMMARY, json.dumps(summary, indent=1, default=json_default,
                                              allow_nan=True))
    return d


def read_summary(directory) -> dict:
    """Read a run's summary; :class:`CorruptResult` if missing, unreadable or foreign."""
    p = Path(directory) / SUMMARY
    try:
        s = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise CorruptResult(f"{p}: {e}") from None
    if not isinstance(s, dict) or s.get("schema_version") != SCHEMA_VERSION:
        raise CorruptResult(f"{p}: not a schema-{SCHEMA_VERSION} run summary")
    return s


def read_trajectory(directory) -> dict:
    """Read a run's arrays; :class:`CorruptResult` if missing or unreadable."""
    p = Path(directory) / TRAJECTORY
    try:
        with np.load(p) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - zip, pickle and OS errors all mean "corrupt"
        raise CorruptResult(f"{p}: {e}") from None
