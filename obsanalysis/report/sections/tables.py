"""The paper's tables: each reproduced beside the paper's numbers with its claims and
figures (and the run in the paper's own setting), the ensemble over seeds (mean and 95 %
interval per cell, where the paper's value falls, EKF divergence) and the trade-off of the
table runs per scenario.

Partials: ``tables.html.j2``, ``ensembles.html.j2``, ``tradeoff.html.j2``.
"""

from __future__ import annotations

from ..compare import RATIO, ROW_LABELS, compare_table
from ..context import (
    METRIC_WORDS,
    Context,
    claim_view,
    model_facts,
    scenario,
    study_seeds,
)
from ..format import number
from ..load import Table

METRIC_NAMES = {"O1": r"O_1 = -C^{-1}", "O2": r"O_2 = -\det(\mathcal{O}_p)^2",
                "O3": r"O_3 = \operatorname{tr} P", "O4": r"O_4 = -\lambda_{\min}(W_o)"}


def _traces(t: Table):
    traces, missing = [], []
    for a in t.alphas:
        run = t.run_for(a)
        tr = run.trajectory() if run else None
        if tr is None:
            missing.append(a)
        else:
            traces.append((f"α = {a:g}", tr))
    return traces, missing


def _missing_note(missing) -> str:
    return (" Missing runs (not drawn): " + ", ".join(f"α = {a:g}" for a in missing) + "."
            if missing else "")


def _table_figures(ctx: Context, t: Table) -> list:
    traces, missing = _traces(t)
    if not traces:
        return []
    note = _missing_note(missing)
    paper_fig = f" (the paper's Fig. {t.figure})" if t.figure else ""
    where = f"Table {t.id}: {scenario(t)}"
    names = model_facts(ctx.study, t.model).get("input_labels") or t.raw.get("input_names")
    return [
        ctx.figure(f"Paths of the tracker for each α, {where}{paper_fig}; circles mark the "
                   f"start, squares the end, the star the target; equal axes." + note,
                   "paths_figure", traces),
        ctx.figure(f"Estimation error ‖p − p̂‖ with the EKF's bound 2√(tr P) (shaded; tr P is "
                   f"the expected squared error norm, so this is twice its RMS) and tracking "
                   f"error ‖τₑ‖ over time, {where}." + note, "errors_figure", traces),
        ctx.figure(f"Observability along the path, {where}: the three metrics C⁻¹, det(Oₚ)², "
                   f"tr P and the rank margin σ_min(Oₚ) at the true state (zero means Oₚ has "
                   f"lost rank)." + note, "observability_figure", traces),
        ctx.figure(f"Applied inputs against their bounds, {where}." + note, "inputs_figure",
                   traces, names),
    ]


def _paper_setting(ctx: Context, t: Table) -> dict | None:
    """The run of table ``t``'s model in the paper's own setting beside ours (study.json
    ``paper_setting``, :func:`obsanalysis.study.pipeline.paper_setting_plan`): numbers, paths
    and errors of both; None when the study has none for this table."""
    from ..load import load_run

    rec = next((r for r in ctx.study.raw.get("paper_setting") or []
                if isinstance(r, dict) and r.get("table") == t.id), None)
    if rec is None:
        return None
    rows, traces = [], []
    for which, ref, label in (("our_setting", "ours_run", "ours (the defaults)"),
                              ("paper_setting", "paper_run", "the paper's setting")):
        s = rec.get(which) or {}
        run = load_run(ctx.study.path, rec.get(ref), rec.get("alpha"))
        summ = (run.summary or {}) if run.ok else {}
        setting = f"{number(s.get('dt')) or 0:g} s / {number(s.get('horizon')) or 0:g} s"
        rows.append({"label": label, "setting": setting,
                     "track_mean": (summ.get("tracking_error") or {}).get("mean"),
                     "track_min": (summ.get("tracking_error") or {}).get("min"),
                     "est_mean": (summ.get("estimation_error") or {}).get("mean"),
                     "failures": (summ.get("solver") or {}).get("failures", "–")
                     if run.ok else run.status})
        tr = run.trajectory() if run.ok else None
        if tr is not None:
            traces.append((f"{label}: {setting}", tr))
    ours, paper = rows
    text = (f"One cell of Table {t.id} ({t.metric}, α = {rec.get('alpha')}, seed "
            f"{rec.get('seed')}) run twice: with our step and horizon and with the paper's "
            f"({paper['setting']}), everything else equal.")
    if ours["track_mean"] is not None and paper["track_mean"] is not None:
        text += (f" The mean tracking error is {paper['track_mean']:.2f} m in the paper's "
                 f"setting against {ours['track_mean']:.2f} m in ours.")
    figures = []
    if traces:
        where = f"Table {t.id}, α = {rec.get('alpha')}, seed {rec.get('seed')}"
        figures = [
            ctx.figure(f"Paths in our setting and in the paper's ({paper['setting']}), "
                       f"{where}; circles mark the start, squares the end, the star the "
                       f"target; equal axes.", "paths_figure", traces),
            ctx.figure(f"Estimation and tracking error over time in our setting and in the "
                       f"paper's, {where}.", "errors_figure", traces)]
    return {"alpha": rec.get("alpha"), "seed": rec.get("seed"), "rows": rows,
            "text": text, "figures": figures}


def build_tables(ctx: Context) -> dict:
    """Per paper table: the comparison, the claims about it and its figures."""
    claims_by_table = {}
    seeds = study_seeds(ctx.study)
    for c in ctx.study.claims:
        claims_by_table.setdefault(str(c.get("table")), []).append(claim_view(c, seeds))
    items = []
    for t in ctx.study.tables:
        bad = [r for r in t.runs if not r.ok]
        items.append({
            "id": t.id, "table": t, "scenario": scenario(t),
            "metric_tex": ctx.math(METRIC_NAMES.get(t.metric, t.metric)),
            "metric_words": METRIC_WORDS.get(t.metric, t.metric),
            "rows": compare_table(t.ours, t.paper, len(t.alphas)),
            "claims": claims_by_table.get(t.id, []),
            "bad_runs": bad,
            "missing_alphas": [a for a in t.alphas if t.run_for(a) is None],
            "figures": _table_figures(ctx, t),
            "seed": t.seed, "departures": model_facts(ctx.study, t.model).get("departures"),
            "paper_setting": _paper_setting(ctx, t),
        })
    if not items:
        return None
    return {"items": items, "ratio": RATIO, "seeds": seeds}


def build_tradeoff(ctx: Context) -> dict | None:
    """Per scenario (model, target): mean tracking vs mean estimation error per metric."""
    groups: dict = {}
    for t in ctx.study.tables:
        groups.setdefault((t.model, t.target), []).append(t)
    out = []
    for (model, target), tables in groups.items():
        def pts(which, tables=tables):
            out = {}
            for t in tables:
                rows = t.paper if which == "paper" else ours_rows(t)
                out[t.metric] = list(zip(t.alphas, (rows.get("estimation_error_mean")
                                                    or [None] * len(t.alphas)),
                                         (rows.get("tracking_error_mean")
                                          or [None] * len(t.alphas))))
            return out
        ids = ", ".join(f"Table {t.id}" for t in tables)
        n = study_seeds(ctx.study)
        ours = f"ours (mean over {n} seeds)" if n > 1 else "ours (one realisation)"
        out.append(ctx.figure(f"Trade-off, {model}, {target} target ({ids}): mean tracking "
                              f"error against mean estimation error, one point per α, one curve "
                              f"per metric; filled: {ours}, hollow: the paper (one run each).",
                              "tradeoff_figure", pts("ours"), pts("paper")))
    return {"figures": out} if out else None


def ours_rows(t: Table) -> dict:
    """Our rows of a table: the ensemble means of a multi-seed study, else the one run."""
    return t.ensemble["mean"] if t.ensemble else t.ours


def _interval_cell(mean, ci, paper) -> dict:
    """A table cell of an ensemble: mean, 95 % interval and where the paper's value falls."""
    mean, paper = number(mean), number(paper)
    lo, hi = (number(ci[0]), number(ci[1])) if isinstance(ci, (list, tuple)) and len(ci) == 2 \
        else (None, None)
    inside = None
    if paper is not None and lo is not None and hi is not None:
        inside = lo <= paper <= hi
    return {"mean": mean, "lo": lo, "hi": hi, "paper": paper, "inside": inside,
            "missing": mean is None}


def build_ensembles(ctx: Context) -> dict | None:
    """Per table: mean and 95 % CI over the seeds, EKF divergence, the paper inside or not.

    Left out (None) for a single-seed study: there is no interval to place the paper in.
    """
    seeds = study_seeds(ctx.study)
    tables = [t for t in ctx.study.tables if t.ensemble]
    if seeds <= 1 or not tables:
        return None
    items, n_in, n_cmp = [], 0, 0
    for t in tables:
        ci = t.ensemble.get("ci95") or {}
        rows = []
        for key, (quantity, stat) in ROW_LABELS.items():
            means = list(t.ensemble["mean"].get(key) or []) + [None] * len(t.alphas)
            cis = list(ci.get(key) or []) + [None] * len(t.alphas)
            paper = list(t.paper.get(key) or []) + [None] * len(t.alphas)
            cells = [_interval_cell(means[i], cis[i], paper[i]) for i in range(len(t.alphas))]
            n_cmp += sum(c["inside"] is not None for c in cells)
            n_in += sum(c["inside"] is True for c in cells)
            rows.append({"quantity": quantity, "stat": stat, "cells": cells})
        div = list(t.raw.get("divergence_fraction") or []) + [None] * len(t.alphas)
        runs = [sum(r.ok and r.alpha is not None and abs(r.alpha - a) < 1e-12 for r in t.runs)
                for a in t.alphas]
        items.append({"id": t.id, "table": t, "scenario": scenario(t), "rows": rows,
                      "diverged": [number(d) for d in div[:len(t.alphas)]], "runs": runs,
                      "wilson": _divergence_wilson(t, div, runs),
                      "basis": (list(t.ensemble.get("basis") or []) + [None] * len(t.alphas))
                      [:len(t.alphas)]})
    claims = [claim_view(c, seeds) for c in ctx.study.claims]
    from .sweeps import provisional_words

    return {"items": items, "seeds": seeds, "inside": n_in, "compared": n_cmp,
            "provisional": provisional_words(seeds), "claims": claims,
            "interval": tables[0].ensemble.get("interval") or "95 % interval",
            "rule": next((c["rule_words"] for c in claims if c.get("rule_words")), None)}


def _divergence_wilson(t: Table, div, runs) -> list:
    """Per alpha the 95 % Wilson interval of the diverged fraction (``[lo, hi]`` or None):
    the study's, else from the fraction and the run count."""
    from ...stats import wilson

    given = t.ensemble.get("divergence") or []
    out = []
    for i in range(len(t.alphas)):
        g = given[i] if i < len(given) and isinstance(given[i], dict) else {}
        w = g.get("wilson95")
        if isinstance(w, (list, tuple)) and len(w) == 2 and None not in w:
            out.append([number(w[0]), number(w[1])])
            continue
        f, n = number(div[i]), runs[i]
        out.append(list(wilson(round(f * n), n)) if f is not None and n else None)
    return out
