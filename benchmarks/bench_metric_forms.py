"""What the new cost forms cost per NMPC step: ``metric_form`` paper vs information and
``normalise`` none vs each_plan, on the unicycle and a model file, in one run.

``python -m benchmarks.bench_metric_forms [--models unicycle,examples/vehicle_3d_depth.toml]
[--metrics O1,O2,O3,O4] [--duration 30] [--repeats 3] [--solver ipopt] [--json FILE]``

For every model and metric, the four configurations (metric_form, normalise) in
``{paper, information} x {none, each_plan}`` run the same closed loop (static target,
alpha 0.5, seed 0, same start and noise). Each is built and warmed up once (its build
time is recorded apart), then the configurations take turns, ``repeats`` rounds of one
run each, so that a change in the machine's load falls on all of them alike. Per
configuration: the median and 95th percentile of the per-step solve time pooled over
its runs, the mean IPOPT iterations per step, the closed loop's tracking and estimation
error means (the forms plan differently, so the loops differ: these are not a quality
check), and the ratio of its median to the (paper, none) median of the same model and
metric.

O3 has no information form of its own (the trace of the predicted covariance already
uses the filter): its ``information`` rows differ from ``paper`` in nothing but noise of
the timing, which makes them the run's own noise floor. O4 takes the default
``gramian_prior = "filter"`` in both forms.

The default solver is IPOPT (interpreted, nothing compiled): it isolates what the form
adds to the NLP's evaluations and iterations. ``--solver auto`` measures the package's
default path instead, which compiles one library per (model, metric, form) on a cold
cache. Nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import date

import numpy as np

from obsanalysis.runtime.closed_loop import build, resolve, simulate
from obsanalysis.settings import make_settings

from .common import machine, ratio, stats_ms

FORMS = (("paper", "none"), ("information", "none"), ("paper", "each_plan"),
         ("information", "each_plan"))
"""The (metric_form, normalise) pairs measured; the first is each row's baseline."""

DEFAULT_MODELS = ("unicycle", "examples/vehicle_3d_depth.toml")


def _config(model: str, metric: str, form: str, normalise: str, duration: float,
            solver: str):
    return make_settings(model=model, target="static", metric=metric, alpha=0.5,
                         duration=duration, seed=0, solver=solver, metric_form=form,
                         normalise=normalise)


def run(models=DEFAULT_MODELS, metrics=("O1", "O2", "O3", "O4"), duration: float = 30.0,
        repeats: int = 3, solver: str = "ipopt", log=print) -> dict:
    """Per-step solve statistics of every (metric_form, normalise) pair.

    Parameters
    ----------
    models : sequence of str
        Catalogue names or model-file paths.
    metrics : sequence of str
        Observability metrics (``O1`` ... ``O4``).
    duration : float
        Seconds of each closed loop (steps: ``duration / dt``).
    repeats : int
        Rounds; every configuration runs once per round, after one warm-up run.
    solver : str
        ``[nmpc] solver`` of every configuration.
    log : callable
        Progress lines.

    Returns
    -------
    dict
        ``{model: {metric: {"metric_form/normalise": {"median_ms", "p95_ms", "mean_ms",
        "n", "build_s", "mean_iterations", "failures", "retries", "tracking_error_mean",
        "estimation_error_mean", "ratio_to_paper_none"}}}}`` plus ``"settings"``.
    """
    out: dict = {"settings": {"models": list(models), "metrics": list(metrics),
                              "duration_s": duration, "repeats": repeats,
                              "solver": solver, "target": "static", "alpha": 0.5,
                              "seed": 0}}
    for model in models:
        out[model] = {}
        for metric in metrics:
            configs = {f"{f}/{n}": _config(model, metric, f, n, duration, solver)
                       for f, n in FORMS}
            rows = {}
            for key, c in configs.items():  # build (timed apart) and one warm-up run
                t0 = time.perf_counter()
                build(resolve(c))
                build_s = time.perf_counter() - t0
                simulate(c)
                rows[key] = {"build_s": build_s, "times": [], "runs": []}
            for _ in range(repeats):  # the configurations take turns
                for key, c in configs.items():
                    summary, arrays = simulate(c)
                    rows[key]["times"].append(np.asarray(arrays["solve_ms"], float))
                    rows[key]["runs"].append(summary)
            base = None
            for key, row in rows.items():
                runs = row.pop("runs")
                stats = stats_ms(np.concatenate(row.pop("times")))
                s = runs[-1]
                row.update(stats)
                row.update({
                    "mean_iterations": float(np.mean([x["solver"]["mean_iterations"]
                                                      for x in runs])),
                    "failures": int(sum(x["solver"]["failures"] for x in runs)),
                    "retries": int(sum(x["solver"].get("retries", 0) for x in runs)),
                    "tracking_error_mean": float(s["tracking_error"]["mean"]),
                    "estimation_error_mean": float(s["estimation_error"]["mean"]),
                    "scales": s.get("cost", {}).get("scales")})
                base = row["median_ms"] if base is None else base
                row["ratio_to_paper_none"] = ratio(row["median_ms"], base)
                log(f"{model} {metric} {key:22} median {row['median_ms']:8.2f} ms "
                    f"p95 {row['p95_ms']:8.2f} ms  x{row['ratio_to_paper_none']:.2f}  "
                    f"iter {row['mean_iterations']:5.1f}  build {row['build_s']:.2f} s  "
                    f"track {row['tracking_error_mean']:.3f} m  "
                    f"est {row['estimation_error_mean']:.3f} m")
            out[model][metric] = rows
    return out


def main(argv=None) -> dict:
    """Command line: the options of the module docstring; prints one line per row."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(DEFAULT_MODELS))
    ap.add_argument("--metrics", default="O1,O2,O3,O4")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--solver", default="ipopt")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = run(a.models.split(","), a.metrics.split(","), a.duration, a.repeats, a.solver)
    res["command"] = "python -m benchmarks.bench_metric_forms " + " ".join(
        sys.argv[1:] if argv is None else argv)
    res["machine"] = machine()
    res["date"] = date.today().isoformat()
    res["wall_s"] = time.perf_counter() - t0
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1, default=float)
    return res


if __name__ == "__main__":
    main()
