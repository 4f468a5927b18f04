"""Shared by the SQP tests: the plans a closed loop's primary solver produced, step by step."""

from __future__ import annotations

from obsanalysis.runtime.closed_loop import build, simulate


def accepted_plans(run, name):
    """Run ``run`` (a resolved run); ``(nmpc, [(args, plan, iterations)])`` of every step
    solved by ``name`` (the built controller's primary solver; steps another attempt
    solved are left out)."""
    nm = build(run).nmpc
    assert nm.solver_name == name
    records, solve = [], nm.solve

    def both(*a, **k):
        res = solve(*a, **k)
        if res.solver == name:
            records.append((dict(nm.last_args), res.plan.ravel().copy(),
                            nm.solver.stats()["iter_count"]))
        return res

    nm.solve = both
    try:
        simulate(run)
    finally:
        del nm.solve
    return nm, records
