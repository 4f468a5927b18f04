"""``obsanalysis report``: run (or resume) the study, then render it as HTML and PDF.

``--fronts`` adds one alpha sweep per scenario and metric (sharing the study's run
cache) for the trade-off fronts, recommendations and divergence maps. ``--sweeps``
renders sweeps already written by ``obsanalysis sweep`` (of any model, a model file's
too); given alone it runs no study and the report holds those sweeps, their models and
their observability analysis; with ``--tables`` the paper's tables come too.
"""

from __future__ import annotations

from .options import add_run_options, add_study_options


def add_parser(sub) -> None:
    p = sub.add_parser("report", help="run the study and render it as HTML and PDF")
    add_study_options(p, tables_default=None)
    add_run_options(p, single=False)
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
    p.add_argument("--estimators", default=None,
                   help="also run the paper's divergence cells with these estimators "
                        "(ekf,ukf,mhe) for the report's estimator section")
    p.add_argument("--sweeps", default=None, metavar="DIR[,DIR...]",
                   help="also render these existing sweeps (directories written by "
                        "obsanalysis sweep, of any model); alone, without --tables, the "
                        "report holds them only and runs no study")


def run(args) -> int:
    """Check the input, run what is missing, render; print the files written."""
    from ..api import report

    result = report(args.tables, args.out, formats=args.format, quick=args.quick,
                    seeds=args.seeds, jobs=args.jobs, scheduler=args.scheduler,
                    cache_dir=args.cache, config_path=args.config, fronts=args.fronts,
                    alphas=args.alphas, ranges=args.ranges, noise=args.noise,
                    weights=args.weights, sweeps=args.sweeps, progress=True,
                    estimators=args.estimators)
    for fmt, path in result.paths.items():
        print(f"{fmt}: {path}")
    return 0
