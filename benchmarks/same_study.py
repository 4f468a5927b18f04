"""``python -m benchmarks.same_study A B``: are two study directories the same results?

Compares every run's ``trajectory.npz`` array by array (bit for bit; NaN equals NaN) and
``study.json`` value by value, leaving out what measures time or names the machine
(timings, dates, versions, executor and cache records). Exit 0 when identical, 1 with
the differences listed otherwise. Used to check that a change which should not move any
number (a refactor, a new executor) does not: run a ``--quick`` study before and after
into two directories and compare them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

TIMING_ARRAYS = ("solve_ms", "step_ms", "wall_ms", "estimator_ms")
SKIP_KEYS = {"created", "elapsed_s", "wall_time_s", "compile_time_s", "executor", "cache",
             "versions", "package_version", "timing"}


def _skip(key: str) -> bool:
    return key in SKIP_KEYS or key.endswith("_ms") or "time" in key


def _strip(o):
    if isinstance(o, dict):
        return {k: _strip(v) for k, v in o.items() if not _skip(k)}
    if isinstance(o, list):
        return [_strip(v) for v in o]
    return o


def _walk(x, y, path, out):
    if isinstance(x, dict) and isinstance(y, dict):
        for k in sorted(set(x) | set(y)):
            _walk(x.get(k), y.get(k), [*path, k], out)
    elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
        for i, (u, v) in enumerate(zip(x, y)):
            _walk(u, v, [*path, i], out)
    elif x != y:
        out.append(f"study.json {'/'.join(map(str, path))}: {str(x)[:60]} != {str(y)[:60]}")


def _equal(u: np.ndarray, v: np.ndarray) -> bool:
    if u.shape != v.shape or u.dtype != v.dtype:
        return False
    return bool(np.array_equal(u, v, equal_nan=u.dtype.kind in "fc"))


def compare(a: Path, b: Path) -> list[str]:
    """The differences between study directories ``a`` and ``b`` (empty: identical)."""
    out = []
    runs_a = sorted(p.relative_to(a) for p in (a / "runs").rglob("trajectory.npz"))
    runs_b = sorted(p.relative_to(b) for p in (b / "runs").rglob("trajectory.npz"))
    if runs_a != runs_b:
        out.append(f"different runs: {len(runs_a)} against {len(runs_b)} "
                   f"({len(set(runs_a) ^ set(runs_b))} not in both)")
    for r in sorted(set(runs_a) & set(runs_b)):
        with np.load(a / r) as x, np.load(b / r) as y:
            keys = [k for k in x.files if k not in TIMING_ARRAYS]
            for k in keys:
                if k not in y.files or not _equal(x[k], y[k]):
                    out.append(f"{r}: array {k} differs")
    _walk(_strip(json.loads((a / "study.json").read_text())),
          _strip(json.loads((b / "study.json").read_text())), [], out)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args(argv)
    diffs = compare(args.a, args.b)
    for d in diffs:
        print(d)
    n = len(list((args.a / "runs").rglob("trajectory.npz")))
    print(f"{'identical' if not diffs else f'{len(diffs)} differences'} ({n} runs)")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
