"""Paths and estimates of the runs: per model and scenario the vehicle's path and the
target's (and the depth-like position state over time when the model has one), and
every estimated state against the truth with its 2-sigma band from ``P``, drawn from the
runs' own ``trajectory.npz``. A study shows one table per scenario at its alphas; a
sweep a few representative alphas (smallest, middle, largest) of its first grid cell.

Which states are drawn follows the files (:func:`obsanalysis.report.figures.estimate_layout`):
a full estimate ``x_est`` (K+1, n) with ``P`` (K+1, n, n) gives every state, the
planar-position form (two columns, 2 x 2 ``P``) the position states only.

Partial: ``trajectories.html.j2``.
"""

from __future__ import annotations

from .. import figures as F
from ..context import Context, model_facts
from ..load import Run

REPRESENTATIVE = 3  # alphas drawn per sweep
ARRAYS = ("t", "x_true", "x_est", "P", "tracker", "target")


def _slim(tr: dict) -> dict:
    """The arrays the two figures read (the cache key digests only these)."""
    return {k: tr[k] for k in ARRAYS if k in tr}


def _representative(alphas: list) -> list:
    a = sorted(set(alphas))
    if len(a) <= REPRESENTATIVE:
        return a
    return [a[0], a[len(a) // 2], a[-1]]


def _traces(pairs) -> tuple[list, list]:
    """``(traces, missing alphas)`` of ``[(alpha, Run or None)]``."""
    traces, missing = [], []
    for a, run in pairs:
        tr = run.trajectory() if isinstance(run, Run) and run.ok else None
        if tr is None:
            missing.append(a)
        else:
            traces.append((f"α = {a:g}", _slim(tr)))
    return traces, missing


def _estimated_words(traces, names) -> str:
    lays = [F.estimate_layout(tr) for _l, tr in traces]
    cols = next((lay["columns"] for lay in lays if lay is not None), None)
    if cols is None:
        return "The runs' files hold no estimate that can be drawn."
    drawn = [names[j] if j < len(names) else f"x{j + 1}" for j in cols]
    if len(cols) == len(names) and len(names) != 2:
        return f"The runs' files hold the full estimate: every state is drawn ({', '.join(drawn)})."
    rest = [n for n in names if n not in drawn]
    return (f"The runs' files hold the estimate of the planar position only, so {', '.join(drawn)} "
            f"are drawn" + (f"; {', '.join(rest)} are not recorded as estimates" if rest else "")
            + ".")


def _item(ctx: Context, title: str, where: str, facts: dict, traces, missing, summary) -> dict:
    names = list(facts.get("states") or (summary or {}).get("config", {}).get("state_names")
                 or [])
    units = {str(k): str(v) for k, v in (facts.get("units") or {}).items()}
    pos = list(facts.get("position") or [])
    depth = names.index(pos[2]) if len(pos) > 2 and pos[2] in names else None
    depth_label = (f"{pos[2]} ({units[pos[2]]})" if depth is not None and units.get(pos[2])
                   else pos[2] if depth is not None else None)
    note = (" Missing runs (not drawn): " + ", ".join(f"α = {a:g}" for a in missing) + "."
            if missing else "")
    figs = []
    if traces:
        figs.append(ctx.figure(
            f"Paths, {where}: the vehicle for each α and the target in the plane (equal axes; "
            f"circles mark the start, squares the end, the star the target)"
            + (f", and the depth-like state {pos[2]} over time" if depth is not None else "")
            + "." + note, "trajectory_figure", traces, depth, depth_label))
        figs.append(ctx.figure(
            f"Estimates against the truth, {where}: each estimated state (colour) with its "
            f"band ± 2√P_jj from the filter's covariance (shaded) over the true state (wide grey "
            f"line), "
            f"one column per α." + note, "estimates_figure", traces, names, units))
    return {"title": title, "figures": figs, "estimated": _estimated_words(traces, names)
            if traces else "", "missing": missing, "empty": not traces}


def build_trajectories(ctx: Context) -> dict | None:
    """Per study scenario and per sweep: paths and estimates (see the module docstring);
    None when the report has neither."""
    items = []
    seen = set()
    for t in ctx.study.tables:
        if (t.model, t.target) in seen:
            continue
        seen.add((t.model, t.target))
        traces, missing = _traces([(a, t.run_for(a)) for a in t.alphas])
        facts = model_facts(ctx.study, t.model)
        name = str(facts.get("name") or t.model)
        first = next((r for r in t.runs if r.ok), None)
        items.append(_item(ctx, f"{name}, {t.target} target (Table {t.id}, {t.metric})",
                           f"Table {t.id}, {name}, {t.target} target, {t.metric}", facts,
                           traces, missing, first.summary if first else None))
    for sw in ctx.extra.get("sweeps") or []:
        cells = sw.cells
        cell = (cells[0].get("initial_range"), cells[0].get("range_std")) if cells and \
            not cells[0].get("pooled") else None
        refs = sw.run_refs(cell=cell)
        alphas = _representative([r.alpha for r in refs if r.alpha is not None])
        pairs = [(a, next((r for r in refs if r.alpha is not None
                           and abs(r.alpha - a) < 1e-12 and r.ok), None)) for a in alphas]
        traces, missing = _traces(pairs)
        where_cell = ""
        if cell is not None and cell != (None, None):
            parts = [f"initial range {cell[0]:g} m" if cell[0] is not None else "",
                     f"range noise {cell[1]:g} m" if cell[1] is not None else ""]
            where_cell = ", " + ", ".join(p for p in parts if p)
        first = next((r for r in refs if r.ok), None)
        title = f"{sw.label}, {sw.target} target, {sw.metric} sweep{where_cell}"
        item = _item(ctx, title, f"{sw.label}, {sw.target} target, {sw.metric} sweep"
                     f"{where_cell}, seed {first.seed if first else '–'}", sw.facts,
                     traces, missing, first.summary if first else None)
        if not refs:
            item["estimated"] = ("This sweep's file records no run directories (an older "
                                 "sweep): run it again to draw its paths and estimates.")
        items.append(item)
    return {"items": items} if items else None
