"""The whole control step, all included, beside the solve: today's path against the old.

``python -m benchmarks.bench_step [--model unicycle] [--cases O2,O1,O3] [--repeats 5]
[--baseline DIR [--baseline-step python]] [--json FILE]``

For each case (the model, default the unicycle, static target, its default duration (600
steps for the unicycle), seed 0, ``solver = "auto"``, the libraries compiled before timing)
one closed loop is timed ``--repeats`` times, the paths interleaved repeat by repeat so
that the machine's load falls on all alike:

* ``compiled``: today's default, the step around the solve as one CasADi Function
  (:mod:`obsanalysis.runtime.compiled_step`);
* ``python-loop``: today's Python loop (``closed_loop.COMPILED_STEP = False``), the same
  solver attempts;
* ``baseline``: with ``--baseline DIR``, the package of another checkout (a ``git
  worktree`` of an earlier commit), each repeat in a child process that imports it; its
  Python loop (``--baseline-step python``, for checkouts from before the compiled step) or
  its compiled step (``compiled``).

Per path and case: the run's wall time without compiling (``summary["wall_time_s"]``,
median over the repeats, and its ratio to the baseline or the Python loop), per step, the
sum of the solves' own times (``solve_ms``) and which attempts ran. No timing is asserted
anywhere: this is a measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .checkout import child_json

CHILD = r'''
import json, sys
import numpy as np
from obsanalysis.api import run_settings
from obsanalysis.runtime import closed_loop
metric, flag, model = sys.argv[1], sys.argv[2] == "1", sys.argv[3]
if hasattr(closed_loop, "COMPILED_STEP"):
    closed_loop.COMPILED_STEP = flag
c = run_settings(model, "static", metric)
closed_loop.simulate(c)  # build (compile) and warm up
s, a = closed_loop.simulate(c)
print(json.dumps({"wall_s": s["wall_time_s"], "solve_s": float(np.sum(a["solve_ms"])) / 1e3,
                  "ran": s["solver"]["ran"], "steps": int(s["solver"]["n_solves"])}))
'''


def _child(metric: str, compiled: bool, root: Path | None, model: str) -> dict:
    return child_json(CHILD, [metric, "1" if compiled else "0", model], root)


def _here(metric: str, compiled: bool, model: str) -> dict:
    import numpy as np

    from obsanalysis.api import run_settings
    from obsanalysis.runtime import closed_loop

    closed_loop.COMPILED_STEP = compiled
    try:
        c = run_settings(model, "static", metric)
        closed_loop.simulate(c)  # warm: built, and its first run's allocations done
        s, a = closed_loop.simulate(c)
    finally:
        closed_loop.COMPILED_STEP = True
    return {"wall_s": s["wall_time_s"], "solve_s": float(np.sum(a["solve_ms"])) / 1e3,
            "ran": s["solver"]["ran"], "steps": int(s["solver"]["n_solves"])}


def main(argv=None) -> int:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="unicycle", help="catalogue name or model file")
    ap.add_argument("--cases", default="O2,O1,O3")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline", type=Path, help="another checkout's root (git worktree)")
    ap.add_argument("--baseline-step", choices=("python", "compiled"), default="python")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    model = str(Path(a.model).resolve()) if a.model.endswith(".toml") else a.model
    paths = ["compiled", "python-loop"] + (["baseline"] if a.baseline else [])
    out = {"model": a.model, "repeats": a.repeats, "load": os.getloadavg(), "cases": {}}
    for metric in a.cases.split(","):
        runs = {p: [] for p in paths}
        for _ in range(a.repeats):
            runs["compiled"].append(_here(metric, True, model))
            runs["python-loop"].append(_here(metric, False, model))
            if a.baseline:
                runs["baseline"].append(_child(metric, a.baseline_step == "compiled",
                                               a.baseline.resolve(), model))
        ref = "baseline" if a.baseline else "python-loop"
        ref_wall = float(np.median([r["wall_s"] for r in runs[ref]]))
        case = {}
        for p, rs in runs.items():
            wall = float(np.median([r["wall_s"] for r in rs]))
            case[p] = {"wall_s_median": wall, "wall_s": [r["wall_s"] for r in rs],
                       "ms_per_step": 1e3 * wall / rs[0]["steps"],
                       "solve_s_median": float(np.median([r["solve_s"] for r in rs])),
                       "ran": rs[-1]["ran"], f"speedup_vs_{ref}": ref_wall / wall}
            print(f"{Path(a.model).stem} static {metric} {p:12s} wall {wall:.3f} s "
                  f"({case[p]['ms_per_step']:.3f} ms/step, solves "
                  f"{case[p]['solve_s_median']:.3f} s) {ref_wall / wall:5.2f}x {ref}  "
                  f"ran {rs[-1]['ran']}", flush=True)
        out["cases"][metric] = case
    out["load_after"] = os.getloadavg()
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
