"""Fish NMPC per-step solve time over real closed-loop runs (O1 and O2, static target).

Run ``python benchmarks/bench_fish.py [--quick] [--solver auto|ipopt|fatrop] [--check]``.
Reports, for each metric, the median and 95th percentile of the NMPC solve time per
control step, the mean iteration count and the number of failed solves, using the fish
defaults of ``obsanalysis.glider`` (1 s steps, 10 s horizon, 2 RK4 sub-steps per step in
the prediction). The default configuration (``"auto"``) is, on the fish, IPOPT with the
exact Hessian assembled from per-stage functions compiled to C (``"ipopt-stages"`` in
:mod:`obsanalysis.nmpc`); ``--solver ipopt`` measures the robust single-shooting IPOPT
whose exact Hessian CasADi evaluates on the whole rollout. The first call also builds
(and, on a cold cache, compiles) the NLP: a 5-step warm-up run precedes each timed run,
and ``wall_s`` includes it.

``--check`` also runs ``solver = "ipopt"`` on the same closed loops (same seed, noise and
start) and applies the quality check of :mod:`benchmarks.common`: estimation-error
mean/max and tracking-error mean/final within 10 % or 0.02 m, EKF divergence in both or
neither.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from obsanalysis.config import make_config

if __package__ in (None, ""):  # run as a script: make ``benchmarks.common`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RUNS = (("O1", 0.6), ("O2", 0.4))


def run(quick: bool = False, solver: str = "auto", check: bool = False) -> dict:
    """Benchmark the fish NMPC in closed loop.

    Parameters
    ----------
    quick : bool
        60 s of simulated time per metric instead of the default 300 s.
    solver : str
        The NMPC solver of the runs (``"auto"``, the default configuration).
    check : bool
        Also run ``solver = "ipopt"`` and compare the closed loops (quality check).

    Returns
    -------
    dict
        ``{metric: {"alpha", "median_ms", "p95_ms", "mean_iterations", "failures",
        "n_solves", "wall_s"[, "ipopt", "quality_check", "ratio_vs_ipopt"]}}`` plus
        ``"settings"`` (step, horizon, sub-steps, solver).
    """
    from benchmarks.common import closed_loop_stats, quality_check, ratio

    out = {}
    config = None
    for metric, alpha in RUNS:
        values = {"model": "fish", "target": "static", "metric": metric, "alpha": alpha,
                  "solver": solver}
        if quick:
            values["duration"] = 60.0
        config = make_config(values)
        t0 = time.perf_counter()
        fast = closed_loop_stats(config, 1)  # a 5-step warm-up (build, compile), one run
        row = {"alpha": alpha, "median_ms": fast["median_ms"], "p95_ms": fast["p95_ms"],
               "mean_iterations": fast["mean_iterations"], "failures": fast["failures"],
               "n_solves": fast["steps_per_run"], "wall_s": time.perf_counter() - t0}
        if check:
            ref = closed_loop_stats(config.replace(solver="ipopt"), 1)
            row["ipopt"] = ref
            row["quality_check"] = quality_check(fast, ref)
            row["ratio_vs_ipopt"] = ratio(ref["median_ms"], row["median_ms"])
        out[metric] = row
    out["settings"] = {"dt": config.dt, "horizon": config.horizon, "N": config.N,
                       "predict_substeps": config.predict_substeps,
                       "plant_substeps": config.plant_substeps, "solver": config.solver}
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="60 s runs instead of 300 s")
    ap.add_argument("--solver", default="auto", help="NMPC solver (default: auto)")
    ap.add_argument("--check", action="store_true",
                    help="also run solver=ipopt and apply the quality check")
    ap.add_argument("--json", help="write the results to this file")
    a = ap.parse_args()
    res = run(quick=a.quick, solver=a.solver, check=a.check)
    for metric, _ in RUNS:
        r = res[metric]
        print(f"fish {metric} alpha={r['alpha']} ({a.solver}): median {r['median_ms']:.1f} ms, "
              f"p95 {r['p95_ms']:.1f} ms, mean iterations {r['mean_iterations']:.1f}, "
              f"failures {r['failures']}/{r['n_solves']}, wall {r['wall_s']:.1f} s")
        if a.check:
            q, ref = r["quality_check"], r["ipopt"]
            print(f"  ipopt: median {ref['median_ms']:.1f} ms, p95 {ref['p95_ms']:.1f} ms, "
                  f"mean iterations {ref['mean_iterations']:.1f}; "
                  f"{r['ratio_vs_ipopt']:.1f}x faster; quality check "
                  f"{'passes' if q['passes'] else 'FAILS'}")
            for key, st in q["stats"].items():
                print(f"    {key}: {st['value']:.4f} vs {st['reference']:.4f} "
                      f"(tol {st['tolerance']:.4f}) {'ok' if st['ok'] else 'FAIL'}")
    print(json.dumps(res["settings"]))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1)
