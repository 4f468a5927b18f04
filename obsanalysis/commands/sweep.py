"""``obsanalysis sweep``: a dense alpha sweep, its trade-off front and divergence map."""

from __future__ import annotations

from .options import add_run_options, add_scenario_options, add_study_options


def add_parser(sub) -> None:
    p = sub.add_parser("sweep", help="dense alpha sweep: trade-off front, divergence map")
    add_scenario_options(p)
    p.add_argument("--alphas", default="0:1:21", help="start:stop:count or a list (0:1:21)")
    p.add_argument("--ranges", default=None, help="initial ranges in m, e.g. 3,7,12")
    p.add_argument("--noise", default=None, help="range-noise std levels in m, e.g. 0.05,0.1")
    p.add_argument("--weights", default=None,
                   help="minimise tracking=W1,estimation=W2 (weighted mean errors)")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per run")
    add_study_options(p, sweep=True)
    add_run_options(p, single=False)
    p.add_argument("--out", required=True, help="output directory")


def run(args) -> int:
    """Run (or resume) the sweep; print its front."""
    from ..api import run_sweep

    result = run_sweep(args.model, args.target, args.metric, args.alphas, args.out,
                       seeds=args.seeds, ranges=args.ranges, noises=args.noise,
                       weights=args.weights, jobs=args.jobs, scheduler=args.scheduler,
                       config_path=args.config, cache_dir=args.cache,
                       duration=args.duration, progress=True)
    path, res = result.path, result.data
    print(f"{'alpha':>7} {'tracking mean (95% CI)':>28} {'estimation mean (95% CI)':>30} "
          f"{'diverged':>9} pareto")
    for p in res["points"]:
        if not p["runs"]:
            print(f"{p['alpha']:7.3f}  missing")
            continue
        t, e = p["tracking_ci95"], p["estimation_ci95"]
        print(f"{p['alpha']:7.3f} {p['tracking_mean']:9.4f} [{t[0]:7.4f}, {t[1]:7.4f}] "
              f"{p['estimation_mean']:11.4f} [{e[0]:7.4f}, {e[1]:7.4f}] "
              f"{p['divergence_fraction']:9.2f} {'*' if p['pareto'] else ''}")
    b = res["best"]
    if b:
        print(f"best alpha for {res['weights']['tracking']:g}*tracking + "
              f"{res['weights']['estimation']:g}*estimation: {b['alpha']:g} "
              f"(objective {b['objective']:.4f})")
    print(f"wrote {path} ({res['cache']['computed']} runs computed, "
          f"{res['cache']['hits']} from the cache)")
    return 1 if res["failed"] else 0
