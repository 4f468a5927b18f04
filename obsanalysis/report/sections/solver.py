"""Solver statistics: solve times (median, p95), failures and EKF health per run and
per table cell, pooled over all runs of the study's tables.

Partial: ``solver.html.j2``.
"""

from __future__ import annotations

import numpy as np

from ..context import Context


def _percentile(values, q):
    return float(np.percentile(values, q)) if len(values) else None


def build_solver(ctx: Context) -> dict | None:
    """Solve times (median, p95), failures and EKF health per run, and pooled over all runs
    of the study's tables (None for a report of sweeps alone)."""
    if not ctx.study.tables:
        return None
    rows, pooled, fails, solves = [], [], 0, 0
    for t in ctx.study.tables:
        for r in t.runs:
            s = (r.summary or {}).get("solver", {}) if r.ok else {}
            e = (r.summary or {}).get("ekf", {}) if r.ok else {}
            tr = r.trajectory() if r.ok else None
            if tr is not None and "solve_ms" in tr:
                pooled.append(np.asarray(tr["solve_ms"], dtype=float))
            fails += int(s.get("failures") or 0)
            solves += int(s.get("n_solves") or 0)
            rows.append({"table": t.id, "alpha": r.alpha, "seed": r.seed, "status": r.status,
                         "solver": s, "ekf": e,
                         "wall": (r.summary or {}).get("wall_time_s") if r.ok else None})
    allms = np.concatenate(pooled) if pooled else np.array([])
    return {"rows": rows, "cells": _solver_cells(rows), "median_ms": _percentile(allms, 50),
            "p95_ms": _percentile(allms, 95), "failures": fails, "n_solves": solves}


def _solver_cells(rows: list) -> list:
    """The per-run solver rows pooled per table cell (table, alpha) over the seeds."""
    cells: dict = {}
    for r in rows:
        cells.setdefault((r["table"], r["alpha"]), []).append(r)
    out = []
    for (table, alpha), rs in cells.items():
        ok = [r for r in rs if r["status"] == "ok"]
        sv = [r["solver"] for r in ok]

        def vals(key, sv=sv):
            return [float(x[key]) for x in sv if x.get(key) is not None]
        div = [r for r in ok if r["ekf"].get("diverged")]
        out.append({
            "table": table, "alpha": alpha, "runs": len(rs), "ok": len(ok),
            "solver": ", ".join(sorted({str(x.get("name", "")) for x in sv})),
            "median_ms": float(np.median(vals("median_ms"))) if vals("median_ms") else None,
            "p95_ms": max(vals("p95_ms")) if vals("p95_ms") else None,
            "failures": int(sum(vals("failures"))), "n_solves": int(sum(vals("n_solves"))),
            "mean_iterations": float(np.mean(vals("mean_iterations")))
            if vals("mean_iterations") else None,
            "diverged": len(div),
            "nees_mean": float(np.mean([r["ekf"]["nees_mean"] for r in ok
                                        if r["ekf"].get("nees_mean") is not None]))
            if any(r["ekf"].get("nees_mean") is not None for r in ok) else None,
            "wall": float(sum(r["wall"] or 0.0 for r in ok))})
    return out
