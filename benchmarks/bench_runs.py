"""A whole closed-loop run, and the full default study, default solver against IPOPT; and
the loop's per-step Function calls, ordinary against
:class:`~obsanalysis.runtime.fastcall.FastFunction`.

Run the calls alone: ``python -m benchmarks.bench_runs [--repeats 2000]``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from obsanalysis.runtime.closed_loop import simulate

from .common import config, ratio, stats_ms


def loop_calls(repeats: int = 2000) -> dict:
    """Per call, ordinary ``Function.__call__`` (+ ``np.asarray``) against the buffer path,
    for the EKF's predict and update and the plant step of the unicycle's loop; the two
    alternate call by call (A B A B), medians of the per-call times."""
    import numpy as np

    from obsanalysis.runtime.closed_loop import build, resolve
    from obsanalysis.runtime.fastcall import FastFunction

    run = resolve(config(model="unicycle", metric="O1", alpha=0.5))
    model = run.model
    b = build(run)
    rng = np.random.default_rng(0)
    ne, no = len(b.ekf.est), len(b.ekf.other)
    L = rng.normal(size=(ne, ne))
    z, P, xo = rng.normal(size=ne), L @ L.T + np.eye(ne), rng.normal(size=no)
    u, p = rng.normal(size=model.m), np.asarray(b.mf.p_default, float)
    cases = {"ekf_predict": (b.ekf.predict, (z, P, xo, u, p, 1e-3 * np.eye(ne))),
             "ekf_update": (b.ekf.update, (z, P, xo, np.ones(b.ekf.update.size1_in(3)), p,
                                           1e-2 * np.eye(b.ekf.update.size1_in(3)))),
             "plant_step": (b.F_plant, (rng.normal(size=model.n), u, p))}
    out = {"case": "unicycle, per call", "repeats": repeats}
    for name, (fn, args) in cases.items():
        fast = FastFunction(fn)
        ordinary, buffered = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = fn(*args)  # what the loop did before: DM results to arrays
            [np.asarray(r) for r in (res if isinstance(res, (list, tuple)) else [res])]
            t1 = time.perf_counter()
            fast(*args)
            t2 = time.perf_counter()
            ordinary.append((t1 - t0) * 1e3)
            buffered.append((t2 - t1) * 1e3)
        o, f = stats_ms(ordinary), stats_ms(buffered)
        out[name] = {"ordinary": o, "fast": f, "ratio": ratio(o["median_ms"], f["median_ms"])}
    return out


def closed_loop_run(repeats: int = 3, quick: bool = False) -> dict:
    """Wall time of :func:`obsanalysis.runtime.closed_loop.simulate` (unicycle O1, built once)."""
    duration = 4.0 if quick else 120.0
    out = {"case": f"unicycle static O1 alpha 0.05, {duration:g} s"}
    for solver in ("auto", "ipopt"):
        c = config(model="unicycle", metric="O1", alpha=0.05, duration=duration,
                   solver=solver)
        simulate(c)  # warm-up (and build)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            simulate(c)
            times.append((time.perf_counter() - t0) * 1e3)
        out[solver] = stats_ms(times)
    out["ratio_vs_ipopt"] = ratio(out["ipopt"]["median_ms"], out["auto"]["median_ms"])
    return out


def full_study(jobs: int = 2) -> dict:
    """``run_study("all", tmpdir, jobs=2)`` cold (fresh cache), default solver then IPOPT."""
    from obsanalysis.study.pipeline import run_study

    out = {}
    for solver in ("auto", "ipopt"):
        with tempfile.TemporaryDirectory() as tmp:
            cfg = None
            if solver != "auto":
                cfg = Path(tmp) / "solver.toml"
                cfg.write_text(f'solver = "{solver}"\n')
            t0 = time.perf_counter()
            run_study("all", Path(tmp) / "study", jobs=jobs, config_path=cfg,
                      progress=False)
            out[solver] = {"wall_s": time.perf_counter() - t0}
    out["ratio_vs_ipopt"] = ratio(out["ipopt"]["wall_s"], out["auto"]["wall_s"])
    out["target_s"] = 180.0
    return out


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=2000)
    print(json.dumps(loop_calls(ap.parse_args().repeats), indent=1))
