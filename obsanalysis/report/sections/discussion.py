"""The report's discussion, generated from the study's numbers (nothing here is typed in).

:func:`discussion` says where we agree with the paper (claims that hold beyond the
realisation noise), where and why we differ (claims that do not hold or are within
noise, the comparisons they fail on, the size of our estimation errors against the
paper's, where the EKF diverged) and checks the paper's arguments about each metric
(its Sec. III-C, "Discussion of Metrics") against the paths of our runs.
How a model's runs depart from the paper's setting is recorded in the results (its
plant spec's ``departures``, study.json ``models``); nothing here knows a model.
:func:`build_discussion` is the section's builder.

Partial: ``discussion.html.j2``.
"""

from __future__ import annotations

import math

import numpy as np

from ..context import Context, claim_view, study_seeds

PATH_ROW = "path_deviation"


def _mean(values) -> float | None:
    v = [float(x) for x in values or [] if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else None


def _per_seed(t, row: str) -> list:
    """``[[value per seed] per alpha]`` of a table row (seed 0 alone for old studies)."""
    ens = t.raw.get("ensemble") or {}
    got = (ens.get("per_seed") or {}).get(row)
    if got:
        return got
    return [[v] for v in (t.ours.get(row) or [])] if row in t.ours else []


def _alpha_words(alphas, values, fmt="{:.0%}") -> str:
    return ", ".join(f"{fmt.format(v)} at α = {a:g}" for a, v in zip(alphas, values)
                     if v is not None)


def _claim_line(c: dict) -> str:
    n = c.get("seeds") or 1
    held = c.get("held_in")
    rob = f" (in {held} of {n} seeds)" if held is not None and n > 1 else ""
    return f"{c['id']} (Table {c.get('table')}): {c['verdict']}{rob}"


def _failing(c: dict) -> list:
    """The comparisons a claim fails on: those on the wrong side of zero and those within
    noise, the kind that decided the verdict first."""
    comps = c.get("comparisons") or []
    bad = [k for k in comps if k["sign"] in ("below zero", "below 1/2", "not zero")]
    noisy = [k for k in comps if k["sign"] in ("contains zero", "contains 1/2")]
    return bad + noisy if c.get("verdict") == "does not hold" else noisy + bad


def _cmp_words(k: dict) -> str:
    if k["mean"] is None:
        return k["claim"]
    if k["fraction"]:
        return f"{k['claim']}: in {round(k['mean'] * k['n'])} of {k['n']} runs"
    lo = "" if k["lo"] is None else f", 95 % interval {k['lo']:+.3g} to {k['hi']:+.3g}"
    return f"{k['claim']} by {k['mean']:+.3g}{lo}"


def _estimation_ratio(tables) -> tuple[float, int] | None:
    """Median of ours/paper over the estimation-error cells (ensemble means), and count."""
    r = []
    for t in tables:
        ens = (t.raw.get("ensemble") or {}).get("mean") or t.ours
        for key in ("estimation_error_mean", "estimation_error_max"):
            for o, p in zip(ens.get(key) or [], t.paper.get(key) or []):
                if o is not None and p:
                    r.append(o / p)
    return (float(np.median(r)), len(r)) if r else None


def _divergence(tables) -> list[str]:
    """Where the EKF diverged, per table and alpha, and the worst seed's estimation error."""
    out = []
    for t in tables:
        flags = _per_seed(t, "diverged")
        est = _per_seed(t, "estimation_error_mean")
        seeds = (t.raw.get("ensemble") or {}).get("seed_list") or [t.seed]
        for i, a in enumerate(t.alphas):
            f = [x for x in (flags[i] if i < len(flags) else []) if x is not None]
            e = est[i] if i < len(est) else []
            if not f or not any(f):
                continue
            row = flags[i]
            hit = [j for j, x in enumerate(row) if x and j < len(e) and e[j] is not None]
            text = (f"Table {t.id} ({t.target} target, {t.metric}) at α = {a:g}: the EKF "
                    f"diverged in {sum(map(bool, f))} of {len(f)} seeds")
            if hit:  # the diverged seed with the largest mean estimation error
                worst = max(hit, key=lambda j: e[j])
                name = seeds[worst] if worst < len(seeds) else worst
                text += (f" (the worst, seed {name}, has a mean estimation error of "
                         f"{e[worst]:.2g} m)")
            out.append(text)
    return out


def _departures(t, models: dict) -> list:
    """How the runs of table ``t`` depart from the paper's setting (its model's facts in
    study.json ``models``; empty: they follow it)."""
    return list(((models or {}).get(t.model) or {}).get("departures") or [])


def _metric_checks(tables) -> list[dict]:
    """The paper's Sec. III-C arguments per metric, checked on our approach paths (the
    first static-target table of each metric among ``tables``)."""
    by_metric = {}
    for t in tables:
        if t.target == "static":
            by_metric.setdefault(t.metric, t)
    claims = {
        "O1": ("C⁻¹ is bounded by 1, so at α = 0.5 the tracking term dominates far from the "
               "target and the path is straight at first; α ≪ 1 is needed for the metric to "
               "bend it"),
        "O2": ("det(Oₚ)² grows with the range, so it is not dominated by the tracking term: "
               "the path is not straight even at α = 0.5"),
        "O3": ("tr P is small against the squared range, so, like C⁻¹, it is overpowered by "
               "the tracking term at α = 0.5: a straight path, then a tight circle"),
    }
    out = []
    for metric, text in claims.items():
        t = by_metric.get(metric)
        if t is None:
            continue
        dev = [_mean(v) for v in _per_seed(t, PATH_ROW)]
        track = [_mean(v) for v in _per_seed(t, "tracking_error_mean")]
        if not dev or dev[-1] is None:
            continue
        ours = (f"our approach paths deviate from the straight start-to-target line by "
                f"{_alpha_words(t.alphas, dev)} of the initial range (Table {t.id}, mean "
                f"over the seeds); mean tracking error "
                f"{_alpha_words(t.alphas, track, '{:.2f} m')}")
        straight = dev[-1] < 0.1
        agree = straight if metric in ("O1", "O3") else not straight
        out.append({"metric": metric, "paper": text, "ours": ours, "agrees": agree})
    return out


def discussion(study, claims: list, seeds: int, maps: bool = False,
               models: dict | None = None) -> dict | None:
    """Paragraph data for ``id="discussion"``: agreement, differences, metric arguments.

    ``claims`` are the claim views of :func:`obsanalysis.report.context.claim_view`;
    ``maps`` says whether the report has divergence maps to point to; ``models`` the
    study's model facts (study.json ``models``): the sizes of errors and the paper's
    metric arguments are compared on the tables whose runs follow the paper's setting,
    and the tables that depart from it are named with what departs.
    Returns None for a study without tables.
    """
    tables = list(study.tables)
    if not tables:
        return None
    hold = [c for c in claims if c["verdict"] == "holds"]
    differ = [c for c in claims if c["verdict"] in ("does not hold", "within noise")]
    agree = [_claim_line(c) + ": " + (c.get("text") or "") for c in hold]
    diffs = []
    for c in differ:
        why = "; ".join(_cmp_words(k) for k in _failing(c)[:4])
        diffs.append(_claim_line(c) + (f". It rests on: {why}" if why else ""))
    same = [t for t in tables if not _departures(t, models)]
    ratio = _estimation_ratio(same)
    notes = []
    if ratio:
        names = " and ".join(dict.fromkeys(t.model for t in same))
        notes.append(f"Our estimation errors are a median {ratio[0]:.2g} times the paper's "
                     f"over the {ratio[1]} {names} estimation cells: the paper gives neither "
                     f"its noise levels, nor its initial estimate, nor its EKF tuning, so their "
                     f"size is not comparable, only their ordering in α is.")
    div = _divergence(tables)
    where = (" The divergence maps (“Where estimation breaks down”) show where over α, "
             "initial range and noise." if maps else " The command obsanalysis report "
             "--fronts maps where it happens over α, initial range and noise.")
    if div:
        notes.append("The EKF diverged in these cells: " + "; ".join(div) + "." + where)
    else:
        notes.append("No EKF diverged in any run of this study (the paper's Table VI run at "
                     "α = 0.5 did: one realisation of its noise).")
    departing: dict = {}
    for t in tables:
        if _departures(t, models):
            departing.setdefault(t.model, []).append(t)
    for model, group in departing.items():
        what = [d.get("what", "") for d in _departures(group[0], models)]
        ids = " and ".join(f"Table {t.id}" for t in group)
        notes.append(f"The {model} tables depart from the paper's setting in "
                     f"{', '.join(w for w in what if w)} (see the departures listed with "
                     f"{ids}): their numbers are not comparable in detail.")
    return {"seeds": seeds, "quick": bool(study.raw.get("quick")), "agree": agree,
            "differ": diffs, "notes": notes, "metrics": _metric_checks(same),
            "n_hold": len(hold), "n_claims": len(claims)}


def build_discussion(ctx: Context) -> dict | None:
    """Agreement, differences and the paper's metric arguments, from the data."""
    seeds = study_seeds(ctx.study)
    maps = any(sw.has_grid for sw in ctx.extra.get("sweeps") or [])
    return discussion(ctx.study, [claim_view(c, seeds) for c in ctx.study.claims], seeds,
                      maps=maps, models=ctx.study.raw.get("models") or {})
