"""``python -m benchmarks [--quick] [--json FILE]``: every case in one process, one table."""

from __future__ import annotations

import argparse
import importlib
import inspect
import json
import sys
import time
import warnings

from . import (
    bench_acados,
    bench_codegen,
    bench_nmpc,
    bench_report,
    bench_runs,
    bench_scaling,
    bench_sqp,
)
from .common import ENSEMBLE_NOTE, QUALITY_NOTE, machine, quality_label


def derive_case(quick: bool) -> dict:
    """``benchmarks/bench_derive.py`` (another author's) if present."""
    try:
        mod = importlib.import_module("benchmarks.bench_derive")
    except ImportError:
        return {"skipped": "benchmarks/bench_derive.py not present"}
    kwargs = {}
    if "baseline" in inspect.signature(mod.run).parameters:
        kwargs["baseline"] = not quick  # the naive SymPy baseline takes minutes
    return mod.run(1 if quick else 3, **kwargs)


def run_all(quick: bool = False) -> dict:
    """Run every case; returns the results dict (what ``--json`` writes)."""
    repeats = 1 if quick else 3
    t0 = time.perf_counter()
    res = {"machine": machine(), "quick": quick, "repeats": repeats,
           "quality_tolerance": QUALITY_NOTE, "quality_fish": ENSEMBLE_NOTE}
    res["derive"] = derive_case(quick)
    res["codegen"] = bench_codegen.run(repeats, quick)
    res["nmpc"] = bench_nmpc.run(repeats, quick)
    res["sqp"] = bench_sqp.run(quick)
    # optional: acados in a venv of its own, skipped with its reason where it cannot be made
    res["acados"] = {"skipped": "--quick"} if quick else bench_acados.run()
    res["closed_loop"] = bench_runs.closed_loop_run(repeats, quick)
    res["study"] = ({"skipped": "--quick"} if quick else bench_runs.full_study(jobs=2))
    res["scaling"] = bench_scaling.run(quick)
    res["report"] = ({"skipped": "--quick"} if quick else bench_report.run(quick=True))
    res["total_wall_s"] = time.perf_counter() - t0
    return res


def _f(v, fmt="{:.2f}"):
    return "-" if v is None else fmt.format(v)


def acados_rows(ac: dict) -> list[tuple]:
    """Table rows of ``bench_acados``: each path's whole step per control step."""
    if "paths" not in ac:
        return ([("acados anchor", f"skipped: {ac['skipped']}", "-", "-", "-", "-", "")]
                if "skipped" in ac else [])
    out = []
    case = f"NMPC unicycle O2 a={ac['case']['alpha']}, state feedback (bench_acados)"
    for name, r in ac["paths"].items():
        rt = ""
        if name in ac["ratios"]["ours_sqp"]:
            rt = f"ours sqp's time / this: {ac['ratios']['ours_sqp'][name]['step']:.2f}"
        c = r.get("time_tot_ms")
        notes = [f"track mean {r['tracking_error_mean']:.2f} m",
                 f"iter {r['mean_iterations']:.1f}"]
        if c:
            notes.append(f"C time {c['median']:.3f}/{c['p95']:.3f} ms")
        out.append((case, name, _f(r["step_ms"]["median"], "{:.3f}"),
                    _f(r["step_ms"]["p95"], "{:.3f}"), "ms", rt or "-", "; ".join(notes)))
    return out


def rows(res: dict) -> list[tuple]:
    """Table rows: case, configuration, median, p95, unit, ratio, quality."""
    out = []
    d = res["derive"]
    for name, r in d.get("commands", {}).items():
        out.append(("derive", name, _f(r["wall_median_s"]), "-", "s", "-",
                    f"target {r['target_s']} s (CPU {r['cpu_median_s']} s)"))
    for name, r in d.get("baseline", {}).items():
        note = "finished" if r["finished"] else f"timed out at {r['timeout_s']} s"
        out.append(("derive", f"naive SymPy simplify, {name}", _f(r["wall_s"]), "-", "s",
                    "-", note))
    if "skipped" in d:
        out.append(("derive", d["skipped"], "-", "-", "-", "-", ""))
    for name, r in res["codegen"]["model_functions"].items():
        out.append(("codegen", f"model_functions {name}", _f(r["median_ms"], "{:.0f}"),
                    _f(r["p95_ms"], "{:.0f}"), "ms", "-", ""))
    for name, r in res["codegen"]["build"].items():
        out.append(("codegen", f"build {name}", _f(r["median_ms"], "{:.0f}"),
                    _f(r["p95_ms"], "{:.0f}"), "ms", "-", ""))
    for model in ("unicycle", "fish"):
        for metric, row in res["nmpc"][model].items():
            if not isinstance(row, dict) or "default" not in row:
                continue
            case = f"NMPC {model} {metric} a={row['alpha']}"
            for key, label in (("default", "default (auto)"), ("ipopt", "solver=ipopt"),
                               ("fatrop", "solver=fatrop"),
                               ("ipopt_stages", "solver=ipopt-stages"),
                               ("naive_ipopt", "(a) nlpsol IPOPT defaults"),
                               ("do_mpc", "(b) do-mpc make_step")):
                r = row.get(key)
                if r is None:
                    continue
                if "skipped" in r:
                    out.append((case, label, "-", "-", "ms", "-", r["skipped"]))
                    continue
                qtxt = quality_label(r.get("quality_check"))
                extra = f"it {r['mean_iterations']:.1f}, fail {r['failures']}"
                rt = "-"
                if key == "default":
                    parts = [f"{row[k]:.1f}x {n}" for k, n in
                             (("ratio_vs_naive", "(a)"), ("ratio_vs_do_mpc", "(b)"),
                              ("ratio_vs_ipopt", "ipopt")) if row.get(k)]
                    rt = ", ".join(parts)
                out.append((case, label, _f(r["median_ms"]), _f(r["p95_ms"]), "ms", rt,
                            f"{extra}; {qtxt}".strip("; ")))
    for metric, row in res.get("sqp", {}).get("unicycle", {}).items():
        case = f"NMPC unicycle {metric} a={row['alpha']} (bench_sqp)"
        for path in res["sqp"].get("paths", bench_sqp.PATHS):
            r = row[path]
            gap = r.get("open_loop_gap") or {}
            chk = r.get("ensemble_check")
            rt = f"{r['ratio_vs_ipopt']:.1f}x ipopt" if r.get("ratio_vs_ipopt") else "-"
            notes = [f"fail/1000 {r['failures_per_1000']:.1f}",
                     "ran " + ", ".join(f"{k} {v}" for k, v in r["ran"].items())]
            if gap.get("steps"):
                notes.append(f"gap vs IPOPT p95 {gap['p95']:.1e}, worse>1e-4 "
                             f"{gap['frac_worse_0.0001']:.1%}")
            if chk is not None:
                notes.append("ensemble " + ("ok" if chk["passes"] else "differs"))
            out.append((case, path, _f(r["median_ms"], "{:.3f}"), _f(r["p95_ms"], "{:.3f}"),
                        "ms", rt, "; ".join(notes)))
    out += acados_rows(res.get("acados", {}))
    cl = res["closed_loop"]
    for solver in ("auto", "ipopt"):
        r = cl[solver]
        rt = f"{cl['ratio_vs_ipopt']:.1f}x ipopt" if solver == "auto" else "-"
        out.append(("closed loop", f"{cl['case']}, {solver}", _f(r["median_ms"] / 1e3),
                    _f(r["p95_ms"] / 1e3), "s", rt, ""))
    st = res["study"]
    if "skipped" in st:
        out.append(("study all", "skipped (--quick)", "-", "-", "-", "-", ""))
    else:
        for solver in ("auto", "ipopt"):
            rt = f"{st['ratio_vs_ipopt']:.1f}x ipopt" if solver == "auto" else "-"
            out.append(("study all, jobs=2, cold", solver, _f(st[solver]["wall_s"], "{:.0f}"),
                        "-", "s", rt, f"target {st['target_s']:.0f} s"))
    sc = res.get("scaling", {})
    if "serial" in sc:
        n = sc["runs"]
        for key, label in (("serial", "1 worker"), ("pool_2", "2-process pool, cold"),
                           ("pool_2_warm", "2-process pool, warm"), ("dask_2", "Dask 2 workers")):
            r = sc.get(key, {})
            if "wall_s" in r:
                rt = (f"{sc['scaling_2_over_1']:.2f}x 1 worker" if key == "pool_2_warm"
                      else "-")
                out.append((f"executor, {n} runs", label, _f(r["wall_s"]), "-", "s", rt,
                            f"{r['runs_per_s']:.2f} runs/s"))
        if "dask_overhead_per_run_s" in sc:
            out.append((f"executor, {n} runs", "Dask overhead per run vs warm pool",
                        _f(sc["dask_overhead_per_run_s"] * 1e3, "{:.0f}"), "-", "ms", "-", ""))
    rp = res.get("report", {})
    if "cached" in rp:
        out.append(("report --quick", "first (runs computed)", _f(rp["first"]["wall_s"]), "-",
                    "s", "-", f"{rp['runs_computed']} runs"))
        out.append(("report --quick", "cold render (runs cached)",
                    _f(rp["cold_render"]["wall_s"]), "-", "s", "-", ""))
        out.append(("report --quick", "re-render from the cache", _f(rp["cached"]["wall_s"]),
                    "-", "s", "-", f"target {rp['target_cached_s']} s"))
    return out


def table(res: dict) -> str:
    head = ("case", "configuration", "median", "p95", "unit", "ratio (x faster)", "notes")
    body = rows(res)
    w = [max(len(str(r[i])) for r in [head, *body]) for i in range(len(head))]
    line = "| " + " | ".join(h.ljust(w[i]) for i, h in enumerate(head)) + " |"
    sep = "|" + "|".join("-" * (x + 2) for x in w) + "|"
    lines = [line, sep]
    lines += ["| " + " | ".join(str(c).ljust(w[i]) for i, c in enumerate(r)) + " |"
              for r in body]
    m = res["machine"]
    lines.append("")
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, "
                 f"CasADi {m['casadi']}; load average at start {m['load_average']}")
    lines.append(f"quality check: unicycle, per run: {res['quality_tolerance']}")
    if "quality_fish" in res:
        lines.append(f"quality check, {res['quality_fish']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    ap.add_argument("--quick", action="store_true",
                    help="tiny durations, one repeat, no full study (smoke test)")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    res = run_all(quick=args.quick)
    print(table(res))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
