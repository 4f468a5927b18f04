"""The ``solver = "..."`` names of a configuration, mapped to the controller's primary solver.

Each name resolves to one primary solver (a module of :mod:`obsanalysis.nmpc.solvers`);
the controller tries it, then the robust IPOPT, then the shifted plan. ``"auto"`` picks by
model size and metric; names of dropped options stay accepted and map to what replaced
them.

``"auto"`` is also judged on the run: after the first :data:`AUTO_WINDOW` solves, a primary
solver that handed more than :data:`AUTO_SWITCH_SHARE` of them to the next attempt (IPOPT)
is dropped for the rest of the run, which IPOPT solves alone (:func:`auto_rule`; the
decision and its reason are in the run summary's ``solver.auto_decision``). An explicit
name is never switched.

=================  ===================================================================
name               primary solver
=================  ===================================================================
``auto``           ``sqp`` for models of at most :data:`AUTO_MAX_NX` states and the
                   metrics O1, O2, O3 (``fatrop`` without a C compiler or DAQP;
                   ``fatrop-stages`` with ``solver_timeout``);
                   larger models (the fish): ``sqp-stages`` for O1 and O2
                   (``fatrop-stages`` with ``solver_timeout``, ``ipopt-stages``
                   without a C compiler), ``ipopt`` for O3; O4: ``ipopt``; kept only
                   while it solves its steps (:func:`auto_rule`)
``sqp``            the compiled SQP (:mod:`.solvers.sqp`), CasADi's Hessian of the whole
                   rollout; needs a C compiler and DAQP
``sqp-stages``     the compiled SQP with the stage-assembled exact Hessian (first step,
                   kept across control steps) and chord steps
                   (:func:`.solvers.sqp.make_stages`; O1, O2): the fish's default
                   (:data:`AUTO_STAGES`)
``rti``            the real-time iteration: one step of the compiled SQP per control step
                   from the shifted plan, no acceptance test (:mod:`.solvers.sqp`). Not
                   ``auto``'s pick: as fast as ``sqp`` at the median on the unicycle
                   and its 8-seed check passes on O1, but it fails on O2 and O3
                   (benchmarks/results_sqp_2cores_loaded.json), where ``sqp``, iterated
                   to convergence, passes
``fatrop``         FATROP on the stage-ordered NLP, CasADi's derivatives (interpreted)
``fatrop-stages``  FATROP with the stage-assembled derivatives, compiled
``ipopt``          IPOPT, single shooting, exact Hessian (the robust reference)
``ipopt-stages``   IPOPT with the stage-assembled exact Hessian (O1, O2)
``ipopt-gn``       accepted, runs ``ipopt-stages`` (:data:`ALIASES`): a Gauss-Newton
                   Hessian leaves out the dynamics' curvature, which dominates on the
                   fish (many more IPOPT iterations, a failed quality check)
=================  ===================================================================

Long horizons: the compiled SQP (``sqp``, ``sqp-stages``, ``rti``) works on the dense
single-shooting Hessian, whose code grows faster than the square of the number of
decision variables ``N nu`` (the whole-rollout Hessian, the ``n^3 / 6`` factorisation),
and so does the build of single-shooting IPOPT's exact Hessian. Past
:data:`AUTO_DENSE_MAX_VARS` decision variables ``"auto"`` therefore picks FATROP on the
stage-ordered NLP, whose build is linear in the stages (:func:`past_budget`, the
summary's ``solver.note`` and one stderr line say so): ``fatrop`` interpreted (no
compile at all) on small models, ``fatrop-stages`` (its stage functions compiled once,
whatever ``N``) on large ones; and every solver's IPOPT retry is IPOPT on the same
stage-ordered NLP (sparse exact Hessian). A compiled SQP asked for by name past
:data:`DENSE_MAX_VARS` is refused. Build times: ``benchmarks/bench_build.py``.
"""

from __future__ import annotations

from ..errors import ConfigError
from ..settings import SOLVERS
from .problem import STAGE_METRICS

AUTO_MAX_NX = 8
"""``"auto"`` uses the compiled SQP on CasADi's own derivatives up to this many states.
Above, CasADi's whole-rollout Hessian of the 18-state fish cannot be compiled, so its NLPs
take their derivatives from per-stage pieces (:data:`AUTO_STAGES`)."""

AUTO_STAGES = ("sqp-stages", "fatrop-stages", "ipopt-stages", "ipopt")
"""``"auto"`` on models above :data:`AUTO_MAX_NX` states, O1 and O2, best first. On the
fish (300 s runs, 8 seeds, ``benchmarks/results_fish_sqp.json``) ``sqp-stages`` is the
fastest by an order of magnitude, its paired 8-seed check passes against IPOPT at 1e-6 and
at 1e-9 and on held-out seeds, and per step it is as good as IPOPT at 1e-6 (never worse by
more than 1e-3): that rests on its start at concave bounds, pushed to the centre of the
range (:data:`~obsanalysis.nmpc.solvers.sqp.STAGES_LOOP`). ``fatrop-stages`` is the pick
when a ``solver_timeout`` asks for solves in a child process (:data:`ISOLATED`)."""

ISOLATED = ("fatrop-stages",)
"""Primary solvers that can run each solve in a child process (``solver_timeout``)."""

SOLVER_NAMES = SOLVERS
"""Every accepted name (the settings validate against the same tuple)."""

ALIASES = {"ipopt-gn": "ipopt-stages"}
"""Names of dropped options and what they run now."""

AUTO_SQP_METRICS = ("O1", "O2", "O3")
"""Metrics for which ``"auto"`` picks the SQP on small models. On O3 the SQP's paired
8-seed ensemble check against IPOPT at tol 1e-6 fails on the estimation-error maximum,
but IPOPT at 1e-9 fails it by the same amount, and against IPOPT at 1e-9 as the reference
the SQP passes (``python -m benchmarks.bench_sqp --calibrate``; its plans are never worse
than IPOPT's by 1e-4 per step): the 1e-6 reference is the less accurate one. On O2 every
pair of correct solvers fails the check (IPOPT 1e-9 against 1e-6 included), and the SQP
is judged by its per-step optimality."""


AUTO_DENSE_MAX_VARS = 30
"""``"auto"`` uses the dense, compiled SQP (and single-shooting IPOPT as its retry) up to
this many decision variables ``N nu``: the default unicycle (5 stages x 2 inputs) and
fish (10 x 3) problems. Measured (``python -m benchmarks.bench_build``, unicycle O1, in
one run on a loaded 2-core machine): the SQP builds in about 8 s at 5 stages, 35 s at 10,
and was still compiling after 300 s at 20 stages, while FATROP interpreted on the
stage-ordered NLP builds in under 3 s at 200 stages. Past the budget: :func:`past_budget`."""

DENSE_MAX_VARS = 60
"""A compiled SQP asked for by name (``sqp``, ``sqp-stages``, ``rti``) is refused past
this many decision variables: its build would not finish in any useful time."""

DENSE = ("sqp", "sqp-stages", "rti")
"""The primary solvers built on the dense single-shooting Hessian."""


def past_budget(N: int, nu: int) -> bool:
    """Whether ``N`` stages of ``nu`` inputs are past :data:`AUTO_DENSE_MAX_VARS`."""
    return N * nu > AUTO_DENSE_MAX_VARS


def budget_note(N: int, nu: int, picked: str) -> str:
    """The sentence the summary (``solver.note``) and stderr carry when ``"auto"`` left the
    dense solvers for a long horizon."""
    return (f"solver 'auto': {N} stages x {nu} inputs = {N * nu} decision variables, past "
            f"the dense solvers' build budget of {AUTO_DENSE_MAX_VARS}: using {picked!r} "
            f"on the stage-ordered NLP (build linear in the stages; IPOPT retries on the "
            f"same NLP)")


def primary(name: str, metric: str, nx: int, isolated: bool = False,
            N: int | None = None, nu: int | None = None) -> list[str]:
    """The primary solvers to try building for ``name``, best first (a later one is used
    when an earlier one cannot be built here, e.g. without a C compiler); ``isolated``
    (a ``solver_timeout``): ``"auto"`` picks only among :data:`ISOLATED`. With the
    horizon ``N`` and the inputs per stage ``nu``: past :data:`AUTO_DENSE_MAX_VARS`,
    ``"auto"`` picks FATROP on the stage-ordered NLP, and a dense solver asked for by
    name past :data:`DENSE_MAX_VARS` is refused."""
    if name not in SOLVER_NAMES:
        raise ConfigError(f"unknown NMPC solver {name!r}: choose {', '.join(SOLVER_NAMES)}")
    asked, name = name, ALIASES.get(name, name)
    long = N is not None and nu is not None and past_budget(N, nu)
    if name in DENSE and N is not None and nu is not None and N * nu > DENSE_MAX_VARS:
        raise ConfigError(f"solver {asked!r} builds a dense Hessian of {N} stages x {nu} "
                          f"inputs = {N * nu} decision variables, more than "
                          f"{DENSE_MAX_VARS} (its build would not finish): use 'auto' or "
                          f"'fatrop'", param="solver")
    if metric == "O4":
        if name not in ("auto", "ipopt"):
            raise ConfigError(f"metric O4 (the Gramian) is solved by 'ipopt' (single "
                              f"shooting), not {name!r}")
        return ["ipopt"]
    if name == "auto" and long and (nx <= AUTO_MAX_NX or metric in STAGE_METRICS):
        if isolated:
            return list(ISOLATED)
        return ["fatrop"] if nx <= AUTO_MAX_NX else ["fatrop-stages", "fatrop"]
    if name in ("ipopt-stages", "sqp-stages") and metric not in STAGE_METRICS:
        raise ConfigError(f"solver {asked!r} supports the metrics "
                          f"{', '.join(STAGE_METRICS)}, not {metric!r}: use 'ipopt'")
    if name != "auto":
        return [name]
    if nx <= AUTO_MAX_NX:
        if isolated:  # solves in a child process (README): only these can
            return list(ISOLATED)
        return ["sqp", "fatrop"] if metric in AUTO_SQP_METRICS else ["fatrop"]
    if metric in STAGE_METRICS:
        return [k for k in AUTO_STAGES if not isolated or k in ISOLATED or k == "ipopt"]
    return ["ipopt"]


AUTO_WINDOW = 50
"""``"auto"`` judges its primary solver on this many solves at the start of every run
(10 s at the default 0.2 s step). Not fewer: a model file's SQP often hands the first
steps of a run to IPOPT and then solves nearly all the others (the 3-D vehicle of
``examples/vehicle_3d_depth.toml`` on O3, static target: 13 of the first 20 steps, 13 of
the first 50, 23 of 300), and there it is ten times faster than IPOPT alone."""

AUTO_SWITCH_SHARE = 0.5
"""... and drops it when more than this share of them went to the next attempt. The rule
counts steps, not milliseconds, so that a run stays a function of its configuration (a
timing rule would decide differently on a loaded machine)."""

FALLBACK = "ipopt"
"""The attempt after the primary solver, and what ``"auto"`` switches to."""


def auto_rule(picked: str, solves: int, retried: int, window: int | None = None,
              share: float | None = None) -> dict | None:
    """The decision on ``"auto"``'s primary ``picked`` after ``solves`` solves of a run,
    ``retried`` of which the primary handed to :data:`FALLBACK`; None until ``window``
    (:data:`AUTO_WINDOW`) solves were made. ``{"picked", "switched" or "kept", "why",
    "at_step", "window", "retried"}``: ``at_step`` is the first step the decision applies
    to. Switches when more than ``share`` (:data:`AUTO_SWITCH_SHARE`) went to IPOPT."""
    window = AUTO_WINDOW if window is None else window
    share = AUTO_SWITCH_SHARE if share is None else share
    if solves < window:
        return None
    switch = retried > share * window
    return {"picked": picked, ("switched" if switch else "kept"):
            FALLBACK if switch else picked,
            "why": f"{retried} of the first {window} steps went to {FALLBACK}"
                   f" ({'more' if switch else 'not more'} than {share:.0%})",
            "at_step": int(solves), "window": int(window), "retried": int(retried)}


def auto_undecided(picked: str, solves: int, retried: int) -> dict:
    """The record of a run that ended before :func:`auto_rule` decided (or whose primary
    is IPOPT itself, with nothing to hand over)."""
    if picked == FALLBACK:
        why = f"auto picked {FALLBACK} (no other attempt to hand steps to)"
    else:
        why = (f"the run's {solves} steps are fewer than the {AUTO_WINDOW} the rule "
               f"measures ({retried} went to {FALLBACK})")
    return {"picked": picked, "kept": picked, "why": why, "at_step": None,
            "window": int(AUTO_WINDOW), "retried": int(retried)}
