"""Does the full EKF reproduce the paper's position filter on the unicycle's Tables I-VI?

Run ``python -m benchmarks.bench_filters [--tables I-VI] [--seeds 8] [--alphas all|mid]
[--duration S] [--jobs J] [--out FILE.json] [--calibrate]``; ``--summarise FILE...`` counts
the verdicts of saved results.

For every chosen table cell (alpha) both filters run the same paired seeds ``0..S-1``
(``[ekf] filter = "position"`` and ``"full"``; the same noise streams, see
obsanalysis.runtime.sensors). Each of the table's rows (estimation error max and mean, tracking
error min and mean, ``obsanalysis.study.claims.ROWS``) is judged on the paired per-seed
differences ``d_s = full_s - position_s`` with the margin of the project's quality check,
``m = max(10 % of the position filter's mean, 0.02 m)`` (benchmarks.common): the 95 %
t-interval of ``mean(d)`` inside ``[-m, m]`` is **equivalent** (two one-sided tests at
2.5 % each), an interval wholly outside it **differs**, anything else is **inconclusive**
(more seeds needed).

``--calibrate`` also runs, per cell, the position filter under IPOPT against the position
filter under the default solver, judged the same way: how far two correct configurations
of one filter drift apart on these seeds, the yardstick for the filters' differences.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from benchmarks.common import ABS_TOL, ENSEMBLE_SEEDS, REL_TOL, seed_runs
from obsanalysis.results import dumps
from obsanalysis.settings import make_settings
from obsanalysis.stats import mean_ci
from obsanalysis.study.claims import ROWS
from obsanalysis.study.tables import TABLE_IDS, paper
from obsanalysis.textvalues import parse_tables


def _cells(tables: str, alphas: str) -> list[tuple[str, dict, float]]:
    ids = parse_tables(tables, TABLE_IDS)
    out = []
    for t in paper()["tables"]:
        if t["id"] not in ids or t["model"] != "unicycle":  # Tables I-VI are the unicycle
            continue
        chosen = t["alphas"] if alphas == "all" else [t["alphas"][len(t["alphas"]) // 2]]
        out += [(t["id"], t, float(a)) for a in chosen]
    return out


def equivalence(full: list, ref: list) -> dict:
    """The verdict on one statistic from paired per-seed values (see the module text)."""
    d = np.asarray(full, float) - np.asarray(ref, float)
    margin = max(REL_TOL * abs(float(np.mean(ref))), ABS_TOL)
    m, lo, hi = mean_ci(d)
    verdict = ("equivalent" if -margin <= lo and hi <= margin else
               "differs" if lo > margin or hi < -margin else "inconclusive")
    return {"mean_full": float(np.mean(full)), "mean_position": float(np.mean(ref)),
            "mean_difference": m, "ci95": [lo, hi], "margin": margin, "verdict": verdict}


def _row_values(ens: dict, row: str) -> list:
    group, stat = row.rsplit("_", 1)
    return [r["summary"][group][stat] for r in ens["runs"]]


def _judge(a: dict, b: dict) -> dict:
    return {r: equivalence(_row_values(a, r), _row_values(b, r)) for r in ROWS}


def run(tables="I-VI", seeds=ENSEMBLE_SEEDS, alphas="all", duration=None, jobs=2,
        calibrate=False) -> dict:
    """Both filters on every cell; returns per cell and table row the verdict."""
    rows = []
    for tid, t, a in _cells(tables, alphas):
        ens = {}
        for filt in ("position", "full"):
            flags = {"target": t["target"], "metric": t["metric"], "alpha": a}
            if duration is not None:
                flags["duration"] = float(duration)
            c = make_settings({"ekf": {"filter": filt}}, model="unicycle", **flags)
            ens[filt] = seed_runs(c, seeds, jobs=jobs, keep_summary=True)
            if calibrate and filt == "position":
                ens["position_ipopt"] = seed_runs(c.replace(solver="ipopt"), seeds,
                                                  jobs=jobs, keep_summary=True)
        stats = _judge(ens["full"], ens["position"])
        cell = {"table": tid, "alpha": a, "metric": t["metric"], "target": t["target"],
                "diverged": {f: ens[f]["n_diverged"] for f in ens}, "rows": stats}
        if calibrate:  # "mean_full" there is the IPOPT run's
            cell["calibration_ipopt_vs_default"] = _judge(ens["position_ipopt"],
                                                          ens["position"])
        rows.append(cell)
        words = ", ".join(f"{r} {v['mean_full']:.4f}/{v['mean_position']:.4f} {v['verdict']}"
                          for r, v in stats.items())
        print(f"Table {tid} alpha {a:g} (full/position): {words}", file=sys.stderr, flush=True)
    verdicts = [v["verdict"] for c in rows for v in c["rows"].values()]
    return {"cells": rows, "seeds": seeds,
            "count": {k: verdicts.count(k) for k in ("equivalent", "inconclusive", "differs")},
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def summarise(results: list[dict]) -> dict:
    """Counts over saved results (``--summarise``): equivalence verdicts, and the project's
    one-sided check (upper 95 % limit of the paired difference <= the margin) for the full
    filter against the position filter and, where calibrated, for IPOPT against the default
    solver of the same position filter: the check's noise floor on the same rows."""
    failed = {"full_vs_position": [], "ipopt_vs_default": []}
    verdicts, calibrated = [], 0
    for res in results:
        for c in res["cells"]:
            cell = f"{c['table']} alpha {c['alpha']:g}"
            verdicts += [v["verdict"] for v in c["rows"].values()]
            pairs = [("full_vs_position", c["rows"])]
            if "calibration_ipopt_vs_default" in c:
                pairs.append(("ipopt_vs_default", c["calibration_ipopt_vs_default"]))
                calibrated += len(c["rows"])
            for name, rows in pairs:
                failed[name] += [f"{cell} {row}" for row, v in rows.items()
                                 if v["ci95"][1] > v["margin"]]
    out = {"rows": len(verdicts),
           "equivalence": {k: verdicts.count(k) for k in dict.fromkeys(verdicts)},
           "one_sided_failures": {k: len(v) for k, v in failed.items()},
           "calibrated_rows": calibrated}
    out["failed"] = failed
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tables", default="I-VI")
    p.add_argument("--seeds", type=int, default=ENSEMBLE_SEEDS)
    p.add_argument("--alphas", choices=["all", "mid"], default="all")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", default=None)
    p.add_argument("--calibrate", action="store_true",
                   help="also the position filter under IPOPT against the default solver")
    p.add_argument("--summarise", nargs="+", metavar="FILE",
                   help="only count the verdicts of saved results (no runs)")
    a = p.parse_args(argv)
    if a.summarise:
        saved = []
        for f in a.summarise:
            with open(f) as fh:
                saved.append(json.load(fh))
        print(json.dumps(summarise(saved), indent=1))
        return 0
    r = run(a.tables, a.seeds, a.alphas, a.duration, a.jobs, a.calibrate)
    text = dumps(r)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    print(json.dumps({"cells": len(r["cells"]), **r["count"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
