"""Executor scaling: runs per second on 1 and 2 local workers, and Dask's overhead per run.

The same list of short closed-loop runs is executed serially, on a 2-process pool and on
a 2-worker Dask ``LocalCluster``; each executor is warmed up first (worker start-up and
the one-off NLP builds are excluded), then timed over several repeats. Reported: the
median wall time, runs per second, the 2-worker scaling ratio (ideal 2.0 on 2 free
cores) and Dask's extra wall time per run against the pool.

``python -m benchmarks.bench_scaling [--quick]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import time


def _configs(n: int, duration: float):
    from obsanalysis.settings import make_settings

    alphas = [0.02 + 0.96 * i / max(n - 1, 1) for i in range(n)]
    return [make_settings(**{"model": "unicycle", "metric": "O1", "alpha": a,
                         "duration": duration}) for a in alphas]


def _time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(quick: bool = False) -> dict:
    """Measure the executors on the same runs; returns a dict of medians and ratios."""
    from obsanalysis.runtime.closed_loop import simulate
    from obsanalysis.study.executor import _pool, _serial, execute

    n, duration, repeats = (4, 10.0, 1) if quick else (8, 30.0, 3)
    configs = _configs(n, duration)
    out = {"runs": n, "duration_s": duration, "repeats": repeats}

    def drain(it):
        for _i, _res, err in it:
            if err:
                raise RuntimeError(err)

    drain(_serial(configs[:1], simulate))  # warm: NLP builds in this process
    t1 = _time(lambda: drain(_serial(configs, simulate)), repeats)
    # the pool spawns fresh workers each time; that start-up is part of its real cost
    t2 = _time(lambda: drain(_pool(configs, 2, simulate)), repeats)
    t2w = _warm_pool(configs, repeats)
    out["serial"] = {"wall_s": t1, "runs_per_s": n / t1}
    out["pool_2"] = {"wall_s": t2, "runs_per_s": n / t2, "note": "includes worker start-up"}
    out["pool_2_warm"] = {"wall_s": t2w, "runs_per_s": n / t2w}
    out["scaling_2_over_1"] = t1 / t2w
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        out["dask_2"] = {"skipped": "distributed not installed"}
        return out
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        drain(execute(configs[:2], worker=simulate, client=client))  # warm the workers' builds
        t3 = _time(lambda: drain(execute(configs, worker=simulate, client=client)), repeats)
    out["dask_2"] = {"wall_s": t3, "runs_per_s": n / t3}
    out["dask_overhead_per_run_s"] = (t3 - t2w) / n  # both with warm workers
    return out


def _warm_pool(configs, repeats: int) -> float:
    """A 2-process pool started and warmed once, then timed (the pure scaling figure)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from obsanalysis.runtime.closed_loop import simulate

    with ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as ex:
        list(ex.map(simulate, configs[:2]))
        return _time(lambda: list(ex.map(simulate, configs)), repeats)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    res = run(args.quick)
    print(json.dumps(res, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
