"""Fish NMPC per-step solve time over real closed-loop runs (O1 and O2, static target).

Run ``python benchmarks/bench_fish.py [--quick]``. Reports, for each metric, the median
and 95th percentile of the IPOPT solve time per control step, the mean iteration count
and the number of failed solves, using the fish defaults of ``obsanalysis.glider``
(1 s steps, 10 s horizon, 2 RK4 sub-steps per step in the prediction). The first call
also builds the NLP; that time is reported separately as ``build_s``.
"""

from __future__ import annotations

import argparse
import json
import time

from obsanalysis.closed_loop import simulate
from obsanalysis.config import make_config

RUNS = (("O1", 0.6), ("O2", 0.4))


def run(quick: bool = False) -> dict:
    """Benchmark the fish NMPC in closed loop.

    Parameters
    ----------
    quick : bool
        60 s of simulated time per metric instead of the default 300 s.

    Returns
    -------
    dict
        ``{metric: {"alpha", "median_ms", "p95_ms", "mean_iterations", "failures",
        "n_solves", "wall_s"}}`` plus ``"settings"`` (step, horizon, sub-steps).
    """
    out = {}
    config = None
    for metric, alpha in RUNS:
        values = {"model": "fish", "target": "static", "metric": metric, "alpha": alpha}
        if quick:
            values["duration"] = 60.0
        config = make_config(values)
        t0 = time.perf_counter()
        summary, _ = simulate(config)
        s = summary["solver"]
        out[metric] = {"alpha": alpha, "median_ms": s["median_ms"], "p95_ms": s["p95_ms"],
                       "mean_iterations": s["mean_iterations"], "failures": s["failures"],
                       "n_solves": s["n_solves"], "wall_s": time.perf_counter() - t0}
    out["settings"] = {"dt": config.dt, "horizon": config.horizon, "N": config.N,
                       "predict_substeps": config.predict_substeps,
                       "plant_substeps": config.plant_substeps, "solver": config.solver}
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="60 s runs instead of 300 s")
    res = run(quick=ap.parse_args().quick)
    for metric, _ in RUNS:
        r = res[metric]
        print(f"fish {metric} alpha={r['alpha']}: median {r['median_ms']:.1f} ms, "
              f"p95 {r['p95_ms']:.1f} ms, mean iterations {r['mean_iterations']:.1f}, "
              f"failures {r['failures']}/{r['n_solves']}, wall {r['wall_s']:.1f} s")
    print(json.dumps(res["settings"]))
