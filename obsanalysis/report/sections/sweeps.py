"""The dense alpha sweeps (``obsanalysis report --fronts``): per scenario the trade-off
fronts of all its metrics with a recommendation generated from the numbers
(:func:`recommend`), and per sweep that varied initial range or range noise a heat map of
EKF divergence with a sentence of where the estimate survives (:func:`alive_sentence`).
The Pareto set and the weighted objective are those of the sweeps
(:mod:`obsanalysis.stats`).

Partials: ``fronts.html.j2``, ``divergence.html.j2``.
"""

from __future__ import annotations

from ...settings import flatten
from ...stats import (
    front_points,
    front_weights,
    pareto_mask,
    weighted_argmin,
    weighted_objective,
)
from ..context import METRIC_WORDS, MIN_SEEDS, Context
from ..format import alpha as alpha_text
from ..format import measure, number
from ..load import Sweep


def _scenarios(sweeps) -> dict:
    groups: dict = {}
    for sw in sweeps:
        groups.setdefault((sw.label, sw.target), []).append(sw)
    return groups


def _usable(p) -> bool:
    return bool(p.get("runs")) and number(p.get("tracking_mean")) is not None \
        and number(p.get("estimation_mean")) is not None


def _ci_words(mean, ci) -> str:
    lo, hi = (ci or [None, None])[:2] if isinstance(ci, (list, tuple)) else (None, None)
    if number(lo) is None or number(hi) is None or lo == hi:
        return f"{measure(mean)} m"
    return f"{measure(mean)} m (95 % CI {measure(lo)} to {measure(hi)})"


def provisional_words(seeds) -> str:
    """``provisional: 2 seeds, fewer than 8`` for a front or interval on fewer than
    :data:`~obsanalysis.report.context.MIN_SEEDS` seeds per point, else empty."""
    n = min(seeds) if isinstance(seeds, (list, tuple, set)) else seeds
    n = int(n or 1)
    return f"provisional: {n} seed{'s' if n != 1 else ''}, fewer than {MIN_SEEDS}" \
        if n < MIN_SEEDS else ""


def objective(p, weights) -> float:
    """``w_t * mean tracking error + w_e * mean estimation error`` of a sweep point
    (:func:`obsanalysis.stats.weighted_objective`; a weight not given is 1)."""
    return float(weighted_objective(front_points([p]), front_weights(weights))[0])


def _alpha_list(alphas) -> str:
    return ", ".join(alpha_text(a) for a in alphas)


def recommend(model: str, target: str, sweeps, weights: dict, setting: str = "") -> dict | None:
    """The (metric, alpha) minimising the weighted objective over a scenario's sweeps.

    ``sweeps`` are of one setting (initial range and noise: one cell of their grids,
    :func:`build_fronts` groups them so), ``setting`` says which in words. Returns
    ``{"metric", "alpha", "objective", "point", "pareto": [(metric, alpha)],
    "runner_up", "text", "provisional"}``, the sentence generated from these numbers
    alone; None when no point of any sweep has finished runs.
    """
    cands = [(sw.metric, p) for sw in sweeps for p in sw.points if _usable(p)]
    if not cands:
        return None
    order = {sw.metric: i for i, sw in enumerate(sweeps)}
    scored = sorted(cands, key=lambda mp: (objective(mp[1], weights), order[mp[0]],
                                           mp[1]["alpha"]))
    metric, best = scored[0]
    obj = objective(best, weights)
    front = pareto_mask(front_points([p for _m, p in cands]))
    par = sorted(((m, float(p["alpha"])) for (m, p), f in zip(cands, front) if f),
                 key=lambda ma: (order[ma[0]], ma[1]))
    runner = next(((m, p) for m, p in scored if m != metric), None)
    wt, we = float(weights.get("tracking", 1.0)), float(weights.get("estimation", 1.0))
    seeds = sorted({sw.seeds for sw in sweeps})
    n_runs = sum(int(p.get("runs") or 0) for _m, p in cands)
    where = f" ({setting})" if setting else ""
    text = (f"For the {model} with a {target} target{where}, {metric} "
            f"({METRIC_WORDS.get(metric, metric)}) at α = {alpha_text(best['alpha'])} minimises "
            f"{wt:g} × mean tracking error + {we:g} × mean estimation error over the "
            f"{len(cands)} (metric, α) points swept ({n_runs} runs, "
            f"{'/'.join(str(s) for s in seeds)} seed{'s' if seeds != [1] else ''} per grid "
            f"cell): {measure(obj)} m, with mean tracking error "
            f"{_ci_words(best['tracking_mean'], best.get('tracking_ci95'))} and mean "
            f"estimation error {_ci_words(best['estimation_mean'], best.get('estimation_ci95'))}.")
    div = number(best.get("divergence_fraction"))
    if div:
        text += f" Its EKF diverged in {100 * div:.0f} % of the runs."
    if runner is not None:
        r_obj = objective(runner[1], weights)
        rel = (r_obj - obj) / obj if obj else None
        how = ("." if rel is None else " (a tie: within 1 %)." if rel < 0.01
               else f" ({100 * rel:.0f} % more).")
        text += (f" The best of another metric, {runner[0]} at α = "
                 f"{alpha_text(runner[1]['alpha'])}, reaches {measure(r_obj)} m" + how)
    if float(best["alpha"]) == 1.0:
        text += (" At α = 1 the cost has no observability term (pure tracking), so there the "
                 "metric makes no difference.")
        below = next(((m, p) for m, p in scored if float(p["alpha"]) < 1.0), None)
        if below is not None:
            text += (f" The best point that does weigh observability is {below[0]} at "
                     f"α = {alpha_text(below[1]['alpha'])}, with "
                     f"{measure(objective(below[1], weights))} m.")
    by_metric = {}
    for m, a in par:
        by_metric.setdefault(m, []).append(a)
    text += (" Pareto-optimal (no other point has both a lower mean tracking and a lower mean "
             "estimation error): " + "; ".join(f"{m} at α = {_alpha_list(a)}"
                                               for m, a in by_metric.items()) + ".")
    prov = provisional_words(seeds)
    if prov:
        text += f" Provisional: {prov.split(': ', 1)[1]} per point."
    return {"metric": metric, "alpha": float(best["alpha"]), "objective": obj, "point": best,
            "pareto": par, "runner_up": runner, "text": text, "provisional": bool(prov),
            "weights": {"tracking": wt, "estimation": we}}


def _grid_words(sw: Sweep) -> str:
    parts = [f"{sw.seeds} seed{'s' if sw.seeds != 1 else ''}"]
    if sw.ranges:
        parts.append(f"initial ranges {_alpha_list(sw.ranges)} m")
    if sw.noises:
        parts.append(f"range noise {_alpha_list(sw.noises)} m")
    return " × ".join(parts)


def _setting_key(sw: Sweep, cell: dict) -> tuple:
    """What a front can be compared with: the same (initial range, range noise) cell of a
    sweep of the same kind (the same grid of ranges and noise levels, or none), or, for an
    older sweep that pooled its grid, the same grid pooled alike."""
    if cell.get("pooled"):
        return ("pooled",) + sw.kind
    return ("cell", cell.get("initial_range"), cell.get("range_std")) + sw.kind


def setting_words(key: tuple) -> str:
    """A comparison setting in words (empty for the model's own initial range and noise)."""
    if key[0] == "pooled":
        parts = []
        if key[1]:
            parts.append(f"initial ranges {_alpha_list(key[1])} m")
        if key[2]:
            parts.append(f"range noise {_alpha_list(key[2])} m")
        return ("pooled over " + " × ".join(parts) + ": an older sweep that kept no front "
                "per grid cell")
    parts = [f"initial range {key[1]:g} m" if key[1] is not None
             else "the model's own initial state"]
    if key[2] is not None:
        parts.append(f"range noise {key[2]:g} m")
    grid = [f"initial ranges {_alpha_list(key[3])} m" if len(key) > 3 and key[3] else "",
            f"range noise {_alpha_list(key[4])} m" if len(key) > 4 and key[4] else ""]
    grid = [g for g in grid if g]
    if grid:
        parts.append("one cell of a sweep over " + " × ".join(grid))
    return ", ".join(parts)


def _units(group) -> dict:
    """``{setting key: [sweep views]}``: each sweep's fronts per grid cell (a view is the
    sweep with ``points`` and ``best`` of that cell), grouped by setting."""
    import dataclasses

    units: dict = {}
    for sw in group:
        for cell in sw.cells:
            view = dataclasses.replace(sw, points=list(cell.get("points") or []),
                                       best=cell.get("best"))
            units.setdefault(_setting_key(sw, cell), []).append(view)
    return units


def build_fronts(ctx: Context) -> dict | None:
    """Per scenario and setting (a grid cell: initial range and range noise): the
    trade-off fronts of all its metrics and a generated recommendation. Fronts of
    different settings are never compared, nor pooled.

    Left out (None) unless the report was given sweeps (``obsanalysis report --fronts``).
    """
    sweeps = ctx.extra.get("sweeps") or []
    if not sweeps:
        return None
    items = []
    for (model, target), group in _scenarios(sweeps).items():
        units = _units(group)
        for key, views in units.items():
            items.append(_front_item(ctx, model, target, key, views, several=len(units) > 1))
    return {"items": items}


def _front_item(ctx: Context, model: str, target: str, key: tuple, group: list,
                several: bool) -> dict:
    weights = group[0].weights
    mixed = any(sw.weights != weights for sw in group)
    setting = setting_words(key)
    rec = recommend(model, target, group, weights, setting)
    rows = []
    for sw in group:
        ok = [p for p in sw.points if _usable(p)]
        i = weighted_argmin(front_points(ok), front_weights(weights))
        b = None if i is None else ok[i]
        rows.append({"metric": sw.metric, "words": METRIC_WORDS.get(sw.metric, sw.metric),
                     "best": b, "objective": objective(b, weights) if b else None,
                     "missing": [alpha_text(p["alpha"]) for p in sw.points if not _usable(p)],
                     "pareto": [alpha_text(p["alpha"]) for p in ok if p.get("pareto")],
                     "grid": f"{sw.seeds} seed{'s' if sw.seeds != 1 else ''}",
                     "provisional": provisional_words(sw.seeds),
                     "n_alphas": len(sw.points)})
    metrics = ", ".join(sw.metric for sw in group)
    seeds = sorted({sw.seeds for sw in group})
    prov = provisional_words(seeds)
    where = f", {setting}" if setting else ""
    fig = ctx.figure(
        f"Trade-off fronts, {model}, {target} target{where} ({metrics}): mean tracking error "
        f"against mean estimation error over {'/'.join(map(str, seeds))} seed"
        f"{'s' if seeds != [1] else ''} per α (labelled), bars the 95 % intervals"
        + (f" ({prov})" if prov else "") + "; filled points are Pareto-optimal within "
        "their metric, ringed ones over all metrics, the square is the recommendation.",
        "front_figure", {sw.metric: sw.points for sw in group},
        overall=rec["pareto"] if rec else None,
        best=(rec["metric"], rec["alpha"]) if rec else None)
    return {"model": model, "target": target, "setting": setting, "several": several,
            "pooled": key[0] == "pooled", "recommendation": rec, "rows": rows, "figure": fig,
            "weights": weights, "mixed_weights": mixed, "provisional": prov}


def _runs_of_alphas(alphas, alive) -> str:
    """``0–0.5, 1`` for the alphas (sorted grid) whose flag in ``alive`` is set."""
    spans, start = [], None
    for i, ok in enumerate(list(alive) + [False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            a, b = alphas[start], alphas[i - 1]
            spans.append(f"{a:g}" if start == i - 1 else f"{a:g}–{b:g}")
            start = None
    return ", ".join(spans)


def _none_first(v):
    return -1.0 if v is None else float(v)


def alive_sentence(sw: Sweep) -> str:
    """Where the sweep's metric keeps the EKF estimate alive, in words, from its map."""
    cells = [c for c in sw.divergence_map if number(c.get("divergence_fraction")) is not None]
    name = f"{sw.metric} ({METRIC_WORDS.get(sw.metric, sw.metric)})"
    if not cells:
        return f"{name}: no finished runs to judge."
    alphas = sorted({float(c["alpha"]) for c in sw.divergence_map})  # gaps break the spans
    n_runs = sum(int(c.get("runs") or 0) for c in cells)

    def lvl(v, unit=" m"):
        return "the default" if v is None else f"{v:g}{unit}"
    worst = max(cells, key=lambda c: c["divergence_fraction"])
    if worst["divergence_fraction"] == 0:
        return (f"{name}: the EKF kept the estimate in all {n_runs} runs, over α "
                f"{alphas[0]:g}–{alphas[-1]:g}" + (f", initial ranges {_alpha_list(sw.ranges)} m"
                                                   if sw.ranges else "")
                + (f" and range noise {_alpha_list(sw.noises)} m" if sw.noises else "") + ".")
    alive = sum(c["divergence_fraction"] == 0 for c in cells)
    parts = []
    for sd in sorted({c.get("range_std") for c in cells}, key=_none_first):
        for r in sorted({c.get("initial_range") for c in cells}, key=_none_first):
            row = {float(c["alpha"]): c["divergence_fraction"] == 0 for c in cells
                   if c.get("range_std") == sd and c.get("initial_range") == r}
            ok = _runs_of_alphas(alphas, [row.get(a, False) for a in alphas])
            where = f"starting {lvl(r)} away" + (f" with range noise {lvl(sd)}"
                                                 if sw.noises else "")
            parts.append(f"{where}, for {'α = ' + ok if ok else 'no α'}")
    return (f"{name}: no run diverged in {alive} of {len(cells)} grid cells ({n_runs} runs). "
            f"The EKF kept the estimate in every run " + "; ".join(parts) + ". The worst "
            f"cell is α = {worst['alpha']:g}, initial range {lvl(worst.get('initial_range'))}, "
            f"range noise {lvl(worst.get('range_std'))}, where "
            f"{100 * worst['divergence_fraction']:.0f} % of its {worst.get('runs')} runs "
            f"diverged.")


def build_divergence(ctx: Context) -> dict | None:
    """Per sweep that varied initial range or noise: a heat map of EKF divergence, in words too.

    Left out (None) unless the report was given such sweeps.
    """
    sweeps = [sw for sw in ctx.extra.get("sweeps") or [] if sw.has_grid and sw.divergence_map]
    if not sweeps:
        return None
    items = []
    for (model, target), group in _scenarios(sweeps).items():
        for sw in group:
            fig = ctx.figure(
                f"Where the estimate survives, {model}, {target} target, {sw.metric}: the "
                f"percentage of runs whose EKF diverged ({_grid_words(sw)}) for each α and "
                f"initial range; one panel per range-noise level; “–”: no finished run.",
                "divergence_figure", sw.divergence_map)
            items.append({"model": model, "target": target, "metric": sw.metric,
                          "sentence": alive_sentence(sw), "figure": fig})
    return {"items": items,
            "criterion": _criterion(flatten(sweeps[0].raw.get("base_config") or {}))}


def _criterion(config: dict) -> str | None:
    """The divergence test of a run configuration in words, if it records one."""
    try:
        bound = float(config["nees_bound"])
        window = int(config.get("window", config.get("divergence_window")))
        err = float(config.get("error", config.get("divergence_error")))
    except (KeyError, TypeError, ValueError):
        return None
    return (f"NEES above {bound:g} for {window} consecutive steps while the position error "
            f"exceeds {err:g} m")
