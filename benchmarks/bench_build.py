"""Build time and peak memory of the unicycle's NMPC against the number of stages, and the
compiler flags of the default libraries, each beside today's path in the same run.

``--stages`` (default): for each horizon of :data:`STAGES` (5 to 200 stages, the
documented maximum), a fresh process with an empty compile cache builds the NMPC of
``solver = "auto"`` (problem, primary solver, IPOPT retry, every library compiled) and
then runs a short closed loop; the same horizon is built by **today's path** (the dense
compiled SQP and single-shooting IPOPT whatever the horizon: the size budget of
:mod:`obsanalysis.nmpc.presets` lifted), stopped past ``--cap`` seconds. Reported per
case: wall time of the build, peak resident memory of the process and of its largest
child (the C compiler), the primary solver, and the run's solves by attempt.

``--flags``: the libraries of one default unicycle O1 and one fish O1 run, compiled with
``-O0``, ``-O1`` and ``-O2`` (the fish's with ``-march=native`` as by default): build
time of each library, and the median solve of a closed loop on them (unicycle 600 steps,
fish 300 s), all in one run; the flags in use are chosen from these
(:data:`obsanalysis.nmpc.solvers.sqp.FLAGS`, :data:`~obsanalysis.nmpc.solvers.sqp.STAGES_FLAGS`).

Run: ``python -m benchmarks.bench_build [--stages 5,10,20,50,100,200] [--cap 120]
[--flags] [--json FILE]`` from the repository root. Timings depend on the machine's
load: compare the two paths within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
STAGES = (5, 10, 20, 50, 100, 200)

CHILD = r'''
import json, resource, sys, time
args = json.loads(sys.argv[1])
from obsanalysis.nmpc import presets
if args["today"]:  # the dense path whatever the horizon (what main did)
    presets.AUTO_DENSE_MAX_VARS = presets.DENSE_MAX_VARS = 10**9
from obsanalysis.runtime import closed_loop as cl
from obsanalysis.settings import make_settings
c = make_settings({"nmpc": {"horizon": args["N"] * 0.2, "max_iter": args["max_iter"]},
                   "simulation": {"duration": args["duration"] or 1.0}}, model="unicycle")
t0 = time.perf_counter()
b = cl.build(cl.resolve(c))
build_s = time.perf_counter() - t0
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
cc = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
out = {"build_s": build_s, "rss_mb": rss, "compiler_rss_mb": cc,
       "solver": b.nmpc.solver_name, "note": b.nmpc.note}
if args["duration"] > 0:
    t0 = time.perf_counter()
    s, _ = cl.simulate(c)
    out.update(run_s=time.perf_counter() - t0, ran=s["solver"]["ran"],
               median_ms=s["solver"]["median_ms"])
print("RESULT " + json.dumps(out), flush=True)
'''


def build_case(N: int, today: bool, cap: float, duration: float, max_iter: int) -> dict:
    """One build (and short run) in a fresh process on an empty compile cache."""
    with tempfile.TemporaryDirectory(prefix="bench-build-") as cache:
        env = {**os.environ, "OBSANALYSIS_CACHE": cache, "PYTHONPATH": str(ROOT)}
        arg = json.dumps({"N": N, "today": today, "duration": duration,
                          "max_iter": max_iter})
        t0 = time.perf_counter()
        p = subprocess.Popen([sys.executable, "-c", CHILD, arg], env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        try:
            out, _ = p.communicate(timeout=cap + (duration * 10 if duration else 0))
        except subprocess.TimeoutExpired:
            import signal

            os.killpg(p.pid, signal.SIGKILL)  # the compiler with it
            p.communicate()
            return {"N": N, "path": "today" if today else "auto",
                    "build_s": None, "stopped_after_s": round(time.perf_counter() - t0, 1)}
    line = next((ln for ln in out.splitlines() if ln.startswith("RESULT ")), None)
    if line is None:
        return {"N": N, "path": "today" if today else "auto", "failed": p.returncode}
    return {"N": N, "path": "today" if today else "auto", **json.loads(line[7:])}


def stages(ns, cap: float, duration: float, max_iter: int, log=print) -> list[dict]:
    """:func:`build_case` for both paths at each horizon, alternating (same load)."""
    rows = []
    for N in ns:
        for today in (False, True):
            if today and N * 2 <= 30:  # within the budget the two paths are the same
                continue
            r = build_case(N, today, cap, duration if not today else 0.0, max_iter)
            rows.append(r)
            log(json.dumps(r))
    return rows


FLAG_SETS = ("-O0", "-O1", "-O2")


def flags(duration_fish: float = 300.0, log=print) -> list[dict]:
    """The default libraries compiled with each of :data:`FLAG_SETS`: build and solve."""
    rows = []
    for model, metric, dur in (("unicycle", "O1", 120.0), ("fish", "O1", duration_fish)):
        for opt in FLAG_SETS:
            code = (
                "import json, sys, time\n"
                "from obsanalysis.nmpc import cache\n"
                "from obsanalysis.nmpc.solvers import sqp\n"
                f"sqp.FLAGS = ({opt!r},)\n"
                # the default is bound at definition: the unicycle's solver passes none
                "init = sqp.SQPSolver.__init__\n"
                "def patched(self, *a, **k):\n"
                "    k.setdefault('flags', sqp.FLAGS)\n"
                "    init(self, *a, **k)\n"
                "sqp.SQPSolver.__init__ = patched\n"
                f"sqp.STAGES_FLAGS = (({opt!r}, '-march=native'), ({opt!r},))\n"
                "from obsanalysis.runtime import closed_loop as cl\n"
                "from obsanalysis.settings import make_settings\n"
                f"c = make_settings({{'simulation': {{'duration': {dur}}}}}, model={model!r},"
                f" metric={metric!r}, alpha=0.5)\n"
                "t0 = time.perf_counter(); cl.build(cl.resolve(c)); b = time.perf_counter() - t0\n"
                "t0 = time.perf_counter(); s, _ = cl.simulate(c); r = time.perf_counter() - t0\n"
                "print('RESULT ' + json.dumps({'build_s': b, 'libraries': cache.BUILDS, "
                "'run_s': r, 'median_ms': s['solver']['median_ms'], "
                "'ran': s['solver']['ran']}))\n")
            with tempfile.TemporaryDirectory(prefix="bench-flags-") as cache:
                env = {**os.environ, "OBSANALYSIS_CACHE": cache, "PYTHONPATH": str(ROOT)}
                out = subprocess.run([sys.executable, "-c", code], env=env, text=True,
                                     capture_output=True).stdout
            line = next((ln for ln in out.splitlines() if ln.startswith("RESULT ")), None)
            r = {"model": model, "metric": metric, "flags": opt,
                 **(json.loads(line[7:]) if line else {"failed": True})}
            rows.append(r)
            log(json.dumps(r))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--stages", default=",".join(map(str, STAGES)))
    ap.add_argument("--cap", type=float, default=120.0,
                    help="seconds after which a build is stopped (today's path)")
    ap.add_argument("--duration", type=float, default=10.0,
                    help="seconds of closed loop after each build (0: none)")
    ap.add_argument("--max-iter", type=int, default=1000,
                    help="[nmpc] max_iter of the runs (the cold first solve of a long "
                         "horizon needs more than the default 100)")
    ap.add_argument("--flags", action="store_true", help="the compiler-flag table instead")
    ap.add_argument("--fish-duration", type=float, default=300.0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    from .common import machine

    res = {"machine": machine(), "command": " ".join(sys.argv)}
    if a.flags:
        res["flags"] = flags(a.fish_duration)
    else:
        ns = [int(x) for x in a.stages.split(",")]
        res["stages"] = stages(ns, a.cap, a.duration, a.max_iter)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
