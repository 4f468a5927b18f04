"""Runs in lockstep: the runs of a study or sweep grouped into batches, a batch a task.

The runs of one study share a handful of builds (a model, metric, step and horizon each)
and differ in seed, alpha, target, range and noise. A batch is runs of one build with the
same number of steps: its worker advances all of them together, one call of the compiled
step for the whole batch per control step, each run's solve its own
(:func:`obsanalysis.runtime.closed_loop.simulate_batch`), and returns each run's result
exactly as a run alone would give it. A batch saves, per run, the task's round trip to
the worker, the settings' resolution and the per-step calls of the loop; the executors
(the local pool, a Dask cluster) schedule batches as they scheduled runs.

Runs that the compiled step does not take (another estimator than the EKF, a plant with
a hook or a supervisor: the fish) stay tasks of their own, so that the two workers share
them run by run.
"""

from __future__ import annotations

import math

from ..settings import Settings

BATCH_MAX = 64
"""At most this many runs in one batch (a batch's arrays: about 0.1 MB a run)."""

TASKS_PER_WORKER = 4
"""Batches are cut so that each worker gets at least this many tasks where there are runs
enough (the last tasks of the two workers then end close together)."""


def batchable(c: Settings) -> bool:
    """Whether ``c``'s run can go in a batch (the compiled step is likely to take it:
    the EKF, no plant hook or supervisor, a solver it drives; a run it then does not take
    after all still runs correctly, alone, inside its batch)."""
    from ..models.plants import plant

    spec = plant(c.scenario.model)
    return (c.estimator.kind == "ekf" and spec.post_step is None and spec.supervisor is None
            and c.nmpc.solver in ("auto", "sqp", "rti", "ipopt")
            and c.nmpc.solver_timeout is None)


def batches(configs: list[Settings], jobs: int) -> list[list[int]]:
    """Indices of ``configs`` grouped into tasks: runs of one build and the same steps
    together (:data:`BATCH_MAX` at most; with several workers, ``jobs``, cut into even
    parts so that each gets :data:`TASKS_PER_WORKER` tasks where possible), every other
    run alone; in the order of the first run of each task."""
    from ..runtime.closed_loop import _build_key

    size = BATCH_MAX if jobs <= 1 else max(1, min(BATCH_MAX, math.ceil(
        len(configs) / (TASKS_PER_WORKER * jobs))))
    groups: dict = {}
    order: list = []
    for i, c in enumerate(configs):
        if size > 1 and batchable(c):
            key = (_build_key(c), c.steps)
            if key not in groups:
                groups[key] = []
                order.append(groups[key])
            groups[key].append(i)
        else:
            order.append([i])
    out = []
    for g in order:  # even cuts: 25 runs in 7 tasks are 4 x 4 and 3 x 3
        n = math.ceil(len(g) / size)
        q, extra = divmod(len(g), n)
        start = 0
        for j in range(n):
            stop = start + q + (j < extra)
            out.append(g[start:stop])
            start = stop
    return sorted(out, key=lambda t: t[0])
