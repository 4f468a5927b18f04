"""Fish NMPC per-step solve time over real closed-loop runs (O1 and O2, static target).

Run ``python -m benchmarks.bench_fish [--quick] [--solver NAME] [--compare NAME ...]
[--check [--reference FILE]] [--calibrate] [--seeds S] [--json FILE]``. Reports, for each
metric, the median and 95th percentile of the NMPC solve time per control step, the mean
iteration count and the number of failed solves, using the fish defaults of
``obsanalysis.models.glider`` (1 s steps, 10 s horizon, 2 RK4 sub-steps per step in the
prediction). The default configuration
(``"auto"``) is, on the fish, FATROP on the stage-ordered NLP whose derivatives are
assembled from per-stage functions compiled to C (``"fatrop-stages"`` in
:mod:`obsanalysis.nmpc`); ``--solver sqp-stages`` measures the compiled SQP whose first
step per solve takes the exact Hessian assembled from per-stage functions, ``--solver
ipopt`` the robust single-shooting IPOPT whose exact Hessian CasADi evaluates on the whole
rollout. ``--compare NAME`` (repeatable) runs that solver's ensemble too,
right after the configuration's in the same process, for side-by-side figures (with
``--check`` its own checks as well); ``retries`` count the steps where the primary solver
failed and IPOPT solved. The first call also builds
(and, on a cold cache, compiles) the NLP: a 5-step warm-up run precedes the timed runs,
and ``wall_s`` includes it.

``--check`` runs the configuration (the fish's default tolerance, 1e-6) and the
reference, ``solver = "ipopt"`` at ``tol = 1e-6``, over seeds ``0 .. S-1``
(``--seeds``, default 8) and applies the ensemble non-inferiority check of
:func:`benchmarks.common.ensemble_quality_check` (paired per-seed differences, upper 95 %
t limit of their mean within 10 % or 0.02 m of the IPOPT mean; see
:data:`benchmarks.common.ENSEMBLE_NOTE` for why one run is not enough on the fish). The
per-run check of seed 0 (:func:`benchmarks.common.quality_check`) is reported beside it
for contrast only, and so is the per-step optimality of seed 0's run
(:func:`open_loop_gap`: at each step the same NLP solved by IPOPT at ``tol = 1e-6``).
The configuration's runs are timed one after the other in this
process; IPOPT's seed 0 runs alone for the ratio and its other seeds on a 2-process pool
(:func:`benchmarks.common.seed_runs`).

``--reference FILE`` (with ``--check``) takes the IPOPT ensembles from an earlier result
file of this benchmark with the same settings instead of running them again; its seed 0
is re-run and must reproduce the recorded statistics (:func:`recorded_reference`).

``--calibrate`` applies the same check to two correct solvers, IPOPT ``tol = 1e-9``
against IPOPT ``tol = 1e-6``, to show how the check (and the per-run one) behave when
nothing is wrong.

``--quick`` (60 s runs, 2 seeds unless ``--seeds``) is a smoke test: its checks are
reported but marked not conclusive.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from obsanalysis.settings import SOLVERS, make_settings

if __package__ in (None, ""):  # run as a script: make ``benchmarks.common`` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RUNS = (("O1", 0.6), ("O2", 0.4))
QUICK_SEEDS = 2
REF_TOL = 1e-6  # the reference: solver = "ipopt" at this tolerance (the fish default)
CALIBRATE_TOL = 1e-9  # --calibrate: IPOPT at this tolerance against the reference


def _ensemble(c, seeds: int, jobs: int = 1) -> dict:
    """:func:`benchmarks.common.seed_runs`, with progress lines on stderr (runs are long)."""
    from benchmarks.common import seed_runs

    def log(rec):
        n = c.nmpc
        print(f"  fish {n.metric} {n.solver} tol {n.tol:g} seed {rec['seed']}: median "
              f"{rec['median_ms']:.1f} ms, failures {rec['failures']}", file=sys.stderr,
              flush=True)

    r = seed_runs(c, seeds, jobs, log=log)
    n = c.nmpc
    print(f"fish {n.metric} {n.solver} tol {n.tol:g}: {seeds} seeds in {r['wall_s']:.0f} s, "
          f"median {r['median_ms']:.1f} ms", file=sys.stderr, flush=True)
    return r


def open_loop_gap(c) -> dict:
    """Per-step optimality of ``c``'s solver against IPOPT on the same NLP, along its run.

    At every control step of one closed-loop run of ``c`` the same step (state, bounds,
    warm start: :attr:`obsanalysis.nmpc.NMPC.last_args`) is also solved by the robust
    single-shooting IPOPT at ``tol =`` :data:`REF_TOL`, and the two objective values of
    problem (4) are compared. Unlike the closed-loop statistics this is not blurred by
    how far two correct solvers' closed loops drift apart: a fast solver that finds worse
    plans shows here step by step.

    Returns
    -------
    dict
        ``steps`` compared (both solvers succeeded, the fast one without retry),
        ``median_rel_gap`` of ``(f_fast - f_ipopt) / |f_ipopt|``, the fractions of steps
        where the fast plan is better (``frac_better``), worse by more than 1e-3
        (``frac_worse_1e-3``) and by more than 1 % (``frac_worse_1e-2``), and
        ``max_rel_worse``.
    """
    import numpy as np

    from benchmarks.common import step_gaps
    from obsanalysis.runtime.closed_loop import build, resolve

    run = resolve(c)
    g = step_gaps(c, build(run).nmpc, REF_TOL)  # simulate(c) reuses this NMPC
    return {"steps": int(g.size), "median_rel_gap": float(np.median(g)),
            "frac_better": float(np.mean(g < 0)), "frac_worse_1e-3": float(np.mean(g > 1e-3)),
            "frac_worse_1e-2": float(np.mean(g > 1e-2)), "max_rel_worse": float(g.max())}


def recorded_reference(path: str, metric: str, config, seeds: int) -> dict:
    """The IPOPT reference ensemble of ``metric`` from an earlier ``--check`` result file,
    verified against a fresh run of its seed 0.

    A run is a pure function of its configuration, so the reference of an earlier run of
    this benchmark serves again when the settings it records (step, horizon, sub-steps,
    duration, seeds) are this run's and its seed 0 reproduces: seed 0 of the reference is
    run again here (alone, timed: its figures replace the recorded timing) and each of
    its quality statistics must equal the recorded one to 1e-9 (relative), else
    ``ValueError``. Saves the other seeds' IPOPT runs (about 8 minutes a metric here).
    """
    with open(path) as fh:
        old = json.load(fh)
    st = old["settings"]
    want = {"dt": config.simulation.dt, "horizon": config.nmpc.horizon, "N": config.N,
            "predict_substeps": config.ekf.predict_substeps,
            "plant_substeps": config.simulation.plant_substeps,
            "duration_s": config.simulation.duration, "ipopt_tol": REF_TOL}
    diff = {k: (st.get(k), v) for k, v in want.items() if st.get(k) != v}
    if diff:
        raise ValueError(f"{path}: recorded settings differ from this run's: {diff}")
    ref = dict(old[metric]["ipopt"])
    runs = sorted(ref["runs"], key=lambda r: r["seed"])
    if [r["seed"] for r in runs[:seeds]] != list(range(seeds)):
        raise ValueError(f"{path}: the reference of {metric} lacks seeds 0..{seeds - 1}")
    fresh = _ensemble(config.replace(solver="ipopt", tol=REF_TOL, seed=0), 1)
    for key, v in fresh["runs"][0]["quality"].items():
        r = runs[0]["quality"][key]
        if not abs(v - r) <= 1e-9 * max(abs(r), 1e-12):
            raise ValueError(f"{path}: IPOPT seed 0 no longer reproduces {key} of "
                             f"{metric} ({v!r} against the recorded {r!r})")
    ref.update({k: fresh[k] for k in ("median_ms", "p95_ms", "mean_ms", "n")},
               runs=runs[:seeds], n_runs=seeds,
               timing=f"seed 0 alone in one process; seeds 1..{seeds - 1} recorded in "
                      f"{path} (quality only; seed 0 reproduced)")
    for k in ("timed_seeds", "pool_median_ms", "wall_s"):
        ref.pop(k, None)
    return ref


def _row(r: dict, seeds: int) -> dict:
    """The timing and failure figures of one :func:`benchmarks.common.seed_runs` result."""
    n = r["steps_per_run"] * len(r["runs"])
    retries = sum(x.get("retries", 0) for x in r["runs"])
    return {**{k: r[k] for k in ("median_ms", "p95_ms", "mean_iterations", "failures",
                                 "wall_s", "timing", "runs")},
            "n_solves": r["steps_per_run"], "seeds": seeds, "retries": retries,
            "retries_per_1000": 1000 * retries / n if n else 0.0,
            "failures_per_1000": 1000 * r["failures"] / n if n else 0.0}


def run(quick: bool = False, solver: str = "auto", check: bool = False,
        seeds: int | None = None, calibrate: bool = False, duration: float | None = None,
        jobs: int = 2, compare=(), reference: str | None = None) -> dict:
    """Benchmark the fish NMPC in closed loop.

    Parameters
    ----------
    quick : bool
        60 s of simulated time per run instead of 300 s, and :data:`QUICK_SEEDS` seeds:
        a smoke test whose checks are marked not conclusive.
    solver : str
        The NMPC solver of the benchmarked configuration (``"auto"``, the default).
    check : bool
        Also run the reference, ``solver = "ipopt"`` at ``tol =`` :data:`REF_TOL`, over
        the same seeds and apply the ensemble check.
    seeds : int, optional
        Seeds ``0 .. seeds-1``. Default: 1 without a check, else
        :data:`benchmarks.common.ENSEMBLE_SEEDS` (8), or :data:`QUICK_SEEDS` with ``quick``.
    calibrate : bool
        Also compare IPOPT ``tol = 1e-9`` with IPOPT ``tol = 1e-6`` by the same checks.
    duration : float, optional
        Simulated seconds per run, overriding ``quick``'s 60 s and the default 300 s.
    jobs : int
        Pool processes for the IPOPT ensembles (seeds ``1 ..``; their seed 0 is timed alone).
    compare : sequence of str
        Other solvers run over the same seeds right after the configuration's (serial, in
        this process): their figures under ``"compare"``, with ``check`` their checks.
    reference : str, optional
        With ``check``: take the IPOPT ensembles from this earlier result file
        (:func:`recorded_reference`) instead of running them.

    Returns
    -------
    dict
        ``{metric: {"alpha", "median_ms", "p95_ms", "mean_iterations", "failures",
        "n_solves", "wall_s", "seeds", "timing", "runs"[, "ipopt", "quality_check",
        "per_run_check_seed0", "ratio_vs_ipopt", "open_loop_seed0"]}}`` (the last from
        :func:`open_loop_gap`), ``"calibrate"`` (with
        ``calibrate``: per metric ``"tol_1e-09"``, ``"tol_1e-06"`` and both checks) and
        ``"settings"`` (step, horizon, sub-steps, solver, duration, seeds, conclusive).
    """
    from benchmarks.common import ENSEMBLE_SEEDS, compare_runs, ratio

    if seeds is None:
        seeds = 1 if not (check or calibrate) else QUICK_SEEDS if quick else ENSEMBLE_SEEDS
    if (check or calibrate) and seeds < 2:
        raise ValueError("--check and --calibrate need at least 2 seeds")
    if duration is None:
        duration = 60.0 if quick else 300.0
    conclusive = not quick and duration >= 300.0 and seeds >= ENSEMBLE_SEEDS
    out: dict = {}
    config = None
    for metric, alpha in RUNS:
        config = make_settings(**{"model": "fish", "target": "static", "metric": metric,
                              "alpha": alpha, "solver": solver, "duration": duration})
        fast = _ensemble(config, seeds)  # serial, after a 5-step warm-up: the timed figures
        row = {"alpha": alpha, **_row(fast, seeds)}
        others = {name: _ensemble(config.replace(solver=name), seeds) for name in compare}
        ref = None
        if check and reference:
            ref = recorded_reference(reference, metric, config, seeds)
        elif check or calibrate:
            ref = _ensemble(config.replace(solver="ipopt", tol=REF_TOL), seeds, jobs=jobs)
        if check:
            row["ipopt"] = ref
            row.update(compare_runs(fast, ref, conclusive))
            row["ratio_vs_ipopt"] = ratio(ref["median_ms"], fast["median_ms"])
            row["open_loop_seed0"] = open_loop_gap(config.replace(seed=0))
        for name, r in others.items():
            o = row.setdefault("compare", {})[name] = _row(r, seeds)
            o["time_ratio"] = ratio(r["median_ms"], fast["median_ms"])  # x faster
            if check:
                o.update(compare_runs(r, ref, conclusive))
                o["open_loop_seed0"] = open_loop_gap(config.replace(seed=0, solver=name))
        if calibrate:
            tight = _ensemble(config.replace(solver="ipopt", tol=CALIBRATE_TOL), seeds,
                              jobs=jobs)
            out.setdefault("calibrate", {})[metric] = {
                "alpha": alpha, f"tol_{CALIBRATE_TOL:.0e}": tight,
                f"tol_{REF_TOL:.0e}": ref, **compare_runs(tight, ref, conclusive)}
        out[metric] = row
    out["settings"] = {"dt": config.simulation.dt, "horizon": config.nmpc.horizon, "N": config.N,
                       "predict_substeps": config.ekf.predict_substeps,
                       "plant_substeps": config.simulation.plant_substeps,
                       "solver": config.nmpc.solver,
                       "tol": config.nmpc.tol, "ipopt_tol": REF_TOL,
                       "duration_s": duration, "seeds": seeds, "conclusive": conclusive,
                       "ipopt_jobs": jobs, "compare": list(compare),
                       "reference": reference}
    return out


def _check_lines(names: tuple[str, str], q: dict, q0: dict) -> list[str]:
    """A readable table of one ensemble check and the per-run check of seed 0 beside it."""
    from benchmarks.common import quality_label

    head = ("statistic", f"mean {names[0]}", f"mean {names[1]}", "mean diff",
            "upper 95%", "margin", "ensemble", "seed 0 only")
    body = []
    for key, st in q["stats"].items():
        s0 = q0["stats"][key]
        body.append((key, f"{st['mean_fast']:.4f}", f"{st['mean_ref']:.4f}",
                     f"{st['mean_difference']:+.4f}", f"{st['upper_bound']:+.4f}",
                     f"{st['margin']:.4f}", "ok" if st["ok"] else "WORSE",
                     f"{s0['value']:.4f} vs {s0['reference']:.4f} "
                     f"{'ok' if s0['ok'] else 'FAIL'}"))
    w = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    lines = ["  " + "  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip()
             for r in [head, *body]]
    d = q["diverged"]
    lines.append(f"  EKF diverged: {d['fast']} vs {d['ref']} "
                 f"({'ok' if d['ok'] else 'TOO MANY'})")
    lines.append(f"  ensemble check: {quality_label(q)};  per-run check (seed 0): "
                 f"{'passes' if q0['passes'] else 'FAILS'}")
    return lines


def report(res: dict) -> str:
    """The printed form of :func:`run`'s result."""
    st = res["settings"]
    lines = [f"fish, static target, {st['duration_s']:.0f} s runs, seeds 0..{st['seeds'] - 1}"
             f"{'' if st['conclusive'] else ' (smoke test: checks not conclusive)'}"]
    for metric, _ in RUNS:
        r = res[metric]
        lines.append(f"fish {metric} alpha={r['alpha']} ({st['solver']}, tol {st['tol']:g}): "
                     f"median {r['median_ms']:.1f} ms, p95 {r['p95_ms']:.1f} ms, mean iterations "
                     f"{r['mean_iterations']:.1f}, failures {r['failures']}/"
                     f"{r['n_solves'] * r['seeds']}, retries {r['retries']}, wall "
                     f"{r['wall_s']:.1f} s ({r['timing']})")
        if "quality_check" in r:
            ref = r["ipopt"]
            lines.append(f"  ipopt tol {REF_TOL:g}: median {ref['median_ms']:.1f} ms, p95 "
                         f"{ref['p95_ms']:.1f} ms (seed 0 alone), mean iterations "
                         f"{ref['mean_iterations']:.1f}, failures {ref['failures']}; "
                         f"{r['ratio_vs_ipopt']:.1f}x faster")
            lines += _check_lines((st["solver"], "ipopt"), r["quality_check"],
                                  r["per_run_check_seed0"])
            g = r["open_loop_seed0"]
            lines.append(f"  per step, same state (seed 0, {g['steps']} steps): objective "
                         f"vs ipopt tol {REF_TOL:g} median {g['median_rel_gap']:+.1e} "
                         f"relative, better in {100 * g['frac_better']:.0f} %, worse by "
                         f"> 1e-3 in {100 * g['frac_worse_1e-3']:.0f} %, by > 1 % in "
                         f"{100 * g['frac_worse_1e-2']:.0f} %, at most "
                         f"{100 * g['max_rel_worse']:.1f} % worse")
        for name, o in r.get("compare", {}).items():
            lines.append(f"  {name}: median {o['median_ms']:.1f} ms, p95 {o['p95_ms']:.1f} ms, "
                         f"mean iterations {o['mean_iterations']:.1f}, failures "
                         f"{o['failures']}, retries {o['retries']}; {st['solver']} is "
                         f"{o['time_ratio']:.2f}x faster")
            if "quality_check" in o:
                lines += _check_lines((name, "ipopt"), o["quality_check"],
                                      o["per_run_check_seed0"])
                g = o["open_loop_seed0"]
                lines.append(f"  {name} per step (seed 0, {g['steps']} steps): median "
                             f"{g['median_rel_gap']:+.1e}, worse by > 1e-3 in "
                             f"{100 * g['frac_worse_1e-3']:.0f} %, at most "
                             f"{100 * g['max_rel_worse']:.1f} % worse")
    for metric, c in res.get("calibrate", {}).items():
        lines.append(f"calibration, fish {metric} alpha={c['alpha']}: ipopt tol "
                     f"{CALIBRATE_TOL:g} against ipopt tol {REF_TOL:g} (two correct solvers)")
        lines += _check_lines((f"tol {CALIBRATE_TOL:g}", f"tol {REF_TOL:g}"), c["quality_check"],
                              c["per_run_check_seed0"])
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"60 s runs, {QUICK_SEEDS} seeds: a smoke test (not conclusive)")
    ap.add_argument("--solver", default="auto", choices=SOLVERS,
                    help="NMPC solver (default: auto)")
    ap.add_argument("--compare", action="append", default=[], choices=SOLVERS,
                    help="also run this solver over the same seeds, side by side")
    ap.add_argument("--check", action="store_true",
                    help="also run solver=ipopt, tol 1e-6 over the seeds; ensemble check")
    ap.add_argument("--calibrate", action="store_true",
                    help="apply the same check to ipopt tol 1e-9 against ipopt tol 1e-6")
    ap.add_argument("--seeds", type=int,
                    help=f"seeds 0..S-1 (default: 8 with --check/--calibrate, "
                         f"{QUICK_SEEDS} with --quick, else 1)")
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--reference", metavar="FILE",
                    help="with --check: the IPOPT ensembles of this earlier result file "
                         "(same settings; its seed 0 is run again and must reproduce)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    res = run(quick=a.quick, solver=a.solver, check=a.check, seeds=a.seeds,
              calibrate=a.calibrate, compare=a.compare, reference=a.reference)
    res["total_wall_s"] = time.perf_counter() - t0
    res["command"] = "python -m benchmarks.bench_fish " + " ".join(sys.argv[1:])
    print(report(res))
    print(json.dumps(res["settings"]))
    if a.check or a.calibrate:
        from benchmarks.common import ENSEMBLE_NOTE

        print(f"quality check: {ENSEMBLE_NOTE}")
    print(f"total wall {res['total_wall_s']:.0f} s")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1)
