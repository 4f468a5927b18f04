"""The build phase of a study, sweep or report: each distinct solver build once, before
the runs, costliest first, on every local worker.

The runs of one study share a few builds (a model, metric, step and horizon each: six in
the default report, eight compiled libraries). Left to the runs, the first run of each
build compiles its libraries in whichever order the runs come, so the fish's stage
Hessians, the longest compiles, may start last with one core idle. Here one
representative run of each build that is not yet in the compile cache
(:func:`obsanalysis.runtime.closed_loop.build_ready`) is built, without running, by the
executor's workers (:func:`obsanalysis.runtime.closed_loop.prebuild`): the costliest
first (the plant spec's ``slow_build``, then the number of states), the builds that share
a library (the O1 and the O2 build of one model and step share the stage Hessian)
spread apart so that two workers do not wait on one library's lock
(:mod:`obsanalysis.nmpc.cache`). The runs then load what was built. Nothing is built for
a Dask cluster (its workers have caches of their own).
"""

from __future__ import annotations

import json
import sys

from ..models.plants import plant
from ..settings import Settings


def _dynamics(c: Settings) -> str:
    """What the libraries a build shares with others depend on (the stage Hessian of
    the prediction step): the model, its options and the step."""
    s = c.scenario
    return json.dumps([s.model, s.model_options, c.simulation.dt, c.ekf.predict_substeps],
                      sort_keys=True, default=str)


def _cost(c: Settings) -> tuple:
    """A sort key, costliest build first: slow plants, then longer horizons."""
    return (not plant(c.scenario.model).slow_build, -c.N)


def build_plan(configs) -> list[Settings]:
    """One representative configuration per distinct build of ``configs`` that the
    compile cache lacks, in build order: costliest first, consecutive builds of
    different dynamics where possible (round robin over the dynamics groups)."""
    from ..runtime.closed_loop import _build_key, build_ready

    reps: dict[str, Settings] = {}
    for c in configs:
        reps.setdefault(_build_key(c), c)
    todo = [c for c in reps.values() if not build_ready(c)]
    groups: dict[str, list[Settings]] = {}
    for c in sorted(todo, key=_cost):
        groups.setdefault(_dynamics(c), []).append(c)
    order = sorted(groups.values(), key=lambda g: _cost(g[0]))
    out = []
    while any(order):
        for g in order:
            if g:
                out.append(g.pop(0))
    return out


def run_builds(configs, *, jobs=None, client=None, bar=None) -> list[dict]:
    """Build what :func:`build_plan` lists on the local executor (``jobs`` processes,
    one build each at a time; in this process with ``jobs = 1``), announcing it on
    stderr and stepping ``bar`` (a :class:`~obsanalysis.study.pipeline.Progress`) once
    per build. Returns one record per build (``label``, ``solver``, ``compiled``,
    ``seconds`` or ``error``). A build that fails is left to its runs, which report it."""
    if client is not None:
        return []
    plan = build_plan(configs)
    if not plan:
        return []
    from ..runtime.closed_loop import prebuild  # the worker, shipped by reference
    from .executor import default_jobs, execute

    jobs = default_jobs() if jobs is None else jobs
    if bar is not None:
        bar.add(len(plan))
    if bar is None or bar.enabled:
        slow = sorted({c.scenario.model for c in plan if plant(c.scenario.model).slow_build})
        more = f" (the {', '.join(slow)} builds first, the longest)" if slow else ""
        print(f"building the NMPC solvers of {len(plan)} distinct setups once before the "
              f"runs, {min(jobs, len(plan))} at a time{more}", file=sys.stderr, flush=True)
    out = []
    for i, result, err in execute(plan, worker=prebuild, jobs=jobs):
        c = plan[i]
        label = f"{c.scenario.model} {c.nmpc.metric} N={c.N} dt={c.simulation.dt:g}"
        if err is not None:
            out.append({"label": label, "error": err})
            text = f"build {label}: FAILED (left to its runs) {err}"
        else:
            out.append({"label": label, **result})
            n = len(result["compiled"])
            text = (f"built {label}: {result['solver']}, {n} librar{'y' if n == 1 else 'ies'}"
                    f" compiled ({result['seconds']:.0f} s)")
        if bar is not None:
            bar.step(text)
    return out
