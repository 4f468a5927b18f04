"""Start-up of ``obsanalysis derive``: whole process, paired against a
baseline checkout, beside the floor set by the libraries it imports.

For each command of :data:`benchmarks.bench_derive.COMMANDS` (``derive unicycle --order 3``,
``derive fish``) this checkout (A) and a baseline (B: a git ref exported with ``git archive``
into a temporary directory, default ``main``) run in turn, A B A B ..., each as a fresh
``python -m obsanalysis`` process started in its own tree; the ratio A/B is taken pair by pair
(a drift of a shared machine's speed cancels in it) and its median reported, with the
medians of wall and CPU (user + sys) time. Both trees are byte-compiled first, as an installed
package is. In the same loop the floor ``python -c "import sympy, symengine, numpy"`` is
timed: no derive can finish before the libraries it needs are loaded. The text output of A
and B is compared, apart from the ``time:`` line and the round-off digits of the identity
checks (``max discrepancy 1e-51``).

Targets: 0.5 s and 1.0 s of whole process on a machine where the code of 8e3db91 took
0.61 and 1.17 s, i.e. ratios of at most 0.82 and 0.85 against that code; this
machine's absolute figures depend on its load (quote the ratios).

Run: ``python -m benchmarks.bench_startup [--runs 7] [--baseline-ref main]`` from the
repository root.
"""

from __future__ import annotations

import argparse
import compileall
import json
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks.bench_derive import COMMANDS, ROOT, _timed

TARGET_RATIO = {"derive unicycle --order 3": 0.5 / 0.61, "derive fish": 1.0 / 1.17}
FLOOR = [sys.executable, "-c", "import sympy, symengine, numpy"]
_NOISE = re.compile(r"^time: .*$|max discrepancy [0-9.e+-]+", re.M)


def export(ref: str, into: Path) -> Path:
    """``git archive`` of ``ref`` unpacked into ``into``; returns that directory."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True,
                          capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=data, check=True)
    return into


def _run_in(tree: Path, args: list[str]) -> tuple[float, float]:
    wall, cpu, done = _timed([sys.executable, "-m", "obsanalysis", *args], cwd=tree)
    if not done:  # pragma: no cover - a failing command is a finding, not a figure
        raise RuntimeError(f"{' '.join(args)} failed in {tree}")
    return wall, cpu


def _output(tree: Path, args: list[str]) -> str:
    res = subprocess.run([sys.executable, "-m", "obsanalysis", *args], cwd=tree, check=True,
                         capture_output=True, text=True)
    return _NOISE.sub("", res.stdout)


def _stats(values) -> dict:
    v = list(values)
    return {"min": round(min(v), 3), "median": round(statistics.median(v), 3),
            "max": round(max(v), 3)}


def run(runs: int = 7, baseline_ref: str = "main") -> dict:
    """Paired whole-process timings of the derive commands (see module docstring)."""
    out = {"runs": runs, "baseline_ref": baseline_ref, "commands": {}}
    with tempfile.TemporaryDirectory() as tmp:
        base = export(baseline_ref, Path(tmp))
        for tree in (ROOT, base):
            compileall.compile_dir(str(tree / "obsanalysis"), quiet=1)
        floor = [_timed(FLOOR)[:2] for _ in range(runs)]
        out["floor_imports"] = {"wall_s": _stats(w for w, _ in floor),
                                "cpu_s": _stats(c for _, c in floor)}
        for name, args in COMMANDS.items():
            same = _output(ROOT, args) == _output(base, args)
            _run_in(ROOT, args), _run_in(base, args)          # warm-up, not counted
            pairs = [(_run_in(ROOT, args), _run_in(base, args)) for _ in range(runs)]
            ratio = statistics.median(a[0] / b[0] for a, b in pairs)
            out["commands"][name] = {
                "wall_s": _stats(a[0] for a, _ in pairs),
                "cpu_s": _stats(a[1] for a, _ in pairs),
                "baseline_wall_s": _stats(b[0] for _, b in pairs),
                "baseline_cpu_s": _stats(b[1] for _, b in pairs),
                "ratio_wall_median": round(ratio, 3),
                "ratio_cpu_median": round(statistics.median(a[1] / b[1] for a, b in pairs), 3),
                "target_ratio": round(TARGET_RATIO[name], 3),
                "meets_target_ratio": ratio <= TARGET_RATIO[name],
                "above_floor_wall_s": round(statistics.median(a[0] for a, _ in pairs)
                                            - out["floor_imports"]["wall_s"]["median"], 3),
                "output_identical_to_baseline": same,
            }
            print(name, json.dumps(out["commands"][name]), file=sys.stderr, flush=True)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--baseline-ref", default="main")
    a = ap.parse_args()
    print(json.dumps(run(a.runs, a.baseline_ref), indent=2))
