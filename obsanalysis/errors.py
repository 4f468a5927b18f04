"""The package's own exceptions; the CLI turns them into one-line messages and exit codes."""


class ObsError(Exception):
    """Base class of every error obsanalysis raises on purpose."""


class InputError(ObsError, ValueError):
    """Bad user input: a model, a file, an option or a configuration value (exit code 2)."""


class ModelError(InputError):
    """A model that is not well formed (dimensions, undeclared symbols, unsafe expressions)."""


class ConfigError(InputError):
    """A simulation or study configuration value that is out of range or malformed."""


class UnsupportedExpression(ObsError, TypeError):
    """An expression node the SymPy-to-CasADi translation table does not cover."""


class SolverError(ObsError, RuntimeError):
    """A numerical solver failed in a way the caller asked to be told about."""


class BudgetExceeded(ObsError, TimeoutError):
    """A time budget (``derive --timeout``) was spent before the answer (exit code 3)."""
