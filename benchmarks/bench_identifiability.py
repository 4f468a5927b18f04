"""Per-variable observability/identifiability: ``obsanalysis derive`` against plain SymPy.

For every model of the published benchmark set (``tests/models_published``, answers in
``tests/test_identifiability.py``) the whole process ``obsanalysis derive FILE
[--identify all] [--check ...] --format json`` is timed (median of ``repeats`` fresh
subprocesses, start-up included), and so, in the same run, is a plain SymPy
implementation: parameters appended to the state with zero dynamics, Lie derivatives by
``Matrix.jacobian`` up to order N - 1 (N variables; the order that suffices without an
automatic choice), ``Matrix.rank()`` of O and of O with each column deleted (the
STRIKE-GOLDD recipe, symbolically), in a subprocess with a time-out.

Targets: SIWR and Goodwin (4 states, 7 parameters) with every verdict and two
checks under 5 s of process time; every model the baseline finishes at least 10x faster.
Both are reported as whole-process wall time and as compute time after the imports
(``compute_s``, measured inside each child: the ~1 s of importing SymPy, SymEngine,
mpmath and NumPy is common to both and dominates small models). Each child imports what
it will use before its timer (the baseline also what ``load_toml`` loads on call, NumPy
among them) and runs the same warm-up of SymPy's imports on first use (:data:`WARM`),
timed apart as ``deferred_s`` (it loads more than either needs, so it is not added back;
``speedup_wall`` takes it off the baseline's process time, a lower bound for that).
The children's byte code is cached (:func:`_child_env`), as for an installed package.
Ours is the complete
``derive`` (verdicts, checks, directions, and for the symbolic method also the rank-loss
conditions and metrics); the baseline computes verdicts only. The verdicts of both are
compared where the baseline finishes.

Ours and the baseline run in turn (A B A B); a baseline that finishes in under
:data:`REPEAT_BELOW_S` runs ``repeats`` times like ours and its medians are taken, a slower
one once.

Run: ``python -m benchmarks.bench_identifiability [--repeats 3] [--baseline-timeout 240]
[--only siwr,goodwin]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PUB = ROOT / "tests" / "models_published"
TARGET_S = {"siwr": 5.0, "goodwin": 5.0}
REPEAT_BELOW_S = 60.0  # a baseline finishing faster runs as often as ours (medians)
# file: extra options (identify for the identifiability models, two checks for the targets)
OPTIONS = {
    "siwr": ["--identify", "all", "--check", "bi*k", "--check", "S*k"],
    "goodwin": ["--identify", "all", "--check", "x2/alpha", "--check", "x3/(alpha*gama)"],
    "two_compartment": ["--identify", "all", "--check", "a01*a12"],
    "lotka_volterra": ["--identify", "all", "--check", "b*x2", "--input-derivatives"],
    "siwr_original": ["--identify", "all", "--check", "gam + mu"],
    "three_compartment": ["--identify", "all", "--check", "a31 + a21", "--input-derivatives"],
    "llw1987": ["--identify", "all", "--check", "p2*p4", "--input-derivatives"],
    "sir": ["--identify", "all", "--check", "beta/k"],
    "range_current": ["--input-derivatives"],
    "bearings_tma": ["--input-derivatives"],
    "range_tma": ["--input-derivatives"],
}

# SymPy imports modules on first use (``Add.flatten``: sympy.tensor and sympy.combinatorics;
# ``Matrix.rank``: sympy.physics, 0.1-0.3 s together). Both children run this same warm-up
# before their timer and report its time apart (``deferred_s``), so that ``compute_s`` is
# computation only; ``compute_s + deferred_s`` is what the compute would be without it.
WARM = r"""
def _warm():
    import time
    import sympy as sp
    t = time.perf_counter()
    a, b = sp.symbols("a b")
    sp.Matrix([[a + b, 1], [1, 1]]).rank()
    return time.perf_counter() - t
"""

OURS = WARM + r"""
import json, os, sys, tempfile, time
sys.path.insert(0, sys.argv[1])
from obsanalysis.cli import main
import obsanalysis.commands  # imports first
import obsanalysis.symbolic.derivation
import obsanalysis.symbolic.identifiability
import obsanalysis.models.modelfile, obsanalysis.models, obsanalysis.results, numpy.random
deferred = _warm()
out = os.path.join(tempfile.mkdtemp(), "d.json")
t0, c0 = time.perf_counter(), time.process_time()
code = main(["derive", *sys.argv[2:], "--format", "json", "--out", out])
print(json.dumps({"compute_s": time.perf_counter() - t0, "compute_cpu_s": time.process_time() - c0,
                  "deferred_s": deferred, "code": code}))
"""

BASELINE = WARM + r"""
import json, sys, time, sympy as sp
sys.path.insert(0, sys.argv[3])
from obsanalysis.models.modelfile import load_toml
import obsanalysis.results, tomllib   # what load_toml imports when called (NumPy among them)
deferred = _warm()
t0, c0 = time.perf_counter(), time.process_time()
m = load_toml(sys.argv[1])
identify = sys.argv[2] == "1"
params = list(m.parameters) if identify else []
sub = {p: sp.Rational(repr(v)) for p, v in m.parameters.items() if p not in params}
z = list(m.states) + params
f = sp.Matrix(list(m.f) + [0] * len(params)).xreplace(sub)
h = m.h.xreplace(sub)
if sys.argv[4] == "1":   # time-varying inputs: u -> u_d1 -> ...
    chains = [[u] for u in m.inputs]
x = sp.Matrix(z)
L, rows = sp.Matrix(h), []
for k in range(len(z)):
    G = L.jacobian(x)
    rows.append(G)
    nxt = G * f
    if sys.argv[4] == "1":
        for ch in chains:
            for j, a in enumerate(ch):
                nxt += L.jacobian(sp.Matrix([a])) * sp.Matrix([sp.Symbol(f"{ch[0]}_d{j+1}")])
            ch.append(sp.Symbol(f"{ch[0]}_d{len(ch)}"))
    L = nxt
O = sp.Matrix.vstack(*rows)
r = O.rank()
verdicts = {}
for j, s in enumerate(z):
    Oj = O[:, [c for c in range(O.cols) if c != j]]
    verdicts[s.name] = Oj.rank() < r
print(json.dumps({"rank": r, "observable": verdicts, "compute_s": time.perf_counter() - t0,
                  "compute_cpu_s": time.process_time() - c0, "deferred_s": deferred}))
"""


def _child_env(cache: str) -> dict:
    """The children's environment: byte code cached in ``cache`` (filled before timing), as
    for an installed package; without it (``PYTHONDONTWRITEBYTECODE``) each run of ours
    would compile its ~10 000 lines again."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = cache
    return env


ENV = None   # set by run()


def _timed(argv, timeout=None):
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    try:
        res = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                             env=ENV)
        out, done = res.stdout, res.returncode == 0
    except subprocess.TimeoutExpired:
        out, done = "", False
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, done, out


def _median(records: list, key: str, default: float) -> float:
    return statistics.median(r[key] for r in records) if records else default


def run(repeats: int = 3, baseline_timeout: float = 240.0, only=None,
        baseline: bool = True) -> dict:
    """Time ours (median of ``repeats``) and the baseline (as often, or once if slow) on
    every model."""
    global ENV
    ENV = _child_env(tempfile.mkdtemp(prefix="bench-pycache-"))
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "obsanalysis")],
                   env=ENV, check=True, capture_output=True)
    out = {"repeats": repeats, "baseline_timeout_s": baseline_timeout, "models": {}}
    names = sorted(p.stem for p in PUB.glob("*.toml"))
    for name in names:
        if only and name not in only:
            continue
        opts = OPTIONS.get(name, [])
        argv = [sys.executable, "-m", "obsanalysis", "derive", str(PUB / f"{name}.toml"),
                *opts, "--format", "json"]
        runs = [_timed(argv) for _ in range(repeats)]
        ours = json.loads(runs[-1][3]) if runs[-1][2] else {}
        wall = statistics.median(r[0] for r in runs)
        cpu = statistics.median(r[1] for r in runs)
        ours_argv = [sys.executable, "-c", OURS, str(ROOT), str(PUB / f"{name}.toml"), *opts]
        base_argv = [sys.executable, "-c", BASELINE, str(PUB / f"{name}.toml"),
                     "1" if "--identify" in opts else "0", str(ROOT),
                     "1" if "--input-derivatives" in opts else "0"]
        # ours and the baseline in turn (A B A B): a drift of the shared machine's speed
        # affects both; a baseline slower than REPEAT_BELOW_S runs once
        inproc, bruns = [], []
        for i in range(repeats):
            inproc.append(_timed(ours_argv))
            if baseline and (i == 0 or (bruns[0][2] and bruns[0][0] < REPEAT_BELOW_S)):
                bruns.append(_timed(base_argv, timeout=baseline_timeout))
        compute = statistics.median(json.loads(r[3])["compute_s"] for r in inproc if r[2])
        compute_cpu = statistics.median(json.loads(r[3])["compute_cpu_s"] for r in inproc
                                        if r[2])
        deferred = statistics.median(json.loads(r[3])["deferred_s"] for r in inproc if r[2])
        bdone = bool(bruns) and all(r[2] for r in bruns)
        bw = statistics.median(r[0] for r in bruns) if bruns else float("nan")
        bc = statistics.median(r[1] for r in bruns) if bruns else float("nan")
        parsed = [json.loads(r[3]) for r in bruns] if bdone else []
        bcomp = _median(parsed, "compute_s", bw)   # unfinished: at least the time-out
        bcpu = _median(parsed, "compute_cpu_s", bc)
        bdef = _median(parsed, "deferred_s", 0.0)
        base = parsed[0] if parsed else {}
        row = {"wall_median_s": round(wall, 3), "cpu_median_s": round(cpu, 3),
               "compute_median_s": round(compute, 3), "compute_cpu_median_s":
               round(compute_cpu, 3),
               "method": ours.get("method"), "order": ours.get("order"),
               "baseline_wall_s": round(bw, 3), "baseline_compute_s": round(bcomp, 3),
               "baseline_compute_cpu_s": round(bcpu, 3),
               "baseline_finished": bdone,
               # the baseline's process ran the warm-up, which it would not: taken off
               "speedup_wall": round((bw - bdef) / wall, 1) if wall else None,
               "speedup_compute": round(bcomp / compute, 1) if compute else None,
               "speedup_compute_cpu": round(bcpu / compute_cpu, 1) if compute_cpu else None,
               "deferred_s": round(deferred, 3), "baseline_deferred_s": round(bdef, 3),
               "verdicts_agree": (base.get("observable") == ours.get("observable"))
               if bdone else None}
        if name in TARGET_S:
            row["target_s"] = TARGET_S[name]
            row["meets_target"] = wall < TARGET_S[name]
        out["models"][name] = row
        print(name, json.dumps(row), file=sys.stderr, flush=True)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-timeout", type=float, default=240.0)
    ap.add_argument("--only", default=None)
    ap.add_argument("--no-baseline", action="store_true")
    a = ap.parse_args()
    print(json.dumps(run(a.repeats, a.baseline_timeout,
                         set(a.only.split(",")) if a.only else None,
                         baseline=not a.no_baseline), indent=2))
