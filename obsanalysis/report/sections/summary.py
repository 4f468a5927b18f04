"""The report's first and last sections: the summary (headline numbers: claims that
hold, cells that differ from the paper, runs missing) and the notes on reading the report
(the ratio rule, equations shown as text, runs that could not be used).

Partials: ``summary.html.j2``, ``notes.html.j2``.
"""

from __future__ import annotations

from ..compare import RATIO, compare_table
from ..context import Context, scenario, study_seeds, verdict


def build_summary(ctx: Context) -> dict | None:
    """Headline numbers: claims that hold, cells that differ, runs missing (None for a
    report of sweeps alone)."""
    if not ctx.study.tables:
        return None
    claims = ctx.study.claims
    n_cells = n_diff = n_order = 0
    for t in ctx.study.tables:
        for row in compare_table(t.ours, t.paper, len(t.alphas)):
            n_cells += sum(c.ours is not None and c.paper is not None for c in row.cells)
            n_diff += sum(c.differs for c in row.cells)
            n_order += bool(row.order_differs)
    runs = [r for t in ctx.study.tables for r in t.runs]
    verdicts = [verdict(c) for c in claims]
    return {
        "claims_total": len(claims),
        "claims_hold": verdicts.count("holds"),
        "claims_fail": verdicts.count("does not hold"),
        "claims_noise": verdicts.count("within noise"),
        "claims_open": verdicts.count("not judged"),
        "seeds": study_seeds(ctx.study), "quick": bool(ctx.study.raw.get("quick")),
        "cells": n_cells, "cells_differ": n_diff, "orders_differ": n_order,
        "runs": len(runs), "runs_bad": [r for r in runs if not r.ok],
        "tables": [{"id": t.id, "scenario": scenario(t)} for t in ctx.study.tables],
        "ratio": RATIO,
    }


def build_notes(ctx: Context) -> dict:
    """How to read the report, and what could not be rendered (math shown as text, bad runs)."""
    bad = [(t.id, r) for t in ctx.study.tables for r in t.runs if not r.ok or r.problem]
    return {"math_failures": list(ctx.math.failures), "bad_runs": bad, "ratio": RATIO,
            "paper": bool(ctx.study.tables)}  # the notes on the paper's tables need them
