"""Shared helpers: timing statistics, controllers swapped into the real closed loop, quality."""

from __future__ import annotations

import time
from contextlib import contextmanager

import numpy as np

from obsanalysis.closed_loop import build, resolve, simulate
from obsanalysis.config import make_config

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
    return make_config(values)


@contextmanager
def controller(c, make):
    """Replace the NMPC of the built configuration ``c`` by ``make(built, resolved_config)``.

    The closed loop (plant, noise, EKF, supervisor, clipping) stays the package's own, so
    a baseline controller sees exactly the same problem, start and noise.
    """
    rc, model = resolve(c)
    b = build(rc, model)
    ctrl = make(b, rc)
    orig = b.nmpc.solve
    b.nmpc.solve = ctrl.solve
    try:
        yield ctrl
    finally:
        b.nmpc.solve = orig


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

    warm = c.replace(duration=min(c.duration, 5 * c.dt))
    if make is None:
        simulate(warm)
    else:
        with controller(warm, make):
            simulate(warm)
    times, iters, fails, summary = [], [], 0, None
    for _ in range(repeats):
        summary, arrays = run()
        times.extend(arrays["solve_ms"].tolist())
        fails += summary["solver"]["failures"]
        iters.append(summary["solver"]["mean_iterations"])
    out = stats_ms(times)
    out.update({"mean_iterations": float(np.mean(iters)), "failures": int(fails),
                "n_runs": repeats, "steps_per_run": int(summary["solver"]["n_solves"]),
                "quality": {f"{a}_{b}": summary[a][b] for a, b in QUALITY_KEYS},
                "ekf_diverged": bool(summary["ekf"]["diverged"])})
    if "retries" in summary["solver"]:
        out["retries"] = summary["solver"]["retries"]
    return out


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


def ratio(baseline_ms, ms):
    """How many times faster ``ms`` is than ``baseline_ms`` (None if either is missing)."""
    if not baseline_ms or not ms:
        return None
    return float(baseline_ms / ms)
