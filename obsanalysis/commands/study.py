"""``obsanalysis study``: the paper's tables as runs, compared with the paper."""

from __future__ import annotations

from .options import add_run_options, add_study_options


def add_parser(sub) -> None:
    p = sub.add_parser("study", help="the paper's tables as runs, compared with the paper")
    add_study_options(p)
    add_run_options(p, single=False)
    p.add_argument("--out", required=True, help="output directory")


def run(args) -> int:
    """Run (or resume) the study; print the tables beside the paper's."""
    from ..api import run_study
    from ..study.tables import format_tables

    result = run_study(args.tables, args.out, quick=args.quick, jobs=args.jobs,
                       scheduler=args.scheduler, seeds=args.seeds, config_path=args.config,
                       cache_dir=args.cache, progress=True)
    study = result.data
    print(format_tables(study))
    print(f"wrote {result.path} ({study['cache']['computed']} runs computed, "
          f"{study['cache']['hits']} from the cache)")
    return 1 if study["failed"] else 0
