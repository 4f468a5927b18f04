"""NLP solvers of problem (4), one module each.

Every solver is called like CasADi's single-shooting ``nlpsol`` solver of
:func:`~obsanalysis.nmpc.transcriptions.single_shooting`: keywords ``x0`` (the input
plan), ``p`` (the :class:`~obsanalysis.nmpc.problem.Layout` vector), ``lbx``, ``ubx``,
``lbg``, ``ubg`` and optionally ``lam_x0``, ``lam_g0``; it returns at least ``x``,
``lam_x`` and ``lam_g`` of that NLP, and ``stats()`` gives ``success``,
``return_status`` and ``iter_count``. It may raise ``RuntimeError`` (a failed attempt).
A solver that keeps its own warm start (another transcription) has ``forget()`` (drop
it) and ``renew()`` (a new run). The controller (:mod:`obsanalysis.nmpc.controller`)
tries its solvers in order.

To add a solver: write a module here with ``primary(name, build) -> (solver, compiled)``
(``build`` a :class:`Build`; raise :class:`~obsanalysis.errors.ConfigError` when it cannot
be built on this machine), list its names in :data:`PRIMARY`, and add them to
``obsanalysis.settings.SOLVERS`` (the names a configuration may give) and, if ``"auto"``
should pick it, to :mod:`obsanalysis.nmpc.presets`.
"""

from __future__ import annotations

from dataclasses import dataclass

from . import fatrop, ipopt, sqp

PRIMARY = {"sqp": sqp, "sqp-stages": sqp, "rti": sqp, "fatrop": fatrop,
           "fatrop-stages": fatrop, "ipopt-stages": ipopt}
"""Primary solver name -> the module of this package that builds it (``"ipopt"``, the
robust reference, the controller builds itself)."""


@dataclass(frozen=True)
class Build:
    """What a primary solver is built from (:func:`primary`)."""

    problem: object  # obsanalysis.nmpc.problem.Problem
    nlp: dict  # its single-shooting NLP (transcriptions.single_shooting)
    max_iter: int  # IPOPT's and FATROP's iteration limit
    tol: float  # ... and tolerance
    ipopt_options: dict  # the robust IPOPT's nlpsol options (ipopt.options)
    fixed_p: object = None  # parameters constant over the run (NaN: set per stage)
    timeout: float | None = None  # each solve in a child process killed past it
    auto: bool = False  # picked by "auto" (compile what can be compiled)


def primary(name: str, build: Build):
    """``(solver, compiled)``: the primary solver ``name`` (a key of :data:`PRIMARY`)."""
    return PRIMARY[name].primary(name, build)
