"""The build phase of a study, sweep or report: each distinct solver build once, before
the runs, costliest first, on every local worker.

The runs of one study share a few builds (a model, metric, step and horizon each: six in
the default report, eight compiled libraries). Left to the runs, the first run of each
build compiles its libraries in whichever order the runs come, so the fish's stage
Hessians, the longest compiles, may start last with one core idle. Here one
representative run of each build that is not yet in the compile cache
(:func:`obsanalysis.runtime.closed_loop.build_ready`) is built, without running, as the
first tasks of the executor's workers (:func:`obsanalysis.runtime.closed_loop.run_task`,
:func:`~obsanalysis.runtime.closed_loop.prebuild`), the runs queued behind them: the
costliest
first (the plant spec's ``slow_build``, then the number of states), the builds that share
a library (the builds of one model share the stage Hessian, whatever their step)
spread apart so that two workers do not wait on one library's lock
(:mod:`obsanalysis.nmpc.cache`). A worker done with the builds goes on with runs (the
runs of cheap builds come first in a study) while the other finishes the long ones; a run
whose build is still going waits on its library's lock. Nothing is built for a Dask
cluster (its workers have caches of their own).
"""

from __future__ import annotations

import json
import sys

from ..models.plants import plant
from ..settings import Settings


def _dynamics(c: Settings) -> str:
    """What the libraries a build shares with others depend on (the stage Hessian of
    the prediction step, generated for every step length): the model, its options and
    the prediction's sub-steps."""
    s = c.scenario
    return json.dumps([s.model, s.model_options, c.ekf.predict_substeps], sort_keys=True,
                      default=str)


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


def schedule(plan: list[Settings], runs: list[list[Settings]]) -> list[tuple[str, int]]:
    """The order of a study's tasks: ``("build", i)`` for ``plan[i]`` and ``("runs", j)``
    for the task of runs ``runs[j]`` (a batch, or one run).

    First the first build of every dynamics group (:func:`_dynamics`; costliest group
    first), so that each library shared within a group starts compiling at once; then,
    group by group from the cheapest, the group's other builds and its runs. A worker
    done with the cheap groups' builds runs their runs while the costly group's shared
    library compiles, instead of waiting on its lock with a build of the same group;
    runs of a group not in the plan (built already) come first.
    """
    key = {}
    for i, c in enumerate(plan):
        key.setdefault(_dynamics(c), []).append(i)
    groups = sorted(key.values(), key=lambda g: _cost(plan[g[0]]))  # costliest first
    out = [("build", g[0]) for g in groups]
    by_group: dict = {}
    for j, r in enumerate(runs):
        by_group.setdefault(_dynamics(r[0]), []).append(j)
    done = set(key)
    out += [("runs", j) for k, js in by_group.items() if k not in done for j in js]
    for g in reversed(groups):  # the cheapest group first
        k = _dynamics(plan[g[0]])
        out += [("build", i) for i in g[1:]] + [("runs", j) for j in by_group.get(k, [])]
    return out


def announce(plan, jobs: int, bar=None) -> None:
    """Say on stderr what the build phase of ``plan`` (:func:`build_plan`) does, and add
    one step per build to ``bar`` (a :class:`~obsanalysis.study.pipeline.Progress`)."""
    if bar is not None:
        bar.add(len(plan))
    if bar is None or bar.enabled:
        slow = sorted({c.scenario.model for c in plan if plant(c.scenario.model).slow_build})
        more = f" (the {', '.join(slow)} first, the longest)" if slow else ""
        print(f"building the NMPC solvers of {len(plan)} distinct setups once, before "
              f"their runs, {min(jobs, len(plan))} at a time{more}", file=sys.stderr,
              flush=True)


def record(c: Settings, result, err, bar=None) -> dict:
    """The record of one finished build (``label``, ``solver``, ``compiled``,
    ``seconds``, or ``error``: a build that fails is left to its runs, which report it),
    stepped on ``bar``."""
    label = f"{c.scenario.model} {c.nmpc.metric} N={c.N} dt={c.simulation.dt:g}"
    if err is not None:
        rec = {"label": label, "error": err}
        text = f"build {label}: FAILED (left to its runs) {err}"
    else:
        rec = {"label": label, **result}
        n = len(result["compiled"])
        text = (f"built {label}: {result['solver']}, {n} librar{'y' if n == 1 else 'ies'} "
                f"compiled ({result['seconds']:.0f} s)")
    if bar is not None:
        bar.step(text)
    return rec
