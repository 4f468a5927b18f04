"""Dense alpha sweeps, seed ensembles, the trade-off front and the divergence map.

The paper judges each metric on one noise realisation and three alphas. A sweep runs a
grid of alphas (and optionally initial ranges and range-noise levels) over N seeds on the
study's executor and cache, and reduces it to:

* the trade-off front: mean tracking error against mean estimation error per alpha
  (mean over seeds with a 95 % t interval), its Pareto-optimal points, and the alpha
  minimising a user-given weighted sum ``w_t * tracking + w_e * estimation``
  (:func:`obsanalysis.stats.pareto_mask`, :func:`obsanalysis.stats.weighted_argmin`);
* the divergence map: the fraction of runs whose EKF diverged per (alpha, initial range,
  range noise).

Running a sweep (the run cache, the executors, writing ``sweep.json``) is
:func:`obsanalysis.study.pipeline.run_sweep`.
"""

from __future__ import annotations

import numpy as np

from .._version import __version__
from ..errors import InputError
from ..settings import Settings, flat_values, make_settings
from ..stats import (
    front_points,
    front_weights,
    pareto_mask,
    positive_mean_ci,
    weighted_argmin,
    weighted_objective,
)

MAX_RUNS = 100_000  # runs in one sweep (configurations are built up front)


def sweep_configs(model: str, target: str, metric: str, alphas, seeds: int, base: dict,
                  ranges=None, noises=None, duration=None) -> list[Settings]:
    """The grid alphas x ranges x noises x seeds as run configurations."""
    from .tables import check_seeds

    check_seeds(seeds)
    total = len(alphas) * len(ranges or [None]) * len(noises or [None]) * seeds
    if total > MAX_RUNS:
        raise InputError(f"the sweep has {total} runs: at most {MAX_RUNS} (fewer alphas, "
                         "ranges, noise levels or seeds)")
    out, seed0 = [], int(flat_values(base).get("seed", 0))
    for a in alphas:
        for r in ranges or [None]:
            for sd in noises or [None]:
                for s in range(seeds):
                    v = {"model": model, "target": target, "metric": metric,
                         "alpha": float(a), "seed": seed0 + s}
                    if r is not None:
                        v["initial_range"] = float(r)
                    if sd is not None:
                        v["range_std"] = float(sd)
                    if duration is not None:  # a str or bool is the settings' to refuse
                        v["duration"] = float(duration) if isinstance(
                            duration, (int, float)) and not isinstance(duration, bool) \
                            else duration
                    out.append(make_settings(base, **v))
    return out


def front(configs, records: dict, weights: dict) -> dict:
    """Reduce a sweep's runs to the front per alpha, the best alpha and the divergence map."""
    groups: dict = {}
    for c in configs:
        rec = records.get(c.key(__version__))
        key = (c.nmpc.alpha, c.scenario.initial_range, c.scenario.range_std)
        groups.setdefault(key, []).append(rec["summary"] if rec else None)
    alphas = sorted({k[0] for k in groups})
    pts = []
    for a in alphas:
        ss = [s for k, v in groups.items() if k[0] == a for s in v if s is not None]
        n_all = sum(len(v) for k, v in groups.items() if k[0] == a)
        if not ss:
            pts.append({"alpha": a, "runs": 0, "missing": n_all})
            continue
        # error norms are positive: an interval inside (0, inf) (stats.positive_mean_ci)
        tm, tlo, thi = positive_mean_ci([s["tracking_error"]["mean"] for s in ss])
        em, elo, ehi = positive_mean_ci([s["estimation_error"]["mean"] for s in ss])
        pts.append({"alpha": a, "runs": len(ss), "missing": n_all - len(ss),
                    "tracking_mean": tm, "tracking_ci95": [tlo, thi],
                    "estimation_mean": em, "estimation_ci95": [elo, ehi],
                    "divergence_fraction": float(np.mean([s["ekf"]["diverged"] for s in ss]))})
    ok = [p for p in pts if p["runs"]]
    # one Pareto filter and objective for sweeps and the report (obsanalysis.stats)
    xy, w = front_points(ok), front_weights(weights)
    for p, f, obj in zip(ok, pareto_mask(xy), weighted_objective(xy, w)):
        p["pareto"] = bool(f)
        p["objective"] = float(obj)
    i = weighted_argmin(xy, w)
    best = None if i is None else ok[i]
    dmap = [{"alpha": k[0], "initial_range": k[1], "range_std": k[2],
             "runs": sum(s is not None for s in v),
             "divergence_fraction": (float(np.mean([s["ekf"]["diverged"] for s in v if s]))
                                     if any(v) else None)}
            for k, v in sorted(groups.items(), key=lambda kv: tuple(
                -1 if x is None else x for x in kv[0]))]
    return {"points": pts, "best": best, "weights": weights, "divergence_map": dmap}
