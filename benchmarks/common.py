"""Shared helpers: timing statistics, controllers swapped into the real closed loop, quality."""

from __future__ import annotations

import math
import os
import platform
import time
from contextlib import contextmanager

import numpy as np

from obsanalysis.runtime.closed_loop import build, resolve, simulate
from obsanalysis.settings import make_settings
from obsanalysis.stats import mean_ci
from obsanalysis.study.executor import execute

# Quality check: a statistic of the fast configuration "matches" the reference's when it
# is within REL_TOL (relative) or ABS_TOL metres (absolute) of it, whichever is looser.
REL_TOL = 0.10
ABS_TOL = 0.02
QUALITY_KEYS = (("estimation_error", "mean"), ("estimation_error", "max"),
                ("tracking_error", "mean"), ("tracking_error", "final"))
QUALITY_NOTE = (
    f"estimation error mean/max and tracking error mean/final within {REL_TOL:.0%} "
    f"or {ABS_TOL} m of the IPOPT baseline's (same seed, noise, start). The NMPC cost is "
    "non-convex and both solvers stop at tol 1e-6, so the two closed loops separate "
    "slowly over hundreds of steps; 10 % is well below the differences between alpha "
    "settings that the paper's claims rest on, and far below a qualitatively wrong loop "
    "(e.g. tracking error several times larger)."
)
ENSEMBLE_SEEDS = 8
ENSEMBLE_NOTE = (
    "fish: ensemble non-inferiority over seeds 0..S-1 (S = 8 in the full runs). For each of "
    "estimation error mean/max and tracking error mean/final, the paired per-seed "
    "differences d_s = fast_s - ipopt_s (solver 'ipopt' at tol 1e-6) must have an upper "
    "95 % t-confidence limit of their "
    f"mean (upper end of the two-sided interval, S-1 dof) <= max({REL_TOL:.0%} of the "
    f"IPOPT ensemble mean, {ABS_TOL} m); the fast configuration may have at most one more "
    "EKF-diverged run than IPOPT. Only 'worse' is tested: being better is never a "
    "failure. The per-run check is not used for the fish because its 18-state closed loop "
    "separates under tiny solver differences (non-convex cost, a bifurcation in which way "
    "to turn): IPOPT against itself, tol 1e-6 vs the strictly more accurate 1e-9 (O1 "
    "alpha 0.6, static target, seed 0, 300 s), gives tracking error mean 3.80 m vs 2.55 m "
    "(33 % apart) and estimation error mean 0.086 vs 0.078 m (version 0.2, before the "
    "flow-angle regularisation), so one run cannot tell a correct fast solver from a "
    "wrong one. Eight seeds can: calibrated the same way on the circling glider "
    "(bench_fish.py --calibrate, 2026-12-17), IPOPT at 1e-9 passes against IPOPT at 1e-6 "
    "on every statistic, the final tracking error within 0.004 (O1) and 0.005 m (O2) "
    "(upper limits 0.010 and 0.040 against margins 0.084 and 0.087 m); before the "
    "circling supervisor (2026-12-13) the two IPOPTs failed it on the O1 tracking error. "
    "The per-step optimality against IPOPT on the "
    "same NLP (bench_fish.open_loop_gap) is the second test of a fast solver."
)


def stats_ms(values) -> dict:
    """Median, 95th percentile and mean of per-call times in ms."""
    v = np.asarray(values, float)
    if v.size == 0:
        return {"median_ms": None, "p95_ms": None, "mean_ms": None, "n": 0}
    return {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)),
            "mean_ms": float(v.mean()), "n": int(v.size)}


def timed(fn, repeats: int, warmup: int = 1) -> dict:
    """Wall time of ``fn()`` in ms over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return stats_ms(times)


def config(**values):
    """A run configuration (the model's defaults, then ``values``)."""
    return make_settings(**values)


@contextmanager
def controller(c, make):
    """Replace the NMPC of the built configuration ``c`` by ``make(built, resolved_config)``.

    The closed loop (plant, noise, EKF, supervisor, clipping) stays the package's own, so
    a baseline controller sees exactly the same problem, start and noise.
    """
    run = resolve(c)
    rc = run.settings
    b = build(run)
    ctrl = make(b, rc)
    orig = b.nmpc.solve
    b.nmpc.solve = ctrl.solve
    try:
        yield ctrl
    finally:
        b.nmpc.solve = orig


def _warm_up(c, make=None) -> None:
    """A 5-step run of ``c`` in this process: builds (and on a cold cache compiles) the NLP."""
    warm = c.replace(duration=min(c.simulation.duration, 5 * c.simulation.dt))
    if make is None:
        simulate(warm)
    else:
        with controller(warm, make):
            simulate(warm)


def run_record(summary: dict, arrays: dict) -> tuple[dict, np.ndarray]:
    """What one closed-loop run contributes to a benchmark.

    Parameters
    ----------
    summary, arrays : dict
        The result of :func:`obsanalysis.runtime.closed_loop.simulate`.

    Returns
    -------
    record : dict
        ``seed``, ``quality`` (the :data:`QUALITY_KEYS` statistics as ``"group_stat"``),
        ``ekf_diverged``, ``failures``, ``mean_iterations``, ``n_solves``, ``median_ms``
        (and ``retries`` when the solver reports them).
    solve_ms : numpy.ndarray
        The per-step NMPC solve times of the run, in ms.
    """
    s = summary["solver"]
    times = np.asarray(arrays["solve_ms"], float)
    rec = {"seed": int(summary["config"]["scenario"]["seed"]),
           "quality": {f"{a}_{b}": summary[a][b] for a, b in QUALITY_KEYS},
           "ekf_diverged": bool(summary["ekf"]["diverged"]), "failures": int(s["failures"]),
           "mean_iterations": float(s["mean_iterations"]), "n_solves": int(s["n_solves"]),
           "median_ms": stats_ms(times)["median_ms"]}
    if "retries" in s:
        rec["retries"] = s["retries"]
    return rec, times


def closed_loop_stats(c, repeats: int, make=None) -> dict:
    """Per-step solve statistics pooled over ``repeats`` closed-loop runs (one warm-up).

    ``make`` builds a replacement controller (see :func:`controller`); ``None`` runs the
    configuration's own NMPC.
    """
    def run():
        if make is None:
            return simulate(c)
        with controller(c, make):
            return simulate(c)

    _warm_up(c, make)
    recs, times = zip(*(run_record(*run()) for _ in range(repeats)))
    last = recs[-1]
    out = stats_ms(np.concatenate(times))
    out.update({"mean_iterations": float(np.mean([r["mean_iterations"] for r in recs])),
                "failures": sum(r["failures"] for r in recs), "n_runs": repeats,
                "steps_per_run": last["n_solves"], "quality": last["quality"],
                "ekf_diverged": last["ekf_diverged"]})
    if "retries" in last:
        out["retries"] = last["retries"]
    return out


def seed_runs(c, seeds: int, jobs: int = 1, log=None, keep_summary: bool = False) -> dict:
    """Closed-loop runs of ``c`` with seeds ``0 .. seeds-1``: per-seed quality, pooled times.

    Parameters
    ----------
    c : obsanalysis.settings.Settings
        The configuration; its ``seed`` is replaced by each seed in turn.
    seeds : int
        Number of seeds (at least 1).
    jobs : int
        ``1``: every run in this process, one after the other, after a 5-step warm-up; the
        timing figures pool the per-step solve times of all runs. Use it for the fast
        configuration (a few seconds per 300 s run), whose times are the ones compared.
        ``> 1``: seed 0 runs in this process (after the warm-up) *before* the pool starts,
        alone on the machine, and is the only run whose times make the timing figures;
        seeds ``1 ..`` then run on a ``jobs``-process spawn pool
        (:func:`obsanalysis.study.executor.execute`; processes because IPOPT is not
        thread-safe). Use it for a slow reference (IPOPT, about 45 s per 300 s fish run)
        whose median is only a ratio's denominator: pool workers compete for cores
        and memory bandwidth with each other, so their times (``pool_median_ms``, for
        information) would bias a comparison. A run is a pure function of its
        configuration, so where it ran does not change its quality statistics.
    log : callable, optional
        Called as ``log(record)`` after each run (progress of long ensembles).
    keep_summary : bool
        Keep each run's whole ``summary`` in its record (``record["summary"]``).

    Returns
    -------
    dict
        ``median_ms``, ``p95_ms``, ``mean_ms``, ``n`` (see :func:`stats_ms`, over the timed
        runs), ``timed_seeds``, ``timing`` (text), ``mean_iterations`` and ``failures``
        (over all runs), ``n_runs``, ``steps_per_run``, ``n_diverged``, ``wall_s``,
        ``runs`` (one :func:`run_record` per seed, in seed order) and, with a pool,
        ``pool_median_ms``.

    Raises
    ------
    RuntimeError
        If a pool run failed (the ensemble would be incomplete).
    """
    if seeds < 1:
        raise ValueError("seeds must be at least 1")
    t0 = time.perf_counter()
    configs = [c.replace(seed=s) for s in range(seeds)]
    serial = configs if jobs == 1 else configs[:1]
    _warm_up(c)
    recs, timed = [], []
    for cs in serial:
        summary, arrays = simulate(cs)
        rec, times = run_record(summary, arrays)
        if keep_summary:
            rec["summary"] = summary
        recs.append(rec)
        timed.append(times)
        if log is not None:
            log(rec)
    out = stats_ms(np.concatenate(timed))
    pooled = []
    if len(configs) > len(serial):
        for i, result, error in execute(configs[len(serial):], worker=simulate, jobs=jobs):
            if error is not None:
                raise RuntimeError(f"seed {configs[len(serial) + i].scenario.seed}: {error}")
            rec, times = run_record(*result)
            if keep_summary:
                rec["summary"] = result[0]
            recs.append(rec)
            pooled.append(times)
            if log is not None:
                log(rec)
        out["pool_median_ms"] = stats_ms(np.concatenate(pooled))["median_ms"]
    recs.sort(key=lambda r: r["seed"])
    out.update({
        "timed_seeds": [cs.scenario.seed for cs in serial],
        "timing": ("every run serial in one process" if len(serial) == len(configs) else
                   f"seed 0 alone in one process; seeds 1..{seeds - 1} on a {jobs}-process "
                   "pool (quality only)"),
        "mean_iterations": float(np.mean([r["mean_iterations"] for r in recs])),
        "failures": sum(r["failures"] for r in recs), "n_runs": seeds,
        "steps_per_run": recs[0]["n_solves"],
        "n_diverged": sum(r["ekf_diverged"] for r in recs),
        "wall_s": time.perf_counter() - t0, "runs": recs})
    return out


def step_gaps(c, nm, ref_tol: float) -> np.ndarray:
    """Per-step relative objective gaps ``(f - f_ipopt) / |f_ipopt|`` of the NMPC ``nm``
    along one closed loop of ``c``.

    At every control step the same step (state, bounds, warm start: ``nm.last_args``) is
    also solved by the robust single-shooting IPOPT at ``tol = ref_tol`` and both plans
    are valued by problem (4)'s objective; steps where ``nm``'s plan was not its own
    (failed or retried) or IPOPT failed are left out. ``nm`` must be the NMPC that
    ``simulate(c)`` uses (``build``'s cached one, or one swapped in for it).
    """
    run = resolve(c)
    ref = build(run.replace(solver="ipopt", tol=ref_tol)).nmpc.ipopt  # same NLP
    nlp_f = ref.get_function("nlp_f")
    gaps, solve = [], nm.solve

    def both(*a, **k):
        res = solve(*a, **k)
        args = nm.last_args
        sol = ref(**args)
        if res.ok and not res.retried and ref.stats()["success"]:
            f_fast = float(nlp_f(res.plan.ravel(), args["p"]))
            f_ref = float(sol["f"])
            gaps.append((f_fast - f_ref) / max(abs(f_ref), 1e-12))
        return res

    nm.solve = both
    try:
        simulate(c)
    finally:
        del nm.solve  # back to the method
    return np.asarray(gaps)


def quality_check(fast: dict, ref: dict) -> dict:
    """Compare the closed-loop statistics of ``fast`` with those of ``ref``."""
    rows, ok = {}, True
    for key, r in ref["quality"].items():
        f = fast["quality"][key]
        tol = max(REL_TOL * abs(r), ABS_TOL)
        good = abs(f - r) <= tol
        ok = ok and good
        rows[key] = {"value": f, "reference": r, "tolerance": tol, "ok": bool(good)}
    ok = ok and fast["ekf_diverged"] == ref["ekf_diverged"]
    return {"passes": bool(ok), "stats": rows}


def ensemble_quality_check(fast: dict, ref: dict, conclusive: bool = True) -> dict:
    """Paired multi-seed non-inferiority of ``fast`` against ``ref`` (see :data:`ENSEMBLE_NOTE`).

    For each statistic of :data:`QUALITY_KEYS` the per-seed differences
    ``d_s = fast_s - ref_s`` are formed over the seeds both ensembles ran; the statistic
    passes when the upper limit of the 95 % Student-t interval of their mean
    (:func:`obsanalysis.stats.mean_ci`, ``S - 1`` degrees of freedom) is at most the margin
    ``max(REL_TOL * |mean(ref)|, ABS_TOL)``. The limit is the upper end of the two-sided
    95 % interval, i.e. a one-sided 97.5 % bound: the usual non-inferiority criterion
    (one-sided alpha 0.025), slightly stricter than a one-sided 95 % bound. A non-finite
    difference fails its statistic. EKF divergence: ``fast`` may have at most one
    diverged run more than ``ref``.

    Parameters
    ----------
    fast, ref : dict
        Results of :func:`seed_runs` (anything with ``"runs"``, a list of records with
        ``"seed"``, ``"quality"`` and ``"ekf_diverged"``).
    conclusive : bool
        ``False`` marks a smoke-test ensemble (few seeds, short runs): the verdict is
        reported but says nothing about the configuration.

    Returns
    -------
    dict
        ``passes``, ``n_seeds``, ``conclusive``, ``note``, ``diverged`` (``fast``, ``ref``,
        ``ok``) and ``stats``: per statistic ``mean_fast``, ``mean_ref``,
        ``mean_difference``, ``upper_bound``, ``margin``, ``ok``.

    Raises
    ------
    ValueError
        If the two ensembles share fewer than two seeds (no interval).
    """
    f_by, r_by = ({r["seed"]: r for r in x["runs"]} for x in (fast, ref))
    seeds = sorted(set(f_by) & set(r_by))
    if len(seeds) < 2:
        raise ValueError(f"an ensemble check needs at least 2 common seeds, not {len(seeds)}")
    f_runs, r_runs = [f_by[s] for s in seeds], [r_by[s] for s in seeds]
    rows, ok = {}, True
    for key in f_runs[0]["quality"]:
        fv = np.array([r["quality"][key] for r in f_runs], float)
        rv = np.array([r["quality"][key] for r in r_runs], float)
        d = fv - rv
        finite = bool(np.all(np.isfinite(d)))
        m, _, upper = mean_ci(d) if finite else (math.nan, math.nan, math.inf)
        margin = max(REL_TOL * abs(float(np.mean(rv))), ABS_TOL)
        good = finite and upper <= margin
        ok = ok and good
        rows[key] = {"mean_fast": float(np.mean(fv)), "mean_ref": float(np.mean(rv)),
                     "mean_difference": m, "upper_bound": upper, "margin": margin,
                     "ok": bool(good)}
    n_f = sum(r["ekf_diverged"] for r in f_runs)
    n_r = sum(r["ekf_diverged"] for r in r_runs)
    div_ok = n_f <= n_r + 1
    note = (f"{len(seeds)} seeds, paired differences, upper 95 % t limit <= "
            f"max({REL_TOL:.0%} of the reference mean, {ABS_TOL} m); EKF diverged "
            f"{n_f} vs {n_r} (at most one more allowed)")
    if not conclusive:
        note += "; smoke test (few seeds / short runs), not conclusive"
    return {"passes": bool(ok and div_ok), "n_seeds": len(seeds), "conclusive": conclusive,
            "stats": rows, "diverged": {"fast": n_f, "ref": n_r, "ok": div_ok},
            "note": note}


def compare_runs(fast: dict, ref: dict, conclusive: bool = True) -> dict:
    """The ensemble check of two :func:`seed_runs` results and, beside it, the per-run check.

    Returns
    -------
    dict
        ``"quality_check"`` (:func:`ensemble_quality_check`, the verdict) and
        ``"per_run_check_seed0"`` (:func:`quality_check` of seed 0 alone, for contrast).
    """
    return {"quality_check": ensemble_quality_check(fast, ref, conclusive),
            "per_run_check_seed0": quality_check(fast["runs"][0], ref["runs"][0])}


def quality_label(q: dict | None) -> str:
    """A table cell for a quality check: ``"quality ok (8 seeds)"``, ``"QUALITY DIFFERS"``."""
    if q is None:
        return ""
    if "n_seeds" not in q:
        return "quality ok" if q["passes"] else "QUALITY DIFFERS"
    how = f"{q['n_seeds']} seeds" + ("" if q["conclusive"] else ", smoke test")
    return f"quality ok ({how})" if q["passes"] else f"QUALITY DIFFERS ({how})"


def ratio(baseline_ms, ms):
    """How many times faster ``ms`` is than ``baseline_ms`` (None if either is missing)."""
    if not baseline_ms or not ms:
        return None
    return float(baseline_ms / ms)


def machine() -> dict:
    """Where the figures were measured."""
    import casadi

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh
                       if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "casadi": casadi.__version__, "platform": platform.platform(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}
