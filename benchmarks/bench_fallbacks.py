"""How often the SQP's solves fall back, per alpha, today against another checkout.

``python -m benchmarks.bench_fallbacks [--metric O1] [--alphas 0,0.25,0.5,0.75,1]
[--seeds 16] [--duration 60] [--gaps K] [--baseline DIR] [--json FILE]``, or with
``--tables VII,VIII --seeds 2`` the paper's tables' own runs (the fish's), one by one.

The sweep's own runs (:func:`obsanalysis.study.sweep.sweep_configs`: the unicycle, static
target, ``solver = "auto"``): per alpha, ``--seeds`` runs advanced in lockstep
(:func:`obsanalysis.runtime.closed_loop.simulate_batch`), after one warm-up run that
compiles. Per alpha and checkout: the solves by the attempt that decided them
(``solver_ran``: ``sqp``, ``sqp-resumed``, ``ipopt``, the shifted plan), the mean SQP
steps a solve, the seconds of solving and of the whole run per run, and the mean tracking
and estimation errors. Each checkout runs in a child process (``--baseline``: a ``git
worktree`` of an earlier commit, :mod:`benchmarks.checkout`), the alphas interleaved.

``--gaps K``: per alpha and checkout, the per-step optimality of the SQP's plans on the
first ``K`` seeds (run one by one): at every step decided by the SQP, first call or
resumed, the same NLP from the same start (``last_args``) also solved by the robust IPOPT
at tol 1e-6, both plans valued by problem (4)'s objective; the relative gaps
``(f - f_ipopt) / |f_ipopt|`` counted (how many steps, the largest, how many above 1e-4
and 1e-3, how many below IPOPT's by more than 1e-8). The resumed steps are the ones a
change of the SQP's globalisation moves, so they are in (``benchmarks.common.step_gaps``
leaves out every retried step).
No timing is asserted anywhere: this is a measurement.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .checkout import child_json

CHILD = r'''
import collections, json, sys, time
import numpy as np
from obsanalysis.runtime.closed_loop import simulate_batch
from obsanalysis.study.sweep import sweep_configs
metric, alpha = sys.argv[1], float(sys.argv[2])
seeds, duration = int(sys.argv[3]), float(sys.argv[4])
cs = sweep_configs("unicycle", "static", metric, [alpha], seeds, {}, duration=duration)
simulate_batch(cs[:1])  # compile and warm up
t = time.perf_counter()
out = simulate_batch(cs)
wall = time.perf_counter() - t
ok = [r for r in out if isinstance(r, tuple)]
ran = collections.Counter(str(x) for r in ok for x in r[1]["solver_ran"])
print(json.dumps({
    "runs": len(ok), "failed": len(out) - len(ok), "ran": dict(ran),
    "mean_iterations": float(np.mean([r[0]["solver"]["mean_iterations"] for r in ok])),
    "solve_ms_per_run": float(np.mean([np.sum(r[1]["solve_ms"]) for r in ok])),
    "wall_ms_per_run": wall / len(cs) * 1e3,
    "tracking_mean": float(np.mean([r[0]["tracking_error"]["mean"] for r in ok])),
    "estimation_mean": float(np.mean([r[0]["estimation_error"]["mean"] for r in ok]))}))
'''


GAPS_CHILD = r'''
import json, sys
import numpy as np
from obsanalysis.runtime.closed_loop import build, resolve, simulate
from obsanalysis.study.sweep import sweep_configs
metric, alpha = sys.argv[1], float(sys.argv[2])
seeds, duration = int(sys.argv[3]), float(sys.argv[4])
gaps, by = [], {}
for c in sweep_configs("unicycle", "static", metric, [alpha], seeds, {}, duration=duration):
    run = resolve(c)
    nm = build(run).nmpc
    ref = build(run.replace(solver="ipopt", tol=1e-6)).nmpc.ipopt  # the same NLP
    nlp_f = ref.get_function("nlp_f")
    solve = nm.solve

    def both(*a, **k):
        res = solve(*a, **k)
        if res.ok and res.solver in ("sqp", "sqp-resumed"):
            args = nm.last_args
            sol = ref(**args)
            if ref.stats()["success"]:
                f_ref = float(sol["f"])
                g = (float(nlp_f(res.plan.ravel(), args["p"])) - f_ref) / max(abs(f_ref), 1e-12)
                gaps.append(g)
                by.setdefault(res.solver, []).append(g)
        return res

    nm.solve = both
    try:
        simulate(c)
    finally:
        del nm.solve
g = np.asarray(gaps)
print(json.dumps({"steps": int(g.size), "max": float(g.max()),
                  "above_1e-4": int(np.sum(g > 1e-4)), "above_1e-3": int(np.sum(g > 1e-3)),
                  "below": int(np.sum(g < -1e-8)),
                  "resumed": {"steps": len(by.get("sqp-resumed", [])),
                              "max": float(max(by.get("sqp-resumed", [0.0])))}}))
'''
"""``--gaps``: the per-step optimality of one checkout's SQP plans (first or resumed)."""


TABLES_CHILD = r'''
import collections, json, sys, time
from obsanalysis.runtime.closed_loop import simulate
from obsanalysis.study.tables import paper, table_configs
ids, seeds = sys.argv[1].split(","), int(sys.argv[2])
by_id = {t["id"]: t for t in paper()["tables"]}
ran, wall, runs, track = collections.Counter(), 0.0, 0, {}
for tid in ids:
    for c in table_configs(by_id[tid], seeds, False, {}):
        simulate(c.replace(duration=5 * c.simulation.dt))  # compile and warm up
        t = time.perf_counter()
        s, a = simulate(c)
        wall += time.perf_counter() - t
        runs += 1
        ran.update(s["solver"]["ran"])
        track[f"{tid} {c.nmpc.alpha:g} {c.scenario.seed}"] = s["tracking_error"]["mean"]
print(json.dumps({"runs": runs, "ran": dict(ran), "wall_s": wall, "tracking_mean": track}))
'''
"""``--tables``: the paper's tables' own runs (e.g. the fish's VII and VIII), one by one."""


def _tables_child(root, tables, seeds) -> dict:
    return child_json(TABLES_CHILD, [tables, seeds], root)


def _checkouts(a) -> dict:
    """``{"today": None, "baseline": root}`` (the baseline with ``--baseline`` only)."""
    return {"today": None, **({"baseline": a.baseline.resolve()} if a.baseline else {})}


def _child(root, metric, alpha, seeds, duration) -> dict:
    return child_json(CHILD, [metric, alpha, seeds, duration], root)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--metric", default="O1")
    ap.add_argument("--alphas", default="0,0.25,0.5,0.75,1")
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--baseline", type=Path, help="another checkout's root (git worktree)")
    ap.add_argument("--gaps", type=int, default=0, metavar="K",
                    help="also the per-step gaps against IPOPT on the first K seeds")
    ap.add_argument("--tables", help="instead: these paper tables' runs (e.g. VII,VIII), "
                    "--seeds of each cell")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    if a.tables:
        return _tables(a)
    alphas = [float(x) for x in a.alphas.split(",")]
    paths = _checkouts(a)
    res: dict = {"metric": a.metric, "seeds": a.seeds, "duration_s": a.duration,
                 "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "alphas": {}}
    for alpha in alphas:
        row = res["alphas"][str(alpha)] = {}
        for name, root in paths.items():
            row[name] = r = _child(root, a.metric, alpha, a.seeds, a.duration)
            handed = sum(v for k, v in r["ran"].items() if k != "sqp")
            print(f"alpha {alpha:<5g} {name:<9} not first-SQP {handed:5d}  "
                  f"ipopt {r['ran'].get('ipopt', 0):4d}  iters {r['mean_iterations']:.2f}  "
                  f"solve {r['solve_ms_per_run']:6.1f} ms/run  wall "
                  f"{r['wall_ms_per_run']:6.1f} ms/run  track {r['tracking_mean']:.3f}  "
                  f"est {r['estimation_mean']:.3f}", flush=True)
            if a.gaps:
                r["gaps"] = gp = child_json(GAPS_CHILD, [a.metric, alpha, a.gaps, a.duration],
                                            root)
                print(f"{'':16} gaps: {gp['steps']} SQP steps ({gp['resumed']['steps']} "
                      f"resumed), max {gp['max']:+.1e}, >1e-4 {gp['above_1e-4']}, >1e-3 "
                      f"{gp['above_1e-3']}, below IPOPT {gp['below']}", flush=True)
    tot = {n: {k: sum(res["alphas"][str(al)][n]["ran"].get(k, 0) for al in alphas)
               for k in ("sqp-resumed", "ipopt", "shifted-plan")} for n in paths}
    res["totals"] = tot
    for n in paths:
        res["totals"][n]["wall_ms_per_run"] = sum(
            res["alphas"][str(al)][n]["wall_ms_per_run"] for al in alphas) / len(alphas)
    print(json.dumps(res["totals"], indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


def _tables(a) -> int:
    """``--tables``: each checkout's runs of the tables, the attempts counted, timed."""
    paths = _checkouts(a)
    res = {"tables": a.tables, "seeds": a.seeds,
           "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    for name, root in paths.items():
        res[name] = r = _tables_child(root, a.tables, a.seeds)
        print(f"{name:<9} {r['runs']} runs  {r['ran']}  {r['wall_s']:.1f} s", flush=True)
    if a.baseline:
        res["wall_ratio_today_over_baseline"] = res["today"]["wall_s"] / res["baseline"]["wall_s"]
        print(f"today / baseline: {res['wall_ratio_today_over_baseline']:.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
