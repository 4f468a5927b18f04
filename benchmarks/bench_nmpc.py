"""NMPC per-step solve over real closed-loop runs, against the baselines, with quality check.

Unicycle, static target, O1 (alpha 0.05), O2 (alpha 0.4), O3 (alpha 0.05): the package's
default configuration (``"auto"``: FATROP, NLP compiled and cached), FATROP interpreted
(``"fatrop"``), the robust one (``solver = "ipopt"``), baseline (a) the
plain ``nlpsol``/IPOPT transcription and, for O1, baseline (b) do-mpc. All in the same
closed loop (plant, noise, EKF, start), pooled over several runs after a warm-up.
Fish O1/O2: :func:`benchmarks.bench_fish.run` with ``check``, i.e. the default
configuration and ``solver = "ipopt"`` at ``tol = 1e-6`` over seeds 0..7 with the ensemble
non-inferiority check (:func:`benchmarks.common.ensemble_quality_check`; one run proves
nothing on the fish, see :data:`benchmarks.common.ENSEMBLE_NOTE`), plus the previous
default, ``solver = "ipopt-stages"``, over the same seeds against the same IPOPT ensemble.
"""

from __future__ import annotations

from . import bench_fish, dompc
from .common import (
    ENSEMBLE_SEEDS,
    closed_loop_stats,
    compare_runs,
    config,
    quality_check,
    ratio,
    seed_runs,
)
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
    """The fish: ensembles of the default, IPOPT and ``"ipopt-stages"``, with the check.

    Parameters
    ----------
    quick : bool
        10 s runs and :data:`benchmarks.bench_fish.QUICK_SEEDS` seeds: a smoke test whose
        checks are marked not conclusive. Otherwise 300 s runs, 8 seeds.

    Returns
    -------
    dict
        ``{"duration_s", "seeds", metric: {"alpha", "default", "ipopt", "ipopt_stages",
        "ratio_vs_ipopt", "ratio_ipopt_stages_vs_ipopt"}}``; ``"default"`` and
        ``"ipopt_stages"`` carry ``"quality_check"`` (the ensemble check) and
        ``"per_run_check_seed0"``. The default's runs are timed serially in this process,
        the others' seed 0 alone in this process and their other seeds on a 2-process
        pool.
    """
    duration = 10.0 if quick else 300.0
    seeds = bench_fish.QUICK_SEEDS if quick else ENSEMBLE_SEEDS
    res = bench_fish.run(check=True, seeds=seeds, duration=duration)
    out: dict = {"duration_s": duration, "seeds": seeds}
    for metric, alpha in FISH:
        r = res[metric]
        ref = r["ipopt"]
        fast = {k: v for k, v in r.items()
                if k not in ("ipopt", "alpha", "ratio_vs_ipopt", "seeds")}
        c = config(model="fish", target="static", metric=metric, alpha=alpha,
                   duration=duration, solver="ipopt-stages")
        prev = seed_runs(c, seeds, jobs=2)
        prev.update(compare_runs(prev, ref, res["settings"]["conclusive"]))
        out[metric] = {"alpha": alpha, "default": fast, "ipopt": ref, "ipopt_stages": prev,
                       "ratio_vs_ipopt": r["ratio_vs_ipopt"],
                       "ratio_ipopt_stages_vs_ipopt": ratio(ref["median_ms"],
                                                            prev["median_ms"])}
    return out
