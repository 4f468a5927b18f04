"""Command line: argument parsing and the mapping of errors to messages and exit codes only.

Exit codes: 0 success, 1 a run failed (solver/internal), 2 bad input, 3 a time budget
(``derive --timeout``) spent, 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys

from .errors import BudgetExceeded, InputError, ObsError


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message (no usage dump) and exit code 2."""

    def error(self, message):
        raise InputError(f"{self.prog}: {message}")


def _order(text: str):
    """``--order``: an integer or ``auto``."""
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid order {text!r}: an integer or 'auto'") \
            from None


def _seconds(text: str) -> float:
    from .textvalues import parse_number

    try:
        return parse_number(text, "--timeout")
    except InputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _add_derive(sub):
    p = sub.add_parser("derive", help="observability matrix, rank, per-variable verdicts, "
                       "identifiability, rank-loss conditions, metrics")
    p.add_argument("model", help="catalogue name (unicycle, relative, fish) or a .toml model file")
    p.add_argument("--order", type=_order, default=None,
                   help="largest Lie derivative order l of eq. (7), or 'auto' (raise it until "
                        "the rank stops growing; the default for a model file without order)")
    p.add_argument("--max-order", type=int, default=None,
                   help="largest order --order auto may reach (default: 12 symbolic, 50 numeric)")
    p.add_argument("--method", choices=["auto", "symbolic", "numeric"], default="auto",
                   help="symbolic Lie derivatives, or numeric Taylor series without expansion; "
                        "auto: symbolic unless the expansion grows too large")
    p.add_argument("--identify", default=None, metavar="all|p1,p2",
                   help="treat these parameters as constant unknowns (identifiability)")
    p.add_argument("--check", action="append", default=None, metavar="EXPR",
                   help="is this function of states/parameters observable? (repeatable)")
    p.add_argument("--timeout", type=_seconds, default=None, metavar="S",
                   help="give up after S seconds with exit code 3 (default 600)")
    p.add_argument("--at", default=None, help="point for rank and singular values, "
                   "e.g. x_r=1,y_r=0,psi=0,u1=0.2,u2=0")
    p.add_argument("--when", default=None, help="restriction, e.g. u2=0 (comma-separated)")
    p.add_argument("--input-derivatives", action="store_true",
                   help="treat inputs as time-varying (their derivatives become symbols)")
    p.add_argument("--range-output", choices=["half_squared", "range"], default=None,
                   help="catalogue models: measure ||tau||^2/2 (paper) or the range itself")
    p.add_argument("--format", choices=["text", "latex", "markdown", "json"], default="text")
    p.add_argument("--out", default=None, help="write to this file instead of stdout")
    p.add_argument("--emit", default=None, metavar="DIR",
                   help="also save the CasADi functions (Function.save) and C source to DIR")


def _add_run_options(p, *, single: bool):
    if single:
        p.add_argument("--model", required=True, help="unicycle or fish")
        p.add_argument("--target", required=True, help="static or moving")
        p.add_argument("--metric", required=True, help="O1, O2, O3 or O4")
        p.add_argument("--alpha", required=True, type=float, help="tracking weight in [0, 1]")
        p.add_argument("--seed", type=int, default=None, help="noise seed (default from config)")
        p.add_argument("--duration", type=float, default=None, help="simulated seconds")
    p.add_argument("--config", default=None, help="TOML file overriding the default settings")


def _add_study_options(p):
    if p.prog.split()[-1] != "sweep":
        p.add_argument("--tables", default="all",
                       help="all, a range such as I-VI, or a list I,III")
    p.add_argument("--quick", action="store_true", help="short runs, for a fast look and tests")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: cores)")
    p.add_argument("--scheduler", default=None, help="Dask distributed scheduler address")
    sweep = p.prog.split()[-1] == "sweep"
    p.add_argument("--seeds", type=int, default=1 if sweep else None,
                   help="noise realisations per table cell (paired: the same seeds for "
                        "every alpha; default " + ("1)" if sweep else "8, on which the "
                                                   "claims are judged)"))
    p.add_argument("--cache", default=None,
                   help="run cache directory (default: runs/ inside the output directory)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="obsanalysis", description="Observability-aware NMPC and EKF for "
                     "range-only target tracking: derive, simulate, study, sweep, report.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"obsanalysis {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_derive(sub)

    p = sub.add_parser("simulate", help="one closed-loop NMPC + EKF run")
    _add_run_options(p, single=True)
    p.add_argument("--out", required=True, help="output directory (summary.json, trajectory.npz)")

    p = sub.add_parser("study", help="the paper's tables as runs, compared with the paper")
    _add_study_options(p)
    _add_run_options(p, single=False)
    p.add_argument("--out", required=True, help="output directory")

    p = sub.add_parser("sweep", help="dense alpha sweep: trade-off front, divergence map")
    p.add_argument("--model", required=True, help="unicycle or fish")
    p.add_argument("--target", required=True, help="static or moving")
    p.add_argument("--metric", required=True, help="O1, O2, O3 or O4")
    p.add_argument("--alphas", default="0:1:21", help="start:stop:count or a list (0:1:21)")
    p.add_argument("--ranges", default=None, help="initial ranges in m, e.g. 3,7,12")
    p.add_argument("--noise", default=None, help="range-noise std levels in m, e.g. 0.05,0.1")
    p.add_argument("--weights", default=None,
                   help="minimise tracking=W1,estimation=W2 (weighted mean errors)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per run")
    _add_study_options(p)
    _add_run_options(p, single=False)
    p.add_argument("--out", required=True, help="output directory")

    p = sub.add_parser("report", help="run the study and render it as HTML and PDF")
    _add_study_options(p)
    _add_run_options(p, single=False)
    p.add_argument("--out", default="reports", help="output directory (default: reports/)")
    p.add_argument("--format", default="html,pdf", help="html, pdf or html,pdf")
    p.add_argument("--fronts", action="store_true",
                   help="add dense alpha sweeps (trade-off fronts, recommendations) and "
                        "divergence maps for every metric and scenario")
    p.add_argument("--alphas", default=None, help="alpha grid of the fronts (start:stop:count)")
    p.add_argument("--ranges", default=None, help="initial ranges of the divergence map, m")
    p.add_argument("--noise", default=None, help="range-noise levels of the divergence map, m")
    p.add_argument("--weights", default=None,
                   help="recommendation minimises tracking=W1,estimation=W2")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit code (never raises for expected errors)."""
    try:
        args = build_parser().parse_args(argv)
        if args.command == "derive":
            from .derivation import run_cli
        elif args.command == "simulate":
            from .closed_loop import run_cli
        elif args.command == "study":
            from .study import run_cli
        elif args.command == "sweep":
            from .sweep import run_cli
        else:
            from .report.render import run_cli
        return int(run_cli(args) or 0)
    except SystemExit as e:  # --help and --version
        return int(e.code or 0)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except BudgetExceeded as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except ObsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the CLI must never show a traceback by default
        if os.environ.get("OBSANALYSIS_DEBUG"):
            raise
        print(f"internal error: {type(e).__name__}: {e} (set OBSANALYSIS_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return 1


def entry() -> None:
    """Console-script entry point."""
    sys.exit(main())
