"""Per-step cost of the UKF and the MHE against the EKF, on the same measurements.

Run ``python -m benchmarks.bench_estimators [--seeds 0,1] [--duration 120] [--repeats 3]
[--windows 5,10,20] [--model unicycle] [--out FILE.json]``.

Per seed, one closed loop driven by the EKF (the unicycle, moving target, O3 at
alpha = 0.5: the paper's divergence cell) is recorded; then every estimator is replayed on
its measurements (:func:`obsanalysis.runtime.replay.replay`) ``repeats`` times in this
process, and the best repeat's median milliseconds per step (update + prediction, the
loop's own timer) is kept, with the estimate's mean and largest error, the mean position
NEES and, for the MHE, its EKF fallbacks. The EKF's replay is the run's own filter (bit
for bit), so the ratio ``UKF / EKF`` compares the two on the same steps. Targets
(the design targets): UKF at most 3x the EKF's step, MHE at most 1 ms a step on the unicycle. The
MHE's window is chosen from the ``--windows`` rows: the smallest whose error is within
noise of the largest's.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from obsanalysis.runtime.closed_loop import resolve, simulate
from obsanalysis.runtime.replay import replay
from obsanalysis.settings import make_settings


def _row(name, outs, ref_ms=None) -> dict:
    ms = [min(o["ms"] for o in per_seed) for per_seed in outs]  # best repeat per seed
    first = [per_seed[0]["out"] for per_seed in outs]
    s = [o["summary"] for o in first]
    row = {"estimator": name, "median_ms_per_step": float(np.median(ms)),
           "mean_error_m": float(np.mean([x["estimation_error"]["mean"] for x in s])),
           "max_error_m": float(np.max([x["estimation_error"]["max"] for x in s])),
           "nees_mean": float(np.mean([x["ekf"]["nees_mean"] or np.inf for x in s])),
           "diverged": int(sum(x["ekf"]["diverged"] for x in s))}
    if ref_ms is not None:
        row["x_ekf"] = row["median_ms_per_step"] / ref_ms
    e = s[0]["estimator"]
    if e["kind"] == "mhe":
        row["fallbacks"] = int(sum(x["estimator"]["fallbacks"] for x in s))
        row["solves"] = int(sum(x["estimator"]["solves"] for x in s))
        row["mean_iterations"] = float(np.mean([x["estimator"]["mean_iterations"] for x in s]))
    return row


def run(seeds=(0, 1), duration=120.0, repeats=3, windows=(5, 10, 20), model="unicycle",
        target="moving", metric="O3", alpha=0.5, solvers=("newton",)) -> dict:
    """The benchmark's results (what ``--out`` writes)."""
    kinds = [("ekf", {"kind": "ekf"}), ("ukf", {"kind": "ukf"})]
    kinds += [(f"mhe W={w} {s}", {"kind": "mhe", "mhe_window": w, "mhe_solver": s})
              for s in solvers for w in windows]
    outs = {name: [] for name, _ in kinds}
    loop_ms = []
    for seed in seeds:
        c = make_settings(model=model, target=target, metric=metric, alpha=alpha,
                          seed=int(seed), duration=duration)
        r = resolve(c)
        summary, arrays = simulate(r)
        loop_ms.append(summary["estimator"]["median_ms"])
        for name, est in kinds:
            e = r.settings.replace(**{k: v for k, v in est.items()}).estimator
            reps = []
            for _ in range(repeats):
                o = replay(r, arrays, e)
                reps.append({"ms": float(np.median(o["estimator_ms"])), "out": o})
            outs[name].append(reps)
    ref = float(np.median([min(o["ms"] for o in reps) for reps in outs["ekf"]]))
    rows = [_row(name, outs[name], ref) for name, _ in kinds]
    return {"case": f"{model} {target} {metric} alpha={alpha:g}, seeds {list(seeds)}, "
                    f"{duration:g} s", "repeats": repeats,
            # None: the EKF's closed loop took the compiled step (not timed apart)
            "ekf_in_the_loop_median_ms": None if None in loop_ms else float(np.median(loop_ms)),
            "rows": rows}


def _table(res: dict) -> str:
    lines = [res["case"], f"{'estimator':<24}{'ms/step':>9}{'x EKF':>7}{'mean err':>10}"
             f"{'max err':>9}{'NEES':>7}{'div':>5}{'fallbacks':>11}"]
    for r in res["rows"]:
        fb = f"{r['fallbacks']}/{r['solves']}" if "fallbacks" in r else ""
        lines.append(f"{r['estimator']:<24}{r['median_ms_per_step']:>9.3f}"
                     f"{r.get('x_ekf', 1):>7.2f}{r['mean_error_m']:>10.4f}"
                     f"{r['max_error_m']:>9.4f}{r['nees_mean']:>7.2f}{r['diverged']:>5}"
                     f"{fb:>11}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--windows", default="5,10,20")
    ap.add_argument("--solvers", default="newton")
    ap.add_argument("--model", default="unicycle")
    ap.add_argument("--target", default="moving")
    ap.add_argument("--metric", default="O3")
    ap.add_argument("--alpha", type=float, default=0.5)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    res = run([int(s) for s in a.seeds.split(",")], a.duration, a.repeats,
              [int(w) for w in a.windows.split(",")], a.model, a.target, a.metric, a.alpha,
              tuple(a.solvers.split(",")))
    print(_table(res))
    if a.out:
        with open(a.out, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
