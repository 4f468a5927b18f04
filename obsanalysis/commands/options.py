"""Options several commands share: a run's scenario, the executor, the run cache."""

from __future__ import annotations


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
