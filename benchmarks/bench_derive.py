"""Speed of ``obsanalysis derive`` (start-up included) against a naive SymPy baseline.

Targets: ``derive unicycle --order 3`` under 1 s and ``derive fish`` under 5 s
of process time. Each command runs as a fresh subprocess; the median over ``repeats``
of wall time and of CPU time (user + sys of the child) is reported. The baseline builds
the observability matrix with SymPy's ``jacobian`` and calls blanket ``simplify`` on it,
then ``Matrix.rank()``, in a subprocess with a time-out.

Run: ``python benchmarks/bench_derive.py [repeats]``.
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

COMMANDS = {
    "derive unicycle --order 3": ["derive", "unicycle", "--order", "3"],
    "derive fish": ["derive", "fish"],
}
TARGETS_S = {"derive unicycle --order 3": 1.0, "derive fish": 5.0}

BASELINE = """
import sys, sympy as sp
from obsanalysis.models import load_model
m = load_model(sys.argv[1]).numeric()
x = sp.Matrix(m.states)
L, rows = sp.Matrix(m.h), []
for k in range(int(sys.argv[2]) + 1):
    rows.append(L.jacobian(x))
    L = rows[-1] * m.f
O = sp.simplify(sp.Matrix.vstack(*rows))
print(O.rank())
"""
BASELINES = {"unicycle order 3": ("unicycle", 3, 120.0), "fish order 1": ("fish", 1, 120.0)}


ROOT = Path(__file__).resolve().parent.parent


def _cli() -> list[str]:
    """``python -m obsanalysis`` run from the repository root: the checkout being
    benchmarked (the ``obsanalysis`` console script would run whatever is installed)."""
    return [sys.executable, "-m", "obsanalysis"]


def _timed(argv: list[str], timeout: float | None = None,
           cwd: Path = ROOT) -> tuple[float, float, bool]:
    """Wall and CPU (user + sys) seconds of one child process started in ``cwd``; and
    whether it finished."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    try:
        subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, timeout=timeout, cwd=cwd)
        done = True
    except subprocess.TimeoutExpired:
        done = False
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, done


def run(repeats: int = 5, baseline: bool = True) -> dict:
    """Time the derive commands (median of ``repeats``) and, once each, the baseline.

    Returns
    -------
    dict
        ``{"commands": {name: {"wall_median_s", "cpu_median_s", "target_s", "meets_target",
        "runs"}}, "baseline": {name: {"wall_s", "finished", "timeout_s"}}}``.
    """
    out: dict = {"commands": {}, "baseline": {}, "repeats": repeats}
    for name, args in COMMANDS.items():
        runs = [_timed(_cli() + args) for _ in range(repeats)]
        cpu = statistics.median(r[1] for r in runs)
        out["commands"][name] = {
            "wall_median_s": round(statistics.median(r[0] for r in runs), 3),
            "cpu_median_s": round(cpu, 3),
            "target_s": TARGETS_S[name],
            "meets_target": cpu < TARGETS_S[name],
            "runs": [[round(w, 3), round(c, 3)] for w, c, _ in runs],
        }
    if baseline:
        for name, (model, order, timeout) in BASELINES.items():
            wall, cpu, done = _timed([sys.executable, "-c", BASELINE, model, str(order)],
                                     timeout=timeout)
            out["baseline"][name] = {"wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
                                     "finished": done, "timeout_s": timeout}
    return out


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    print(json.dumps(run(n), indent=2))
