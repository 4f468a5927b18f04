"""``obsanalysis sweep``: a dense alpha sweep, its trade-off front and divergence map."""

from __future__ import annotations

from ..report.format import alpha, measure
from ..study.claims import MIN_SEEDS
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
    for cell in result.cells:
        print_front(cell, res)
    b = res["best"]
    if b and not result.pooled:
        print(f"best alpha for {res['weights']['tracking']:g}*tracking + "
              f"{res['weights']['estimation']:g}*estimation: {alpha(b['alpha'])} "
              f"(objective {measure(b['objective'], 4)})")
    seeds = int(res.get("seeds") or 1)
    if seeds < MIN_SEEDS:
        print(f"provisional: {seeds} seed{'s' if seeds != 1 else ''} per point, fewer than "
              f"{MIN_SEEDS}: the intervals are wide and the ranking may change")
    print(f"wrote {path} ({res['cache']['computed']} runs computed, "
          f"{res['cache']['hits']} from the cache)")
    return 1 if res["failed"] else 0


def print_front(cell: dict, res: dict) -> None:
    """One grid cell's front as a table (its setting above it when the sweep has a grid)."""
    where = [f"initial range {cell['initial_range']:g} m"
             if cell.get("initial_range") is not None else "",
             f"range noise {cell['range_std']:g} m" if cell.get("range_std") is not None
             and res.get("noises") else ""]
    where = [w for w in where if w]
    if res.get("ranges") or res.get("noises"):
        b = cell.get("best")
        label = ", ".join(where) or "the model's own setting"
        print(f"-- {label}"
              + (f": best alpha {alpha(b['alpha'])} (objective {measure(b['objective'], 4)})"
                 if b else ""))
    print(f"{'alpha':>9} {'tracking mean (95% CI)':>30} {'estimation mean (95% CI)':>32} "
          f"{'diverged':>9} pareto")
    for p in cell.get("points") or []:
        if not p["runs"]:
            print(f"{alpha(p['alpha']):>9}  missing")
            continue
        t, e = p["tracking_ci95"], p["estimation_ci95"]
        print(f"{alpha(p['alpha']):>9} {measure(p['tracking_mean'], 4):>9} "
              f"[{measure(t[0], 4):>8}, {measure(t[1], 4):>8}] "
              f"{measure(p['estimation_mean'], 4):>11} "
              f"[{measure(e[0], 4):>8}, {measure(e[1], 4):>8}] "
              f"{p['divergence_fraction']:9.2f} {'*' if p['pareto'] else ''}")
