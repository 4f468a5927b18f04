"""obsanalysis: observability-aware control of range-only tracking robots.

Stages (one module each): model -> lie -> observability -> metrics -> codegen ->
dynamics/ekf/nmpc -> closed_loop -> results -> study -> report.
"""

__version__ = "0.6.0"
SCHEMA_VERSION = 1

from .api import (  # noqa: E402 - the public API (light: heavy modules load on call)
    ReportResult,
    SimulationResult,
    StudyResult,
    SweepResult,
    derive,
    load_model,
    render_report,
    run_study,
    run_sweep,
    simulate,
)

__all__ = ["ReportResult", "SimulationResult", "StudyResult", "SweepResult", "derive",
           "load_model", "render_report", "run_study", "run_sweep", "simulate", "__version__",
           "SCHEMA_VERSION"]
