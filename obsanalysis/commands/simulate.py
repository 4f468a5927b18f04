"""``obsanalysis simulate``: one closed-loop NMPC + EKF run."""

from __future__ import annotations

from .options import add_run_options


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="one closed-loop NMPC + EKF run")
    add_run_options(p, single=True)
    p.add_argument("--out", required=True, help="output directory (summary.json, trajectory.npz)")


def run(args) -> int:
    """Validate everything, run, then write atomically."""
    from ..results import check_run_dir, write_run
    from ..runtime.closed_loop import resolve, simulate
    from ..settings import load_config_file, make_settings

    tables = load_config_file(args.config) if args.config else {}
    flags = {"model": args.model, "target": args.target, "metric": args.metric,
             "alpha": args.alpha}
    if args.seed is not None:
        flags["seed"] = args.seed
    if args.duration is not None:
        flags["duration"] = args.duration
    config = make_settings(tables, **flags)
    run = resolve(config)  # model-dependent checks before anything is written
    check_run_dir(args.out)
    summary, arrays = simulate(run)
    write_run(args.out, summary, arrays)
    e, tr, s = summary["estimation_error"], summary["tracking_error"], summary["solver"]
    print(f"{config.label}: "
          f"estimation error max {e['max']:.4f} mean {e['mean']:.4f} m, tracking error "
          f"min {tr['min']:.4f} mean {tr['mean']:.4f} m, solve median {s['median_ms']:.2f} ms, "
          f"{s['failures']} failures, EKF {'DIVERGED' if summary['ekf']['diverged'] else 'ok'}"
          f" -> {args.out}")
    return 0
