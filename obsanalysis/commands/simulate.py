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
          f"{solver_words(s)}{compiled_words(summary)}, "
          f"{summary.get('estimator', {}).get('kind', 'ekf').upper()} "
          f"{'DIVERGED' if summary['ekf']['diverged'] else 'ok'} -> {args.out}")
    return 0


def solver_words(s: dict) -> str:
    """``"0 failures"``, and how many steps IPOPT solved when another solver handed them
    over (``"0 failures, 128 of 200 steps by IPOPT"``), and an ``auto`` switch with its
    reason, and the steps on which every solver failed, from a summary's ``solver``
    block."""
    from ..nmpc.controller import SHIFTED_PLAN

    words = f"{s['failures']} failures"
    by_ipopt, n = int(s.get("ran", {}).get("ipopt", 0)), int(s.get("n_solves", 0))
    d = s.get("auto_decision") or {}
    if s.get("retries") or "switched" in d:
        words += f", {by_ipopt} of {n} steps by IPOPT"
    if "switched" in d:
        words += (f" (auto: {d['picked']} switched to {d['switched']} at step "
                  f"{d['at_step']}: {d['why']})")
    kept = int(s.get("ran", {}).get(SHIFTED_PLAN, 0))
    if kept:  # every solver of those steps failed: the previous plan, shifted, was applied
        words += f", {kept} of {n} steps on the shifted plan (no solver succeeded)"
    return words


def compiled_words(summary: dict) -> str:
    """``", 14.2 s compiling (not in wall time)"`` when the run compiled libraries."""
    c = float(summary.get("compile_time_s") or 0.0)
    return f", {c:.1f} s compiling (not in wall time)" if c > 0 else ""
