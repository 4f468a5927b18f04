"""``python -m benchmarks.same_study A B``: are two study (or sweep) directories the same results?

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
SCHEMA_1_NAMES = {"x_est": "pos_est", "P": "P_pos"}
"""Arrays of a schema-1 run under their schema-2 names (schema 2 keeps the full estimate in
``x_est`` and ``P``, the planar one in ``pos_est`` and ``P_pos``)."""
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


def _table_runs(d: Path) -> dict:
    """``(table, alpha index, seed index) -> trajectory.npz`` from ``study.json``."""
    study = json.loads((d / "study.json").read_text())
    out = {}
    for t in study.get("tables", []):
        for i, row in enumerate(t.get("runs") or []):
            for j, ref in enumerate(row):
                if ref is not None:
                    out[(t["id"], i, j)] = d / ref / "trajectory.npz"
    return out


def compare(a: Path, b: Path, by_table: bool = False) -> list[str]:
    """The differences between study directories ``a`` and ``b`` (empty: identical).

    ``by_table``: pair the runs through ``study.json`` (table, alpha, seed) instead of by
    their cache directories, and compare the arrays both hold (a change of the settings'
    fields or of the run schema moves the directories and adds arrays; the numbers of
    the runs must still agree)."""
    out = []
    if by_table:
        ra, rb = _table_runs(a), _table_runs(b)
        if set(ra) != set(rb):
            out.append(f"different runs: {len(ra)} against {len(rb)}")
        pairs = [(f"{k[0]}[{k[1]}][{k[2]}]", ra[k], rb[k]) for k in sorted(set(ra) & set(rb))]
    else:
        runs_a = sorted(p.relative_to(a) for p in (a / "runs").rglob("trajectory.npz"))
        runs_b = sorted(p.relative_to(b) for p in (b / "runs").rglob("trajectory.npz"))
        if runs_a != runs_b:
            out.append(f"different runs: {len(runs_a)} against {len(runs_b)} "
                       f"({len(set(runs_a) ^ set(runs_b))} not in both)")
        pairs = [(str(r), a / r, b / r) for r in sorted(set(runs_a) & set(runs_b))]
    for name, pa, pb in pairs:
        with np.load(pa) as x, np.load(pb) as y:
            keys = [k for k in x.files if k not in TIMING_ARRAYS]
            for k in keys:
                k2 = SCHEMA_1_NAMES.get(k) if by_table else None
                if k2 in y.files and k in y.files and x[k].shape != y[k].shape:
                    if not _equal(x[k], y[k2]):
                        out.append(f"{name}: array {k} (schema 1) differs from {k2}")
                elif k not in y.files:
                    if not by_table:
                        out.append(f"{name}: array {k} missing")
                elif not _equal(x[k], y[k]):
                    out.append(f"{name}: array {k} differs")
    if by_table:  # the tables' numbers; the records around them may have grown
        ta = {t["id"]: t for t in json.loads((a / "study.json").read_text())["tables"]}
        tb = {t["id"]: t for t in json.loads((b / "study.json").read_text())["tables"]}
        for tid in sorted(set(ta) & set(tb)):
            for part in ("ours", "paper"):
                _walk(ta[tid].get(part), tb[tid].get(part), [tid, part], out)
            _walk(ta[tid]["ensemble"].get("per_seed"), tb[tid]["ensemble"].get("per_seed"),
                  [tid, "per_seed"], out)
        return out
    name = "study.json" if (a / "study.json").exists() else "sweep.json"  # or a sweep's
    _walk(_strip(json.loads((a / name).read_text())),
          _strip(json.loads((b / name).read_text())), [], out)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--by-table", action="store_true",
                    help="pair runs by table, alpha and seed; compare the arrays both hold")
    args = ap.parse_args(argv)
    diffs = compare(args.a, args.b, args.by_table)
    for d in diffs:
        print(d)
    n = len(list((args.a / "runs").rglob("trajectory.npz")))
    print(f"{'identical' if not diffs else f'{len(diffs)} differences'} ({n} runs)")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
