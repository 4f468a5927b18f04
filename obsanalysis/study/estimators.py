"""Is the divergence the filter's fault? The paper's divergence cells under three estimators.

The paper's O3 runs at alpha = 0.5 diverge (Tables III and VI), and so do some of Table V's
(O2, moving target). With one estimator a divergence cannot be told apart: too little
information along the path, or the EKF's linearisation on it. Per cell (:data:`CELLS`)
and seed ``s = 0 .. S-1`` (the study's paired seeds):

(a) **closed loop**: the loop driven by each estimator (``[estimator] kind``): its own
    path, its own divergence;
(b) **replay**: the EKF-driven run's measurements fed to each other estimator
    (:func:`obsanalysis.runtime.replay.replay`): the same path, another filter.

Each estimator's divergence fraction ``k / n`` is given with its 95 % Wilson interval
(:func:`obsanalysis.stats.wilson`), with the error statistics and mean NEES of its runs.
The verdict of a cell rests on the seeds whose EKF-driven loop diverged (``D``), judged
on their replays: a seed's divergence is **the path's** when every other estimator also
diverges on its measurements, **the EKF's** when some other estimator stays consistent on
them (neither diverged nor inconsistent: the NEES never stays above its bound), and
**unclear** otherwise. The cell's verdict is ``path`` or ``EKF`` when all of ``D``
agree, ``within noise`` when they do not (or ``D`` is a single seed whose closed-loop
divergence fractions of all estimators overlap), and ``no divergence`` when ``D`` is
empty. :func:`obsanalysis.study.pipeline.run_estimator_study` runs it.
"""

from __future__ import annotations

import numpy as np

from .._version import SCHEMA_VERSION, __version__
from ..settings import ESTIMATORS, make_settings
from ..stats import wilson
from .tables import paper

CELLS = (("III", 0.5), ("V", 0.3), ("V", 0.4), ("V", 0.5), ("VI", 0.5))
"""The paper's divergence cells: (table, alpha)."""

ESTIMATORS_FILE = "estimators.json"


def parse_estimators(text) -> tuple[str, ...]:
    """``"ekf,ukf,mhe"`` -> the kinds (the EKF first, always included: the replays need
    its runs); an unknown kind is refused (InputError naming ``estimators``)."""
    from ..errors import InputError

    kinds = [k.strip() for k in (text.split(",") if isinstance(text, str) else text) if k]
    bad = [k for k in kinds if k not in ESTIMATORS]
    if bad or not kinds:
        raise InputError(f"estimators: unknown estimator(s) {', '.join(bad) or '(none)'}: "
                         f"choose from {', '.join(ESTIMATORS)}", param="estimators")
    return tuple(dict.fromkeys(["ekf", *kinds]))


def cell_configs(cells, seeds: int, kinds, base: dict, quick: bool = False) -> dict:
    """``{(table, alpha, kind): [Settings per seed]}``: the study's configuration of each
    cell (its table's model, target, metric, the seed) with ``[estimator] kind``."""
    from ..models.plants import plant

    by_id = {t["id"]: t for t in paper()["tables"]}
    out = {}
    for tid, alpha in cells:
        t = by_id[tid]
        for kind in kinds:
            cs = []
            for s in range(seeds):
                c = make_settings(base, model=t["model"], target=t["target"],
                                  metric=t["metric"], alpha=float(alpha), seed=s)
                if quick:
                    c = c.replace(duration=min(c.simulation.duration,
                                               plant(t["model"]).quick_duration))
                cs.append(c.replace(kind=kind))
            out[(tid, float(alpha), kind)] = cs
    return out


def _stats(summaries: list[dict]) -> dict:
    """Divergence fraction (Wilson 95 %) and error statistics of some runs' summaries."""
    n = len(summaries)
    k = sum(bool(s["ekf"]["diverged"]) for s in summaries)
    lo, hi = wilson(k, n) if n else (None, None)
    mean = [s["estimation_error"]["mean"] for s in summaries]
    mx = [s["estimation_error"]["max"] for s in summaries]
    nees = [s["ekf"]["nees_mean"] for s in summaries if s["ekf"].get("nees_mean") is not None]
    ms = [s["estimator"]["median_ms"] for s in summaries
          if s.get("estimator", {}).get("median_ms") is not None]  # None: not timed apart
    fb = [s["estimator"].get("fallbacks") for s in summaries
          if s.get("estimator", {}).get("fallbacks") is not None]
    return {"runs": n, "diverged": k, "fraction": k / n if n else None, "wilson95": [lo, hi],
            "inconsistent": sum(bool(s["ekf"]["inconsistent"]) for s in summaries),
            "error_mean_median": float(np.median(mean)) if mean else None,
            "error_mean_max": float(np.max(mean)) if mean else None,
            "error_max_max": float(np.max(mx)) if mx else None,
            "nees_mean_median": float(np.median(nees)) if nees else None,
            "median_ms": float(np.median(ms)) if ms else None,
            "fallbacks": int(sum(fb)) if fb else None}


def verdict(closed: dict, replay_seeds: list[dict], kinds) -> dict:
    """The cell's verdict (module docstring) from the closed-loop statistics per kind and
    the per-seed replay outcomes."""
    D = [r for r in replay_seeds if r["ekf"]["diverged"]]
    others = [k for k in kinds if k != "ekf"]
    if not D:
        return {"verdict": "no divergence", "diverged_seeds": [], "seed_verdicts": {},
                "why": "the EKF-driven loop diverged on none of the seeds"}
    per = {}
    for r in D:
        rep = [r[k] for k in others]
        if all(x["diverged"] for x in rep):
            per[r["seed"]] = "path"
        elif any(not x["diverged"] and not x["inconsistent"] for x in rep):
            per[r["seed"]] = "EKF"
        else:
            per[r["seed"]] = "unclear"
    found = set(per.values())
    ints = [closed[k]["wilson95"] for k in kinds]
    overlap = max(i[0] for i in ints) <= min(i[1] for i in ints)
    if found == {"path"}:
        v, why = "path", "every estimator diverges on the measurements of every seed the " \
                         "EKF diverged on"
    elif found == {"EKF"} and not (len(D) == 1 and overlap):
        v, why = "EKF", "on the measurements of every seed the EKF diverged on, " + \
                        " or ".join(k.upper() for k in others) + " stays consistent"
    else:
        v = "within noise"
        why = ("the seeds disagree" if len(found) > 1 else
               f"a single diverged seed ({per[D[0]['seed']]}) and the estimators' "
               f"closed-loop divergence intervals overlap" if len(D) == 1 and overlap
               else "no estimator stays consistent, yet not all diverge")
    return {"verdict": v, "diverged_seeds": [r["seed"] for r in D], "seed_verdicts": per,
            "why": why, "intervals_overlap": bool(overlap)}


def cell_record(tid: str, alpha: float, kinds, closed_summaries: dict,
                seeds_out: list) -> dict:
    """One cell of ``estimators.json``: ``closed_summaries`` ``{kind: [summary per seed or
    None]}`` of the closed loops, ``seeds_out`` the per-seed rows (:func:`seed_row`)."""
    closed = {k: _stats([s for s in closed_summaries[k] if s is not None]) for k in kinds}
    replayed = {k: _stats([{"ekf": {**r[k]}, "estimation_error": {
        "mean": r[k]["error_mean"], "max": r[k]["error_max"]}} for r in seeds_out])
        for k in kinds}
    return {"table": tid, "alpha": alpha, "closed_loop": closed, "replay": replayed,
            "seeds": seeds_out, **verdict(closed, seeds_out, kinds)}


def seed_row(seed: int, ekf_summary: dict, replays: dict, closed: dict) -> dict:
    """A seed of a cell: the EKF-driven run's facts, each other kind's on its measurements
    (``replays``: ``{kind: replay summary}``) and each kind's closed loop (``closed``:
    ``{kind: summary or None}``)."""
    row = {"seed": seed, "ekf": _seed_facts(ekf_summary)}
    row |= {k: _seed_facts(v) for k, v in replays.items()}
    row["closed"] = {k: _seed_facts(v) if v else None for k, v in closed.items()}
    return row


def study_record(cells: list, kinds, seeds: int, quick: bool, failed: list) -> dict:
    """``estimators.json`` (docs/CONTRACTS.md) from its cells."""
    return {"schema_version": SCHEMA_VERSION, "package_version": __version__,
            "kinds": list(kinds), "seeds": seeds, "quick": bool(quick), "cells": cells,
            "failed": failed, "method": __doc__.split("\n\n", 1)[1]}


def _seed_facts(s: dict) -> dict:
    e = s["ekf"]
    return {"diverged": bool(e["diverged"]), "inconsistent": bool(e["inconsistent"]),
            "divergence_time": e.get("divergence_time"),
            "nees_mean": e.get("nees_mean"),
            "error_mean": s["estimation_error"]["mean"],
            "error_max": s["estimation_error"]["max"]}


def format_estimators(result: dict) -> str:
    """The study as text: per cell, each estimator's divergence in closed loop and on
    the EKF's measurements, and the verdict."""
    lines = []
    for c in result["cells"]:
        lines.append(f"Table {c['table']} alpha={c['alpha']:g}: {c['verdict']} ({c['why']})")
        for k in result["kinds"]:
            a, b = c["closed_loop"][k], c["replay"][k]
            lo, hi = a["wilson95"]
            lines.append(f"  {k:<4} closed loop {a['diverged']}/{a['runs']} diverged "
                         f"[{lo:.2f}, {hi:.2f}], mean error median {a['error_mean_median']:.3f}"
                         f" m, max {a['error_max_max']:.2f} m; on the EKF's measurements "
                         f"{b['diverged']}/{b['runs']} diverged")
    return "\n".join(lines)
