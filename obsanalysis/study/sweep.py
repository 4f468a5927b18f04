"""Dense alpha sweeps, seed ensembles, the trade-off front and the divergence map.

The paper judges each metric on one noise realisation and three alphas. A sweep runs a
grid of alphas (and optionally initial ranges and range-noise levels) over N seeds on the
study's executor and cache, and reduces it to:

* the trade-off front: mean tracking error against mean estimation error per alpha
  (mean over seeds with a 95 % t interval), its Pareto-optimal points, and the alpha
  minimising a user-given weighted sum ``w_t * tracking + w_e * estimation``;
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
from ..stats import positive_mean_ci
from ..textvalues import parse_assignments, parse_number

MAX_POINTS = 1001
MAX_RUNS = 100_000  # runs in one sweep (configurations are built up front)


def parse_grid(spec: str, what: str, lo: float | None = None, hi: float | None = None):
    """``start:stop:count`` (inclusive, evenly spaced) or a comma list of numbers."""
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"{what} needs a value such as 0:1:21 or 0.1,0.5")
    s = spec.replace(" ", "")
    if ":" in s:
        parts = s.split(":")
        if len(parts) != 3:
            raise InputError(f"{what}: {spec!r} is not start:stop:count")
        a, b = parse_number(parts[0], what), parse_number(parts[1], what)
        try:
            n = int(parts[2])
        except ValueError:
            raise InputError(f"{what}: count {parts[2]!r} is not an integer") from None
        if not 1 <= n <= MAX_POINTS:
            raise InputError(f"{what}: count must be between 1 and {MAX_POINTS}, not {n}")
        if n == 1 and a != b:
            raise InputError(f"{what}: a single point needs start == stop")
        values = list(np.linspace(a, b, n))
    else:
        values = [parse_number(p, what) for p in s.split(",") if p != ""]
        if not values or len(values) != len(s.split(",")):
            raise InputError(f"{what}: {spec!r} has an empty entry")
    values = [round(float(v), 12) for v in values]
    for v in values:
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            lo_t = "-inf" if lo is None else f"{lo:g}"
            hi_t = "inf" if hi is None else f"{hi:g}"
            raise InputError(f"{what}: {v:g} is outside [{lo_t}, {hi_t}]")
    if len(set(values)) != len(values):
        raise InputError(f"{what}: {spec!r} repeats a value")
    return values


def check_grid(values, what: str, lo: float | None = None, hi: float | None = None,
               empty: bool = False) -> list | None:
    """A grid given as a list (the Python API) checked as :func:`parse_grid` checks a
    string: real numbers (not bools or strings), within ``[lo, hi]``, no repeats, at least
    one (``empty``: an empty list is None, no grid)."""
    import math
    from numbers import Real

    if not isinstance(values, (list, tuple)) and not (
            isinstance(values, np.ndarray) and values.ndim == 1):
        raise InputError(f"{what} must be a list of numbers or a string such as 0:1:21, "
                         f"not {values!r}")
    values = list(values)
    if not values:
        if empty:
            return None
        raise InputError(f"{what}: give at least one value")
    for v in values:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, Real) or \
                not math.isfinite(float(v)):
            raise InputError(f"{what}: {v!r} is not a number")
    out = [round(float(v), 12) for v in values]
    for v in out:
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            lo_t = "-inf" if lo is None else f"{lo:g}"
            hi_t = "inf" if hi is None else f"{hi:g}"
            raise InputError(f"{what}: {v:g} is outside [{lo_t}, {hi_t}]")
    if len(set(out)) != len(out):
        raise InputError(f"{what}: {values!r} repeats a value")
    return out


def parse_weights(spec: str | None) -> dict:
    """``tracking=1,estimation=4`` -> weights of the combination to minimise."""
    w = {"tracking": 1.0, "estimation": 1.0}
    if not spec:
        return w
    given = parse_assignments(spec, "--weights")
    unknown = sorted(set(given) - set(w))
    if unknown:
        raise InputError(f"--weights: {', '.join(unknown)} is not tracking=W or estimation=W")
    if any(v < 0 for v in given.values()):
        raise InputError("--weights must be non-negative")
    w.update(given)
    if w["tracking"] == 0 and w["estimation"] == 0:
        raise InputError("--weights: at least one weight must be positive")
    return w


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


def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """Which points are not dominated (smaller is better in both coordinates)."""
    flags = []
    for i, (a, b) in enumerate(points):
        dominated = any((c <= a and d <= b) and (c < a or d < b)
                        for j, (c, d) in enumerate(points) if j != i)
        flags.append(not dominated)
    return flags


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
    flags = pareto([(p["tracking_mean"], p["estimation_mean"]) for p in ok])
    for p, f in zip(ok, flags):
        p["pareto"] = f
        p["objective"] = (weights["tracking"] * p["tracking_mean"]
                          + weights["estimation"] * p["estimation_mean"])
    best = min(ok, key=lambda p: p["objective"]) if ok else None
    dmap = [{"alpha": k[0], "initial_range": k[1], "range_std": k[2],
             "runs": sum(s is not None for s in v),
             "divergence_fraction": (float(np.mean([s["ekf"]["diverged"] for s in v if s]))
                                     if any(v) else None)}
            for k, v in sorted(groups.items(), key=lambda kv: tuple(
                -1 if x is None else x for x in kv[0]))]
    return {"points": pts, "best": best, "weights": weights, "divergence_map": dmap}
