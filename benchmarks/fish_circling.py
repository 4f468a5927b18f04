"""Why the fish drifted away from its static target, and the check that it now circles.

Run ``python benchmarks/fish_circling.py [--experiments] [--ensemble] [--seeds S]
[--only NAME ...] [--json FILE]``. Every run is a default 300 s static-target closed loop
(``obsanalysis.models.glider.FISH_RUN_DEFAULTS``) with the overrides of one experiment; runs go
one after the other in this process (the first run of a metric and horizon compiles
its NLP, 25-50 s, cached). For each run the table gives the circling criteria of
:func:`obsanalysis.models.glider.circling_criteria` over the second half (winding number,
band and drift of the tracking error), the second-half and whole-run mean tracking
error, the estimation error mean, and the NMPC's median solve time and mean
iterations per step.

``--timing`` compares the NMPC's time per step before and after (:func:`timing`).
``--s-turn`` reproduces the open-loop evidence for the S-turn (:func:`s_turn_analysis`).
``--experiments`` (the default) reruns the recorded experiments of
``docs/fish_circling.md`` (seed 0, O1 alpha 0.7 and O2 alpha 0.5; an experiment at
alpha = 1 runs once, with O1, as the metric then has no weight). ``--ensemble`` runs
the defaults over seeds ``0 .. S-1`` (default 8), both metrics and every fish alpha of
the paper's Tables VII and VIII, and prints how many runs meet the criteria.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: import the checkout, not an install
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from obsanalysis.models.glider import circling_criteria  # noqa: E402
from obsanalysis.runtime.closed_loop import _BUILT, simulate  # noqa: E402
from obsanalysis.settings import make_settings  # noqa: E402
from obsanalysis.study.tables import paper  # noqa: E402

# The supervisor up to version 0.3.0 (before the circling rules): free glide magnitudes and tail.
OLD_SUPERVISOR = {"m0_glide": [0.03, 0.05], "rp1_glide": [0.005, 0.015],
                  "turn_commit_range": 0.0}
PINNED = {"m0_glide": [0.05, 0.05], "rp1_glide": [0.01, 0.01]}
NO_REVERSAL = {"z_max": 1000.0}  # never reaches the bottom of the band in 300 s
FREE_TAIL = {"turn_commit_range": 0.0}
SETTINGS = (("O1", 0.7), ("O2", 0.5))  # the two cells the circling was first studied on
TAIL_45 = math.pi / 4  # the tail's mechanical limit (fish_model.md section 1)

EXPERIMENTS: dict[str, tuple[str, dict]] = {
    "before": ("the defaults of 0.3.0 (10 s horizon)",
               {"supervisor": OLD_SUPERVISOR}),
    "before-alpha1": ("as before, pure tracking (alpha = 1)",
                      {"supervisor": OLD_SUPERVISOR, "alpha": 1.0}),
    "before-20s": ("as before, 20 s horizon",
                   {"supervisor": OLD_SUPERVISOR, "horizon": 20.0}),
    "before-tail45": ("as before, tail bound +-45 deg",
                      {"supervisor": OLD_SUPERVISOR, "u_min": [-0.095, -0.02, -TAIL_45],
                       "u_max": [0.095, 0.02, TAIL_45]}),
    "pinned": ("glide magnitudes pinned, tail free (10 s horizon)",
               {"supervisor": {**PINNED, **FREE_TAIL}}),
    "pinned-20s": ("glide magnitudes pinned, tail free, 20 s horizon",
                   {"supervisor": {**PINNED, **FREE_TAIL}, "horizon": 20.0}),
    "pinned-20s-noreversal": ("as pinned-20s without a depth reversal",
                              {"supervisor": {**PINNED, **FREE_TAIL, **NO_REVERSAL},
                               "horizon": 20.0}),
    "turn-only": ("turn direction committed, glide magnitudes free",
                  {"supervisor": {"m0_glide": [0.03, 0.05], "rp1_glide": [0.005, 0.015]}}),
    "default": ("the defaults: glide pinned and turn committed (10 s horizon)", {}),
    "glide-band-1pct": ("as the defaults with 1 % wide glide bands instead of pinned ones",
                        {"supervisor": {"m0_glide": [0.0495, 0.05],
                                        "rp1_glide": [0.0099, 0.01]}}),
    "default-noreversal": ("the defaults without a depth reversal",
                           {"supervisor": NO_REVERSAL}),
    "default-alpha1": ("the defaults, pure tracking (alpha = 1)", {"alpha": 1.0}),
}

PAPER_ALPHAS = {t["metric"]: tuple(t["alphas"]) for t in paper()["tables"]
                if t["model"] == "fish"}
"""The fish alphas of the paper's Tables VII (O1) and VIII (O2)."""


def run_one(overrides: dict, metric: str, alpha: float, seed: int) -> dict:
    """One default static-target fish run with ``overrides``: criteria and statistics."""
    values = {"model": "fish", "target": "static", "metric": metric, "alpha": alpha,
              "seed": seed, **overrides}
    if "supervisor" in overrides:  # merge into the defaults' supervisor, key by key
        values["supervisor"] = {**make_settings(**{"model": "fish"}).supervisor,
                                **overrides["supervisor"]}
    # A fresh NMPC for every run: a FATROP solver that has solved with pinned bounds
    # (lower = upper) carries that into later runs with a band (observed: the 1 % band
    # after a pinned run gave the pinned run's result), so reused ones make the table
    # depend on the order of the runs. Rebuilding loads the cached compiled library.
    _BUILT.clear()
    t0 = time.perf_counter()
    s, a = simulate(make_settings(**values))
    crit = circling_criteria(a["t"], a["x_true"][:, :2])
    return {"metric": values["metric"], "alpha": values["alpha"], "seed": seed, **crit,
            "track_mean": s["tracking_error"]["mean"], "track_min": s["tracking_error"]["min"],
            "est_mean": s["estimation_error"]["mean"], "median_ms": s["solver"]["median_ms"],
            "iterations": s["solver"]["mean_iterations"], "failures": s["solver"]["failures"],
            "wall_s": time.perf_counter() - t0}


HEADER = (f"{'experiment':24s} {'metric':6s} {'alpha':>5s} {'seed':>4s} {'turns':>6s} "
          f"{'band':>5s} {'drift':>6s} {'mean2':>5s} {'mean':>5s} {'est':>6s} {'ms':>5s} "
          f"{'iter':>5s} ok")


def line(name: str, r: dict) -> str:
    return (f"{name:24s} {r['metric']:6s} {r['alpha']:5.2f} {r['seed']:4d} {r['turns']:6.2f} "
            f"{r['band']:5.2f} {r['drift']:6.2f} {r['mean']:5.2f} {r['track_mean']:5.2f} "
            f"{r['est_mean']:6.3f} {r['median_ms']:5.1f} {r['iterations']:5.1f} "
            f"{'yes' if r['ok'] else 'NO'}")


def markdown(rows: list[dict]) -> str:
    """The rows as a Markdown table (for ``docs/fish_circling.md``)."""
    out = ["| experiment | metric | alpha | seed | turns | band [m] | drift [m] | mean 2nd "
           "half [m] | mean [m] | est. mean [m] | iterations | circles |",
           "|" + "---|" * 12]
    for r in rows:
        out.append(f"| {r['experiment']} | {r['metric']} | {r['alpha']:g} | {r['seed']} | "
                   f"{r['turns']:.2f} | {r['band']:.2f} | {r['drift']:.2f} | {r['mean']:.2f} | "
                   f"{r['track_mean']:.2f} | {r['est_mean']:.3f} | {r['iterations']:.1f} | "
                   f"{'yes' if r['ok'] else 'no'} |")
    return "\n".join(out)


def experiments(only=None) -> list[dict]:
    """The recorded experiments (seed 0, :data:`SETTINGS` unless alpha is overridden)."""
    rows = []
    print(HEADER, flush=True)
    for name, (_, over) in EXPERIMENTS.items():
        if only and name not in only:
            continue
        # at alpha = 1 the metric has no weight: one run stands for both
        settings = SETTINGS[:1] if over.get("alpha") == 1.0 else SETTINGS
        for metric, alpha in settings:
            r = run_one(over, metric, over.get("alpha", alpha), 0)
            rows.append({"experiment": name, **r})
            print(line(name, r), flush=True)
    return rows


def ensemble(seeds: int) -> list[dict]:
    """The defaults over seeds, both metrics and the paper's fish alphas."""
    rows = []
    print(HEADER, flush=True)
    for metric, alphas in PAPER_ALPHAS.items():
        for alpha in alphas:
            for seed in range(seeds):
                r = run_one({}, metric, alpha, seed)
                rows.append({"experiment": "default", **r})
                print(line("default", r), flush=True)
    ok = sum(r["ok"] for r in rows)
    print(f"{ok} of {len(rows)} runs keep circling (|turns| >= 1, band <= 4 m, "
          f"|drift| <= 1 m over the second half)", flush=True)
    return rows


def s_turn_analysis(long_s: float = 80.0, away: float = 1.5) -> list[dict]:
    """Why the receding horizon reverses the tail: the S-turn against the turn back.

    Runs ``pinned-20s-noreversal`` (O1, alpha 0.7, seed 0). At each tail reversal made
    while the glider moves away from the target beyond ``away`` metres, it rolls out
    from the true state of that step with the prediction model (a) the tail held on the
    side of the turn in progress, (b) the NMPC's plan (solved afresh from that state),
    then that side again, and prints the sums of squared planar range over the NMPC's
    horizon and over ``long_s``.
    """
    import numpy as np

    from obsanalysis.runtime.closed_loop import build, resolve

    name = "pinned-20s-noreversal"
    over = EXPERIMENTS[name][1]
    values = {"model": "fish", "target": "static", "metric": "O1", "alpha": 0.7, "seed": 0,
              **over, "supervisor": {**make_settings(**{"model": "fish"}).supervisor,
                                     **over["supervisor"]}}
    run = resolve(make_settings(**values))
    c = run.settings
    _, a = simulate(c)
    b = build(run)
    X, U, d = a["x_true"], a["u"], a["track_error"]
    tail = U[:, 2]
    steps = [k for k in range(1, len(U)) if np.sign(tail[k]) != np.sign(tail[k - 1])
             and min(abs(tail[k]), abs(tail[k - 1])) > np.radians(10)
             and d[k] > away and d[k] > d[k - 1]]
    p = np.asarray(b.mf.p_default, float)
    p[list(b.vel_idx)] = 0.0
    n_long = int(round(long_s / c.simulation.dt))

    def rollout(x, plan):
        d2 = []
        for u in plan:
            x = np.asarray(b.F_pred(x, u, p)).ravel()
            d2.append(x[0] ** 2 + x[1] ** 2)
        return np.asarray(d2)

    print(f"{name}, O1 alpha 0.7 seed 0: tail reversals while heading away beyond "
          f"{away} m; sums of squared range [m^2] over the {c.nmpc.horizon:.0f} s horizon "
          f"and over {long_s:.0f} s")
    out = []
    for k in steps:
        keep = np.array([U[k - 1, 0], U[k - 1, 1], tail[k - 1]])
        b.nmpc.reset()
        res = b.nmpc.solve(X[k], U[k - 1], c.nmpc.alpha, np.repeat(p[:, None], c.N, 1))
        plans = {"keep turning": np.tile(keep, (n_long, 1)),
                 "NMPC plan": np.vstack([res.plan, np.tile(keep, (n_long - c.N, 1))])}
        row = {"t": k * c.simulation.dt, "range": float(d[k])}
        for label, plan in plans.items():
            d2 = rollout(X[k].copy(), plan)
            row[label] = (float(d2[:c.N].sum()), float(d2.sum()))
        out.append(row)
        print(f"  t = {row['t']:3.0f} s, range {row['range']:.2f} m: keep turning "
              f"{row['keep turning'][0]:6.1f} / {row['keep turning'][1]:6.1f}, NMPC plan "
              f"(tail reversed) {row['NMPC plan'][0]:6.1f} / {row['NMPC plan'][1]:6.1f}")
    return out


def timing(repeat: int = 2) -> list[dict]:
    """NMPC time per step, old defaults (``before``) against the defaults, interleaved.

    The two configurations alternate ``repeat`` times (seed 0, O1 alpha 0.6 and O2
    alpha 0.4, the settings of ``benchmarks/bench_fish.py``) so that both see the same
    machine load; per run the median solve time and mean iterations per step.
    """
    rows = []
    print(HEADER, flush=True)
    for _ in range(repeat):
        for name in ("before", "default"):
            for metric, alpha in (("O1", 0.6), ("O2", 0.4)):
                r = run_one(EXPERIMENTS[name][1], metric, alpha, 0)
                rows.append({"experiment": name, **r})
                print(line(name, r), flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiments", action="store_true", help="the recorded experiments")
    ap.add_argument("--ensemble", action="store_true", help="the defaults over seeds")
    ap.add_argument("--s-turn", action="store_true",
                    help="the open-loop comparison of the S-turn and the turn back")
    ap.add_argument("--timing", action="store_true",
                    help="per-step NMPC time, old defaults against the defaults, interleaved")
    ap.add_argument("--repeat", type=int, default=2, help="--timing: rounds")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--only", nargs="*", help="experiments to run (names)")
    ap.add_argument("--json", type=Path, help="write the rows to this file")
    ap.add_argument("--markdown", type=Path, help="print the rows of this JSON file as a "
                    "Markdown table and stop")
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown(json.loads(args.markdown.read_text())))
        return 0
    if args.s_turn:
        s_turn_analysis()
        return 0
    rows = timing(args.repeat) if args.timing else []
    if args.experiments or not (args.ensemble or args.timing):
        rows += experiments(args.only)
    if args.ensemble:
        rows += ensemble(args.seeds)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
