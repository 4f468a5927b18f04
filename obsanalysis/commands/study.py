"""``obsanalysis study``: the paper's tables as runs, compared with the paper."""

from __future__ import annotations

from .options import add_run_options, add_study_options


def add_parser(sub) -> None:
    p = sub.add_parser("study", help="the paper's tables as runs, compared with the paper")
    add_study_options(p)
    add_run_options(p, single=False)
    p.add_argument("--estimators", default=None,
                   help="also run the paper's divergence cells with these estimators "
                        "(ekf,ukf,mhe): closed loop and on the EKF's measurements, "
                        "into OUT/estimators.json")
    p.add_argument("--out", required=True, help="output directory")


def run(args) -> int:
    """Run (or resume) the study; print the tables beside the paper's."""
    from ..api import run_study
    from ..study.tables import format_tables

    result = run_study(args.tables, args.out, quick=args.quick, jobs=args.jobs,
                       scheduler=args.scheduler, seeds=args.seeds, config_path=args.config,
                       cache_dir=args.cache, progress=True, estimators=args.estimators)
    study = result.data
    print(format_tables(study))
    if args.estimators:
        import json

        from ..study.estimators import ESTIMATORS_FILE, format_estimators

        with open(result.path.parent / ESTIMATORS_FILE, encoding="utf-8") as f:
            print(format_estimators(json.load(f)))
    print(f"wrote {result.path} ({study['cache']['computed']} runs computed, "
          f"{study['cache']['hits']} from the cache)")
    return 1 if study["failed"] else 0
