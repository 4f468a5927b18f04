"""Is the divergence the filter's fault? The estimators section (``id="estimators"``).

Reads ``estimators.json`` beside the study (written by ``obsanalysis study --estimators
ekf,ukf,mhe``, :mod:`obsanalysis.study.estimators`): per divergence cell, each
estimator's divergence fraction with its 95 % Wilson interval and error statistics, in
closed loop and on the EKF-driven run's measurements, the seeds the EKF diverged on with
what the other estimators did on them, and the verdict. Left out (None) when the study
has no such file, so the default report stays within its time target.

Partial: ``estimators.html.j2``.
"""

from __future__ import annotations

import json

from ..context import Context

FILE = "estimators.json"

VERDICT_WORDS = {
    "path": "the path's: every estimator diverges on the measurements the EKF diverged on",
    "EKF": "the EKF's: on the same measurements another estimator stays consistent",
    "within noise": "within noise: the evidence does not single out the path or the EKF",
    "no divergence": "no divergence on these seeds",
}


def build_estimators(ctx: Context) -> dict | None:
    """The section's data from ``estimators.json``, or None without one."""
    p = ctx.study.path / FILE
    if not p.is_file():
        return None
    with open(p, encoding="utf-8") as f:
        data = json.load(f)
    kinds = [str(k) for k in data.get("kinds", [])]
    cells = []
    for c in data.get("cells", []):
        rows = []
        for k in kinds:
            a, b = c["closed_loop"].get(k, {}), c["replay"].get(k, {})
            rows.append({"kind": k.upper(), "closed": a, "replay": b})
        seeds = []
        for s in c.get("seeds", []):
            if s["seed"] in c.get("diverged_seeds", []):
                per = c.get("seed_verdicts", {})  # JSON keys are strings
                seeds.append({"seed": s["seed"],
                              "verdict": per.get(str(s["seed"]), per.get(s["seed"])),
                              "others": [{"kind": k.upper(), **s[k]} for k in kinds]})
        cells.append({"table": c["table"], "alpha": c["alpha"], "verdict": c["verdict"],
                      "words": VERDICT_WORDS.get(c["verdict"], c["verdict"]),
                      "why": c.get("why", ""), "rows": rows, "seeds": seeds})
    return {"kinds": [k.upper() for k in kinds], "seeds": data.get("seeds"),
            "quick": data.get("quick"), "cells": cells, "method": data.get("method", "")}
