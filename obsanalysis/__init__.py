"""obsanalysis: observability-aware control of range-only tracking robots.

Stages (one module each): model -> lie -> observability -> metrics -> codegen ->
dynamics/ekf/nmpc -> closed_loop -> results -> study -> report.
"""

__version__ = "0.3.0"
SCHEMA_VERSION = 1
