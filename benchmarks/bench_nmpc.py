"""NMPC per-step solve over real closed-loop runs, against the baselines, with quality check.

Unicycle, static target, O1 (alpha 0.05), O2 (alpha 0.4), O3 (alpha 0.05): the package's
default configuration (``"auto"``: FATROP, NLP compiled and cached), FATROP interpreted
(``"fatrop"``), the robust one (``solver = "ipopt"``), baseline (a) the
plain ``nlpsol``/IPOPT transcription and, for O1, baseline (b) do-mpc. All in the same
closed loop (plant, noise, EKF, start), pooled over several runs after a warm-up.
Fish O1/O2: :func:`benchmarks.bench_fish.run` (default configuration) if present, and
the same runs with ``solver = "ipopt"`` for the ratio and the quality check.
"""

from __future__ import annotations

import importlib
import time

from . import dompc
from .common import closed_loop_stats, config, quality_check, ratio
from .naive import NaiveNMPC

UNICYCLE = (("O1", 0.05), ("O2", 0.4), ("O3", 0.05))
FISH = (("O1", 0.6), ("O2", 0.4))  # as benchmarks/bench_fish.py


def _row(fast, ref):
    fast = dict(fast)
    fast["quality_check"] = quality_check(fast, ref)
    return fast


def run(repeats: int = 3, quick: bool = False) -> dict:
    """Per-step statistics per (model, metric) and configuration; ratios vs the baselines."""
    duration = 4.0 if quick else 120.0
    out: dict = {"unicycle": {}, "fish": {}, "duration_s": duration, "repeats": repeats}
    for metric, alpha in UNICYCLE:
        c = config(model="unicycle", target="static", metric=metric, alpha=alpha,
                   duration=duration)
        ref = closed_loop_stats(c.replace(solver="ipopt"), repeats)
        fast = closed_loop_stats(c, repeats)
        fat = closed_loop_stats(c.replace(solver="fatrop"), repeats)
        naive = closed_loop_stats(c.replace(solver="ipopt"), repeats, make=NaiveNMPC)
        row = {"alpha": alpha, "default": _row(fast, ref), "ipopt": ref,
               "fatrop": _row(fat, ref), "naive_ipopt": _row(naive, ref)}
        row["ratio_vs_naive"] = ratio(naive["median_ms"], fast["median_ms"])
        row["ratio_vs_ipopt"] = ratio(ref["median_ms"], fast["median_ms"])
        if metric == "O1":
            if dompc.available():
                d = closed_loop_stats(c.replace(solver="ipopt"), repeats, make=dompc.DoMPC)
                row["do_mpc"] = _row(d, ref)
                row["do_mpc"]["version"] = dompc.version()
                row["ratio_vs_do_mpc"] = ratio(d["median_ms"], fast["median_ms"])
            else:
                row["do_mpc"] = {"skipped": "do-mpc not installed (pip install -e '.[bench]')"}
        out["unicycle"][metric] = row
    out["fish"] = run_fish(quick)
    return out


def run_fish(quick: bool = False) -> dict:
    """The fish: bench_fish (if present) for the default, and IPOPT on the same runs."""
    try:
        bench_fish = importlib.import_module("benchmarks.bench_fish")
    except ImportError:
        bench_fish = None
    duration = 10.0 if quick else 300.0
    out: dict = {"duration_s": duration}
    fast_runs = None
    if bench_fish is not None and not quick:  # its quick mode is 60 s: too long for a smoke test
        t0 = time.perf_counter()
        fast_runs = bench_fish.run(quick=False)
        out["bench_fish"] = {"wall_s": time.perf_counter() - t0, "result": fast_runs}
    for metric, alpha in FISH:
        c = config(model="fish", target="static", metric=metric, alpha=alpha,
                   duration=duration)
        ref = closed_loop_stats(c.replace(solver="ipopt"), 1)
        fast = closed_loop_stats(c, 1)
        fat = closed_loop_stats(c.replace(solver="fatrop"), 1)
        row = {"alpha": alpha, "default": _row(fast, ref), "ipopt": ref,
               "fatrop": _row(fat, ref),
               "ratio_vs_ipopt": ratio(ref["median_ms"], fast["median_ms"])}
        if fast_runs is not None and metric in fast_runs:
            row["bench_fish_median_ms"] = fast_runs[metric]["median_ms"]
        out[metric] = row
    return out
