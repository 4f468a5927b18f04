"""Command line: the parser's assembly and the mapping of errors to messages and exit codes
only; each verb is a module of :mod:`obsanalysis.commands` (``add_parser``, ``run``). A
library error names parameters (``jobs``); its message is shown with the flags that set
them (``--jobs``, :data:`obsanalysis.commands.options.FLAGS`).

Exit codes: 0 success, 1 a run failed (solver/internal), 2 bad input, 3 a time budget
(``derive --timeout``) spent, 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

from .errors import BudgetExceeded, InputError, ObsError


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message (no usage dump) and exit code 2."""

    def error(self, message):
        raise InputError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    """The ``obsanalysis`` parser: one sub-command per module of :mod:`obsanalysis.commands`."""
    from ._version import __version__
    from .commands import COMMANDS

    parser = _Parser(prog="obsanalysis", description="Observability-aware NMPC and EKF for "
                     "range-only target tracking: derive, simulate, study, sweep, report.")
    parser.add_argument("--version", action="version", version=f"obsanalysis {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for module in COMMANDS.values():
        module.add_parser(sub)
    return parser


class _OneVerb:
    """Stands in for the sub-parsers action when ``argv`` starts with a verb: that verb's
    parser is built alone, with the prog and messages it has as a sub-command (argparse
    looks up its translations on every parser it builds, so a second parser is not free)."""

    def add_parser(self, name, **kwargs):
        kwargs.pop("help", None)
        self.parser = _Parser(prog=f"obsanalysis {name}", **kwargs)
        return self.parser


def _parse(argv: list[str]) -> argparse.Namespace:
    """``argv`` parsed: by the verb's parser alone when it comes first, else by the whole
    parser (``--help``, ``--version``, options before the verb, an unknown verb)."""
    from .commands import COMMANDS

    if argv and argv[0] in COMMANDS:
        one = _OneVerb()
        COMMANDS[argv[0]].add_parser(one)
        args = one.parser.parse_args(argv[1:])
        args.command = argv[0]
        return args
    return build_parser().parse_args(argv)


def _line(text) -> str:
    """``text`` on one line, with any echoed run of more than 120 non-blank characters (a
    10 kB option value, say) cut to its ends."""
    import re

    text = " ".join(str(text).splitlines())
    return re.sub(r"\S{121,}", lambda m: f"{m[0][:96]}...{m[0][-16:]}", text)


def _message(error: ObsError) -> str:
    """The one line for ``error``: the library's parameter names spelled as flags."""
    from .commands.options import flag_message

    return _line(flag_message(error))


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit code (never raises for expected errors)."""
    try:
        from .commands import COMMANDS

        argv = sys.argv[1:] if argv is None else list(argv)
        args = _parse(argv)
        with warnings.catch_warnings():
            # numpy's overflow/invalid-value warnings of a run that leaves the finite
            # numbers: its result (or its one error line) says what happened
            warnings.filterwarnings("ignore", r".* encountered in ", RuntimeWarning)
            return int(COMMANDS[args.command].run(args) or 0)
    except SystemExit as e:  # --help and --version
        return int(e.code or 0)
    except InputError as e:
        print(f"error: {_message(e)}", file=sys.stderr)
        return 2
    except BudgetExceeded as e:
        print(f"error: {_message(e)}", file=sys.stderr)
        return 3
    except ObsError as e:
        print(f"error: {_message(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the CLI must never show a traceback by default
        if os.environ.get("OBSANALYSIS_DEBUG"):
            raise
        print(f"internal error: {type(e).__name__}: {_line(e)} (set OBSANALYSIS_DEBUG=1 for "
              "a traceback)", file=sys.stderr)
        return 1


def entry() -> None:
    """Console-script entry point."""
    code = main()
    # skip the collector's passes over every SymPy object at exit (a visible part of a derive);
    # not in main(), which the tests call in-process
    import gc

    gc.freeze()
    sys.exit(code)
