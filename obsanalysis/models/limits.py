"""The run limits (README, "Limits"), one table for the configuration and the model files.

:mod:`obsanalysis.settings` checks a configuration against it and
:mod:`obsanalysis.models.modelfile` the closed-loop keys of a model file (``[noise]``,
``[initial_std]``, ``[initial_state]``, ``[input_limits]``, ``[input_rate_limits]``), so
that a value a file may hold is one a run accepts, and a refusal names the key written.
A leaf: it imports nothing.
"""

# past these a value is refused with exit 2, so that no configuration can make a run
# exhaust memory or time before its first step
LIMITS = {
    "steps": 200_000,          # control steps per run (duration / dt)
    "N": 200,                  # horizon stages
    "plant_substeps": 1000,
    "predict_substeps": 100,
    "max_iter": 10_000,
    "std": 1e3,                # any noise standard deviation (m, rad, ...)
    "length": 1e6,             # m: |x0| entries, initial_range, x0_spread, target_radius;
    #                            the magnitude of input bounds and rate bounds too
    "speed": 1e3,              # m/s: target_speed
    "solver_timeout": 3600.0,  # s
    "seed": 2**32 - 1,
}


def rate_limits_ok(lo: float, hi: float) -> bool:
    """Whether an input's rate limits ``[lo, hi]`` let it stay constant and move: they
    contain 0 and are not ``[0, 0]`` (model files, the fish's options and the run check)."""
    return lo <= 0 <= hi and lo < hi
