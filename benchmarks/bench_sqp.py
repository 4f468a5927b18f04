"""The compiled SQP against the other NMPC paths, side by side in one run, with quality.

``python -m benchmarks.bench_sqp [--quick] [--json FILE] [--seeds S] [--metrics O1,O2]
[--paths sqp,ipopt]``

Unicycle, static target, O1 (alpha 0.05), O2 (alpha 0.4), O3 (alpha 0.05), 120 s
(600 steps) per run. For each path (``sqp`` = the default, ``rti`` = one SQP step per
control step without acceptance test, ``fatrop``, ``ipopt`` = the robust reference):

* per-step solve time (median, p95) from the closed loop's own ``solve_ms``, after a
  warm-up, all paths in this process one after the other (2 shared cores: compare the
  ratios of one run, not absolute figures across runs);
* solver failures per 1000 steps (the shifted plan applied) and which attempt ran;
* per-step optimality: at every step of the path's own run, the same NLP from the same
  start solved by IPOPT at tol 1e-6 (:func:`open_loop_gap`);
* the paired ensemble check of the closed-loop statistics over ``seeds`` seeds
  (:func:`benchmarks.common.ensemble_quality_check`, the paths against IPOPT).

``--calibrate`` adds, per metric, the same ensemble check between two correct solvers of
the same NLP: IPOPT at tol :data:`CALIBRATE_TOL` against the reference IPOPT at
:data:`REF_TOL`, on the same seeds. Where that check fails too, it cannot tell a solver
that is as good as IPOPT from one that is not, and a failing path is judged by its
per-step optimality instead (as ``bench_filters --calibrate`` does for the filters), and
every path is also checked against the tighter IPOPT as the reference (``against_tight``).

No timing is asserted anywhere: this is a measurement.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from obsanalysis.runtime.closed_loop import build, resolve, simulate

from .common import ENSEMBLE_SEEDS, config, ensemble_quality_check, ratio, run_record, step_gaps

CASES = (("O1", 0.05), ("O2", 0.4), ("O3", 0.05))
PATHS = ("sqp", "rti", "fatrop", "ipopt")
REF_TOL = 1e-6
CALIBRATE_TOL = 1e-9


def _configure(c, path):
    """The configuration and a hook that swaps the primary solver for ``rti``."""
    if path == "rti":
        return c.replace(solver="sqp"), True
    return c.replace(solver=path), False


def _nmpc(c, rti: bool):
    run = resolve(c)
    nm = build(run).nmpc
    if rti and nm.solver.iterations != 1:
        from obsanalysis.nmpc.solvers.sqp import SQPSolver

        nm.solver = SQPSolver(nm._ipopt_build[0], iterations=1)
        nm.solver_name = "rti"
    return nm


def open_loop_gap(c, rti: bool = False) -> dict:
    """Per-step objective of ``c``'s NMPC against IPOPT (tol 1e-6) on the same NLP.

    Returns ``steps``, quantiles of ``(f - f_ipopt) / |f_ipopt|`` over the steps where the
    primary solver's plan was applied and IPOPT succeeded, ``frac_better`` and the
    fractions worse by more than 1e-6, 1e-4 and 1e-2.
    """
    g = step_gaps(c, _nmpc(c, rti), REF_TOL)
    if g.size == 0:
        return {"steps": 0}
    q = np.quantile(g, [0.5, 0.95, 0.99, 1.0])
    return {"steps": int(g.size), "median": float(q[0]), "p95": float(q[1]),
            "p99": float(q[2]), "max": float(q[3]), "frac_better": float(np.mean(g < 0)),
            **{f"frac_worse_{t:g}": float(np.mean(g > t)) for t in (1e-6, 1e-4, 1e-2)}}


def timed_run(c, rti: bool) -> dict:
    """One closed loop of ``c`` after a 5-step warm-up: times, failures, what ran."""
    _nmpc(c.replace(duration=5 * c.simulation.dt), rti)
    simulate(c.replace(duration=5 * c.simulation.dt))
    _nmpc(c, rti)
    summary, arrays = simulate(c)
    rec, times = run_record(summary, arrays)
    s = summary["solver"]
    return {"median_ms": float(np.median(times)), "p95_ms": float(np.percentile(times, 95)),
            "failures_per_1000": s["failures_per_1000"], "ran": s["ran"],
            "name": s["name"], "quality": rec["quality"]}


def ensemble(c, rti: bool, seeds: int) -> dict:
    runs = []
    for s in range(seeds):
        cs = c.replace(seed=s)
        _nmpc(cs, rti)
        runs.append(run_record(*simulate(cs))[0])
    return {"runs": runs}


def run(quick: bool = False, seeds: int | None = None, metrics=None, paths=None,
        calibrate: bool = False) -> dict:
    """``metrics``/``paths``: a subset of :data:`CASES`/:data:`PATHS` (``ipopt``, the
    reference, is always run); ``calibrate``: the module docstring's calibration."""
    duration = 10.0 if quick else 120.0
    seeds = seeds or (2 if quick else ENSEMBLE_SEEDS)
    paths = tuple(p for p in PATHS if paths is None or p in paths or p == "ipopt")
    out = {"duration_s": duration, "seeds": seeds, "paths": list(paths), "unicycle": {}}
    for metric, alpha in CASES:
        if metrics is not None and metric not in metrics:
            continue
        base = config(model="unicycle", target="static", metric=metric, alpha=alpha,
                      duration=duration)
        row, ens = {"alpha": alpha}, {}
        for path in paths:
            c, rti = _configure(base, path)
            print(f"unicycle {metric} {path} ...", file=sys.stderr, flush=True)
            r = timed_run(c, rti)
            r["open_loop_gap"] = open_loop_gap(c, rti) if path != "ipopt" else None
            ens[path] = ensemble(c, rti, seeds)
            row[path] = r
        for path in paths[:-1]:
            row[path]["ensemble_check"] = ensemble_quality_check(ens[path], ens["ipopt"],
                                                                 conclusive=not quick)
            row[path]["ratio_vs_ipopt"] = ratio(row["ipopt"]["median_ms"],
                                                row[path]["median_ms"])
        if calibrate:
            print(f"unicycle {metric} ipopt tol {CALIBRATE_TOL:g} ...", file=sys.stderr,
                  flush=True)
            tight = ensemble(base.replace(solver="ipopt", tol=CALIBRATE_TOL), False, seeds)
            row["calibration"] = {
                "tol": CALIBRATE_TOL, "reference_tol": REF_TOL,
                "ensemble_check": ensemble_quality_check(tight, ens["ipopt"],
                                                         conclusive=not quick),
                # each path against the tighter IPOPT as the reference
                "against_tight": {path: ensemble_quality_check(ens[path], tight,
                                                               conclusive=not quick)
                                  for path in paths}}
        out["unicycle"][metric] = row
    return out


def table(res: dict) -> str:
    lines = [f"{'case':10} {'path':7} {'median':>8} {'p95':>8} {'x ipopt':>8} "
             f"{'fail/1000':>9} {'gap p95':>9} {'worse>1e-4':>10}  ensemble  ran"]
    for metric, row in res["unicycle"].items():
        for path in res.get("paths", PATHS):
            r = row[path]
            gap = r.get("open_loop_gap") or {}
            chk = r.get("ensemble_check")
            lines.append(
                f"{'uni ' + metric:10} {path:7} {r['median_ms']:8.3f} {r['p95_ms']:8.3f} "
                f"{(r.get('ratio_vs_ipopt') or 1):8.1f} {r['failures_per_1000']:9.2f} "
                f"{gap.get('p95', float('nan')):9.2e} "
                f"{gap.get('frac_worse_0.0001', float('nan')):10.3f}  "
                f"{'-' if chk is None else ('ok' if chk['passes'] else 'DIFFERS'):8}  "
                f"{r['ran']}")
        cal = row.get("calibration")
        if cal:
            chk = cal["ensemble_check"]
            lines.append(f"{'uni ' + metric:10} calibration: ipopt tol {cal['tol']:g} against "
                         f"tol {cal['reference_tol']:g} (two correct solvers): "
                         f"{'ok' if chk['passes'] else 'DIFFERS'}; against ipopt tol "
                         f"{cal['tol']:g}: " + ", ".join(
                             f"{p} {'ok' if c['passes'] else 'DIFFERS'}"
                             for p, c in cal.get("against_tight", {}).items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", type=int)
    ap.add_argument("--json")
    ap.add_argument("--metrics", help="comma-separated subset of O1,O2,O3")
    ap.add_argument("--paths", help="comma-separated subset of " + ",".join(PATHS))
    ap.add_argument("--calibrate", action="store_true",
                    help=f"also IPOPT tol {CALIBRATE_TOL:g} against the reference")
    a = ap.parse_args(argv)
    res = run(a.quick, a.seeds, a.metrics and a.metrics.split(","),
              a.paths and a.paths.split(","), a.calibrate)
    print(table(res))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
