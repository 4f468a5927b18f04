"""The package's own exceptions; the CLI turns them into one-line messages and exit codes.

A message names the parameters of the library it is about as the library spells them
(``jobs must be at least 1, not 0``) and lists them in ``param``; the command line, and
only it, spells them as its flags (``--jobs must be at least 1, not 0``): the table is
:data:`obsanalysis.commands.options.FLAGS`.
"""


class ObsError(Exception):
    """Base class of every error obsanalysis raises on purpose.

    ``param``: the parameter the message names (``"jobs"``), or a tuple of those it names
    in the order it names them (``("jobs", "scheduler")``); None when it names none. A
    parameter given a value in the message is written ``name='value'`` (``method='numeric'``).
    """

    def __init__(self, *args, param: str | tuple[str, ...] | None = None):
        super().__init__(*args)
        self.param = param

    @property
    def params(self) -> tuple[str, ...]:
        """:attr:`param` as a tuple (empty when the message names no parameter)."""
        if self.param is None:
            return ()
        return (self.param,) if isinstance(self.param, str) else tuple(self.param)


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


class RunsFailed(ObsError, RuntimeError):
    """Every run of a study or sweep failed (exit code 1). Its results file is written all
    the same (``path``), with each run's error under ``failed``: which runs and why."""

    def __init__(self, *args, path=None, failed=(), param=None):
        super().__init__(*args, param=param)
        self.path = path
        self.failed = list(failed)
