"""What bounding every solve costs: the closed loop under the watchdog against inline.

``python -m benchmarks.bench_watchdog [--pairs 5] [--duration 120]`` runs the same
unicycle closed loop (static target, O1, alpha 0.05, default solver) alternately with
the watchdog (the default: the loop in a worker thread, solves bounded by
``solve_time_limit``) and inline (``watchdog.drive`` with no limit, as before), and
prints the medians of the per-step solve time and of the run's wall time, with their
ratio. The machine is shared: compare within the run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from obsanalysis.nmpc import watchdog
from obsanalysis.runtime import closed_loop
from obsanalysis.settings import make_settings


def _run(c, inline: bool) -> tuple[float, float]:
    real = watchdog.drive
    if inline:
        closed_loop.drive = lambda steps, solve, rescue, limit: real(steps, solve, rescue,
                                                                     None)
    try:
        t0 = time.perf_counter()
        summary, arrays = closed_loop.simulate(c)
        wall = time.perf_counter() - t0
    finally:
        closed_loop.drive = real
    return float(np.median(arrays["solve_ms"])), wall


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--duration", type=float, default=120.0)
    a = ap.parse_args(argv)
    c = make_settings(**{"model": "unicycle", "metric": "O1", "alpha": 0.05,
                     "duration": a.duration})
    closed_loop.simulate(c)  # build and warm up
    res = {"watchdog": [], "inline": []}
    for _ in range(a.pairs):
        for mode in ("watchdog", "inline"):
            res[mode].append(_run(c, mode == "inline"))
    out = {}
    for mode, v in res.items():
        solve, wall = np.array(v).T
        out[mode] = {"solve_median_ms": float(np.median(solve)),
                     "wall_median_s": float(np.median(wall))}
        print(f"{mode:9} solve median {out[mode]['solve_median_ms']:.3f} ms/step, "
              f"run wall median {out[mode]['wall_median_s']:.2f} s")
    r = out["watchdog"]["wall_median_s"] / out["inline"]["wall_median_s"]
    print(f"watchdog / inline wall time: {r:.3f} ({a.pairs} pairs, {a.duration:g} s runs)")
    out["ratio_wall"] = r
    return out


if __name__ == "__main__":
    main()
