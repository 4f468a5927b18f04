"""Options several commands share (a run's scenario, the executor, the run cache), and the
one table from the library's parameter names to the command line's flags (:data:`FLAGS`,
applied by :func:`flag_message` where :mod:`obsanalysis.cli` reports an error)."""

from __future__ import annotations

import re

FLAGS = {
    # executor, study, sweep and report (obsanalysis.api / obsanalysis.study.pipeline)
    "tables": "--tables", "quick": "--quick", "jobs": "--jobs", "scheduler": "--scheduler",
    "seeds": "--seeds", "cache_dir": "--cache", "config_path": "--config",
    "out_dir": "--out", "formats": "--format", "fronts": "--fronts", "alphas": "--alphas",
    "ranges": "--ranges", "noise": "--noise", "noises": "--noise", "weights": "--weights",
    "sweeps": "--sweeps", "duration": "--duration", "estimators": "--estimators",
    # derive (obsanalysis.symbolic.derivation.derive)
    "order": "--order", "max_order": "--max-order", "method": "--method", "at": "--at",
    "when": "--when", "identify": "--identify", "checks": "--check", "timeout": "--timeout",
    "input_derivatives": "--input-derivatives", "range_output": "--range-output",
}
"""Library parameter name -> the flag that sets it on the command line."""


def flag_message(error: BaseException) -> str:
    """``error``'s message with the parameters it names (its ``param``) spelled as flags.

    Each parameter, in the order the message names them, is rewritten at its first mention
    after the one before: ``name='value'`` becomes ``--flag value``, a bare ``name`` (a
    whole word) becomes ``--flag``. A name without a flag, or not found, is left alone.
    """
    text = str(error)
    pos = 0
    for name in getattr(error, "params", ()):
        flag = FLAGS.get(name)
        if flag is None:
            continue
        word = rf"(?<![\w-]){re.escape(name)}"
        m = re.compile(word + r"=(['\"])(.*?)\1").search(text, pos)
        if m is not None:
            new = f"{flag} {m.group(2)}"
        else:
            m = re.compile(word + r"(?![\w-])").search(text, pos)
            if m is None:
                continue
            new = flag
        text = text[:m.start()] + new + text[m.end():]
        pos = m.start() + len(new)
    return text


def add_scenario_options(p) -> None:
    """``--model``, ``--target``, ``--metric``: what ``simulate`` and ``sweep`` run."""
    p.add_argument("--model", required=True,
                   help="catalogue name (unicycle, fish) or a .toml model file")
    p.add_argument("--target", required=True, help="static or moving")
    p.add_argument("--metric", required=True, help="O1, O2, O3 or O4")


def add_run_options(p, *, single: bool) -> None:
    """``--config``; with ``single`` also the one run's scenario (``simulate``)."""
    if single:
        add_scenario_options(p)
        p.add_argument("--alpha", required=True, type=float, help="tracking weight in [0, 1]")
        p.add_argument("--seed", type=int, default=None, help="noise seed (default from config)")
        p.add_argument("--duration", type=float, default=None, help="simulated seconds")
    p.add_argument("--config", default=None, help="TOML file overriding the default settings")


def add_study_options(p, *, sweep: bool = False, tables_default: str | None = "all") -> None:
    """Tables (not for ``sweep``), ``--quick``, the executor, seeds and the run cache.

    ``tables_default`` None: ``all``, or none when only ``--sweeps`` are reported.
    """
    if not sweep:
        p.add_argument("--tables", default=tables_default,
                       help="all, a range such as I-VI, or a list I,III" + (
                           "" if tables_default else
                           "; none for no study (default: all, none with --sweeps)"))
    p.add_argument("--quick", action="store_true", help="short runs, for a fast look and tests")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: cores)")
    p.add_argument("--scheduler", default=None, help="Dask distributed scheduler address")
    p.add_argument("--seeds", type=int, default=1 if sweep else None,
                   help="noise realisations per table cell (paired: the same seeds for "
                        "every alpha; default " + ("1)" if sweep else "8, on which the "
                                                   "claims are judged)"))
    p.add_argument("--cache", default=None,
                   help="run cache directory (default: runs/ inside the output directory)")
