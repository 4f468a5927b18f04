"""The report's sections: each a builder (study in, template data out) and a partial template.

One module per group of sections, beside their partials in ``templates/partials/``:

=================  ============================================  ===========================
module             sections (ids, in document order)             builds from
=================  ============================================  ===========================
``summary``        ``summary``, ``notes``                        the study's claims and runs
``models``         ``models``, ``derivations``                   model facts, derivations
``tables``         ``tables``, ``ensembles``, ``tradeoff``       the paper tables' runs
``sweeps``         ``fronts``, ``divergence``                    ``sweep.json`` files
``trajectories``   ``trajectories``                              the runs' trajectory.npz
``estimators``     ``estimators``                                ``estimators.json``
``discussion``     ``discussion``                                claims and table runs
``solver``         ``solver``                                    the runs' solver statistics
``configuration``  ``configuration``                             configuration and notes
=================  ============================================  ===========================

What several sections share (the :class:`~obsanalysis.report.context.Context`, figure
numbering, metric words, claim verdicts) is :mod:`obsanalysis.report.context`; how numbers
are read and printed is :mod:`obsanalysis.report.format`.

To add a section write a builder ``def build(ctx: Context) -> dict | None`` and a partial
``templates/partials/<id>.html.j2``, and append a :class:`Section` to :data:`SECTIONS` (or
pass your own list to :func:`obsanalysis.report.render.render_report`). A builder
returning None leaves its section out (e.g. no derivations given, a single-seed study, no
sweeps), so the default report only grows when asked to. Builders run in document
order, so figure numbers follow the page; they never see SymPy or CasADi, only files and
dicts. Figures are requested by name (:meth:`Context.figure`) and drawn afterwards, from
the cache or in worker processes.

Beyond the paper: :func:`build_ensembles` (mean and 95 % CI per cell over the
seeds, EKF divergence, the paper's number inside or outside, claim robustness),
:func:`build_fronts` (trade-off fronts of every metric per scenario and a recommendation
generated from the numbers, :func:`recommend`) and :func:`build_divergence` (heat maps of
EKF divergence over alpha x initial range per noise level, :func:`alive_sentence`).
"""

from __future__ import annotations

from ..context import Context, Section, claim_view, model_facts, scenario, verdict
from .configuration import build_configuration, config_rows, parameter_tables
from .discussion import build_discussion
from .estimators import build_estimators
from .models import build_derivations, build_models, rank_method_words
from .solver import build_solver
from .summary import build_notes, build_summary
from .sweeps import alive_sentence, build_divergence, build_fronts, objective, recommend
from .tables import build_ensembles, build_tables, build_tradeoff, ours_rows
from .trajectories import build_trajectories

SECTIONS = [
    Section("summary", "Summary", "partials/summary.html.j2", build_summary),
    Section("models", "The models", "partials/models.html.j2", build_models),
    Section("derivations", "Observability analysis", "partials/derivations.html.j2",
            build_derivations),
    Section("tables", "The paper's tables, reproduced", "partials/tables.html.j2", build_tables),
    Section("ensembles", "Robustness over noise realisations", "partials/ensembles.html.j2",
            build_ensembles),
    Section("tradeoff", "Trade-off between tracking and estimation", "partials/tradeoff.html.j2",
            build_tradeoff),
    Section("fronts", "Dense α sweeps: trade-off fronts and recommendations",
            "partials/fronts.html.j2", build_fronts),
    Section("divergence", "Where estimation breaks down", "partials/divergence.html.j2",
            build_divergence),
    Section("trajectories", "Paths and estimates", "partials/trajectories.html.j2",
            build_trajectories),
    Section("estimators", "Is the divergence the filter's fault? EKF, UKF and MHE",
            "partials/estimators.html.j2", build_estimators),
    Section("discussion", "Discussion", "partials/discussion.html.j2", build_discussion),
    Section("solver", "Solver statistics", "partials/solver.html.j2", build_solver),
    Section("configuration", "Configuration and assumptions", "partials/configuration.html.j2",
            build_configuration),
    Section("notes", "Notes on this report", "partials/notes.html.j2", build_notes),
]
"""The default report's sections, in document order."""

__all__ = ["SECTIONS", "Context", "Section", "alive_sentence", "build_configuration",
           "build_derivations", "build_discussion", "build_divergence", "build_ensembles",
           "build_estimators",
           "build_fronts", "build_models", "build_notes", "build_solver", "build_summary",
           "build_tables", "build_tradeoff", "build_trajectories", "claim_view", "config_rows",
           "model_facts", "objective", "ours_rows", "parameter_tables", "rank_method_words",
           "recommend", "scenario", "verdict"]
