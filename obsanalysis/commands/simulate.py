"""``obsanalysis simulate``: one closed-loop NMPC + EKF run."""

from __future__ import annotations

from .options import add_run_options


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="one closed-loop NMPC + EKF run")
    add_run_options(p, single=True)
    p.add_argument("--out", required=True, help="output directory (summary.json, trajectory.npz)")


def run(args) -> int:
    """Validate everything, run, then write atomically (:func:`obsanalysis.api.simulate`)."""
    from ..api import simulate

    r = simulate(args.model, args.target, args.metric, args.alpha, seed=args.seed,
                 duration=args.duration, config_path=args.config or None, out_dir=args.out)
    summary = r.summary
    e, tr, s = summary["estimation_error"], summary["tracking_error"], summary["solver"]
    print(f"{r.settings.label}: "
          f"estimation error max {e['max']:.4f} mean {e['mean']:.4f} m, tracking error "
          f"min {tr['min']:.4f} mean {tr['mean']:.4f} m, solve median {s['median_ms']:.2f} ms, "
          f"{s['failures']} failures, "
          f"{summary.get('estimator', {}).get('kind', 'ekf').upper()} "
          f"{'DIVERGED' if summary['ekf']['diverged'] else 'ok'}"
          f" -> {args.out}")
    return 0
