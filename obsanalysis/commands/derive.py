"""``obsanalysis derive``: observability matrix, rank, verdicts, identifiability, metrics.

Never imports CasADi (``--emit`` loads the code generator only when asked).
"""

from __future__ import annotations

import argparse
import gc
from pathlib import Path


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
    from ..errors import InputError
    from ..textvalues import parse_number

    try:
        return parse_number(text, "--timeout")
    except InputError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def add_parser(sub) -> None:
    p = sub.add_parser("derive", help="observability matrix, rank, per-variable verdicts, "
                       "identifiability, rank-loss conditions, metrics")
    p.add_argument("model", help="catalogue name (unicycle, relative, fish) or a .toml model file")
    p.add_argument("--order", type=_order, default=None,
                   help="largest Lie derivative order l of eq. (7), or 'auto' (raise it until "
                        "the rank stops growing; the default for a model file without order)")
    p.add_argument("--max-order", type=int, default=None,
                   help="largest order --order auto may reach (default: 12 symbolic, 1000 numeric)")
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
                   help="measure ||tau||^2/2 (paper) or the range itself (catalogue models; a "
                        "model file's range_output: r**2/2 or as written)")
    p.add_argument("--format", choices=["text", "latex", "markdown", "json"], default="text")
    p.add_argument("--out", default=None, help="write to this file instead of stdout")
    p.add_argument("--emit", default=None, metavar="DIR",
                   help="also save the CasADi functions (Function.save) and C source to DIR")
    p.add_argument("--crosscheck", action="store_true",
                   help="also run the peer symident on the same system and print both answers "
                        "side by side; exit code 4 when they disagree (pip install -e "
                        "\".[crosscheck]\")")


DEFAULT_TIMEOUT_S = 600.0   # derive never runs longer than this without being asked
WATCHDOG_GRACE_S = 5.0      # after the budget, a stuck C-level call is cut off this late


def load_cli_model(spec: str, range_output: str | None):
    """The model named on the command line; ``--range-output`` for the catalogue models that
    take that option and for model files (overriding the file's ``range_form``)."""
    from ..api import load_model
    from ..errors import InputError
    from ..models import REGISTRY, option_names

    if range_output is None:
        return load_model(spec)
    takes = [m for m in REGISTRY if "range_output" in option_names(m)]
    if spec not in takes and spec in REGISTRY:
        raise InputError(f"--range-output applies to the catalogue models "
                         f"{' and '.join(takes)} and to model files, not {spec!r}")
    return load_model(spec, range_output=range_output)


def watchdog(budget):
    """A daemon timer that ends the process with exit 3 when a call that cannot check the
    budget (a long SymEngine or SymPy step) overruns it; nothing has been written then,
    because every output is written at the very end, atomically. The command line's alone:
    the library raises :class:`~obsanalysis.errors.BudgetExceeded` and never exits."""
    import os
    import sys
    import threading

    from ..errors import BudgetExceeded
    from .options import flag_message

    def fire():
        error = BudgetExceeded(budget.message(), param="timeout")
        print(f"error: {flag_message(error)}", file=sys.stderr, flush=True)
        os._exit(3)

    t = threading.Timer(budget.seconds + WATCHDOG_GRACE_S, fire)
    t.daemon = True
    t.start()
    return t


def run(args) -> int:
    """Check the outputs, load, derive, render, emit code, then write."""
    from ..api import derive
    from ..errors import InputError
    from ..results import atomic_write_text, check_writable, check_writable_file
    from ..symbolic.derivation import render
    from ..symbolic.identifiability import Budget

    out, emit_dir = args.out, getattr(args, "emit", None)
    if out is not None:
        check_writable_file(out, "--out")
    if emit_dir is not None:
        check_writable(emit_dir, "--emit directory")
    if out is not None and emit_dir is not None:
        o, e = Path(out).resolve(), Path(emit_dir).resolve()
        if o == e or o in e.parents:
            raise InputError(f"--out {out} is the --emit directory or contains it: --out "
                             "names a file, --emit a directory")
    timeout = getattr(args, "timeout", None)
    timeout = DEFAULT_TIMEOUT_S if timeout is None else timeout
    if not (timeout > 0 and timeout < 1e7):
        raise InputError(f"--timeout must be a positive number of seconds, not {timeout:g}")
    budget = Budget(timeout)
    dog = watchdog(budget)
    # the collector need not walk every object of SymPy's and NumPy's imports again at each
    # of the derive's collections; unfrozen after, so nothing is kept from a later one
    freeze = gc.get_freeze_count() == 0
    if freeze:
        gc.freeze()
    try:
        model = load_cli_model(args.model, getattr(args, "range_output", None))
        d = derive(model, order=args.order, at=args.at, when=args.when,
                   input_derivatives=args.input_derivatives,
                   identify=getattr(args, "identify", None),
                   checks=getattr(args, "check", None) or (),
                   method=getattr(args, "method", "auto") or "auto",
                   max_order=getattr(args, "max_order", None), budget=budget)
        text = render(d, args.format)
        budget.check()
        disagree = False
        if getattr(args, "crosscheck", False):
            text, disagree = _crosscheck(d, text, args.format)
        if emit_dir:
            from ..codegen import emit

            emit(model, emit_dir)
    finally:
        dog.cancel()
        if freeze:
            gc.unfreeze()
    if out:  # checked above, before any work
        atomic_write_text(Path(out), text)
    else:
        print(text, end="")
    return 4 if disagree else 0


def _crosscheck(d, text: str, fmt: str):
    """``(text with the peer's answer beside ours, whether they disagree)``."""
    import json

    from ..symbolic import peer

    if not peer.available():
        from ..errors import InputError

        raise InputError(peer.INSTALL_HINT)
    cmp = peer.crosscheck(d)
    if fmt == "json":
        data = json.loads(text)
        data["crosscheck"] = peer.to_dict(cmp)
        text = json.dumps(data, indent=2) + "\n"
    else:
        text = text + "\n" + peer.render(cmp)
    return text, cmp.agree is False
