"""A small, realistic study directory for the report tests, independent of the simulator.

:func:`make_study` writes ``study.json`` with the paper's eight tables and, per table and
alpha, ``runs/<key>/summary.json`` and ``trajectory.npz`` following docs/CONTRACTS.md.
The layout is that of :func:`obsanalysis.study.tables.run_study`: ``runs`` holds, per alpha, a
list of run directories (one per seed) relative to the study directory, and claims sit
with their table. Trajectories come from a crude kinematic tracker (a unicycle that turns
towards the target, spiralling more for small alpha) and a synthetic EKF error; every
number is made up but of the right size, and reproducible from the seed.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from obsanalysis import SCHEMA_VERSION
from obsanalysis.results import write_run

ROW_KEYS = ("estimation_error_max", "estimation_error_mean",
            "tracking_error_min", "tracking_error_mean")

# (id, model, target, metric, paper figure, alphas, paper rows in ROW_KEYS order)
PAPER = [
    ("I", "unicycle", "static", "O1", 1, [0.02, 0.05, 0.5],
     [[0.6366, 0.4996, 0.3530], [0.1413, 0.1492, 0.0518],
      [0.3012, 0.2979, 0.2557], [2.0173, 2.2304, 0.9942]]),
    ("II", "unicycle", "static", "O2", 2, [0.3, 0.4, 0.5],
     [[0.6783, 0.7746, 1.5059], [0.2230, 0.2391, 0.2808],
      [0.0594, 0.0055, 0.0039], [3.3466, 2.1224, 1.8357]]),
    ("III", "unicycle", "static", "O3", 3, [0.02, 0.05, 0.5],
     [[0.3664, 0.5093, 0.9413], [0.1197, 0.0954, 0.0812],
      [0.6909, 0.5119, 0.3233], [2.3329, 1.5494, 1.0285]]),
    ("IV", "unicycle", "moving", "O1", 4, [0.02, 0.05, 0.5],
     [[1.6683, 0.9789, 0.9435], [0.6362, 0.2265, 0.1590],
      [3.1623, 0.1418, 0.027], [5.4270, 2.4693, 0.9526]]),
    ("V", "unicycle", "moving", "O2", 5, [0.3, 0.4, 0.5],
     [[1.4734, 2.2962, 6.9132], [0.3542, 0.5762, 2.2937],
      [0.0827, 0.3646, 0.2188], [3.5718, 1.7745, 4.12]]),
    ("VI", "unicycle", "moving", "O3", 6, [0.02, 0.05, 0.5],
     [[0.6449, 0.4694, 35.9], [0.1641, 0.1277, 16.49],
      [0.4182, 0.3646, 0.0827], [2.6441, 1.8114, 11.22]]),
    ("VII", "fish", "static", "O1", 8, [0.4, 0.6, 0.7],
     [[0.4116, 0.4730, 0.3709], [0.1734, 0.1012, 0.1758],
      [0.1475, 0.8437, 0.5170], [4.1080, 3.4323, 2.8236]]),
    ("VIII", "fish", "static", "O2", 7, [0.2, 0.4, 0.5],
     [[0.6353, 0.3757, 0.6091], [0.1204, 0.1337, 0.1092],
      [3.9519, 2.3574, 1.1152], [6.8256, 3.6380, 2.4190]]),
]

NOT_GIVEN = ["simulation duration", "initial states", "noise standard deviations",
             "moving-target trajectory", "EKF process noise", "target trajectory in fish runs"]

EVIL = "<script>alert(1)</script>"


def _trajectory(rng, model, target, alpha, k, dt):
    """One made-up closed-loop run: arrays named and shaped as in docs/CONTRACTS.md."""
    t = np.arange(k + 1) * dt
    v_ta = np.array([0.08, 0.04]) if target == "moving" else np.zeros(2)
    tgt = np.outer(t, v_ta)
    pos = np.array([-6.0, -4.0])
    psi = 0.3
    spiral = 1.3 * (1.0 - alpha) ** 2
    tracker, rel_v, inputs = [pos.copy()], [], []
    u_prev = np.zeros(2)
    for i in range(k):
        rel = pos - tgt[i]
        want = math.atan2(-rel[1], -rel[0]) + spiral * math.tanh(np.linalg.norm(rel) / 2)
        turn = (want - psi + math.pi) % (2 * math.pi) - math.pi
        dist = np.linalg.norm(rel)
        u = np.array([min(0.3, 0.15 + 0.1 * dist), np.clip(turn / dt, -0.785, 0.785)])
        u = u_prev + np.clip(u - u_prev, [-0.1 * dt, -0.52 * dt], [0.1 * dt, 0.52 * dt])
        u_prev = u
        psi += u[1] * dt
        vel = u[0] * np.array([math.cos(psi), math.sin(psi)])
        pos = pos + vel * dt
        tracker.append(pos.copy())
        rel_v.append(vel - v_ta)
        inputs.append(u)
    tracker = np.array(tracker)
    rel = tracker - tgt
    rel_v = np.array(rel_v + [rel_v[-1]])
    P = np.empty((k + 1, 2, 2))
    P[0] = np.diag([0.09, 0.09])
    for i in range(k):
        P[i + 1] = 0.96 * P[i] + np.diag([2e-4, 1e-4]) + 2e-5
    e = np.zeros((k + 1, 2))
    for i in range(k):
        e[i + 1] = 0.9 * e[i] + rng.multivariate_normal(np.zeros(2), 0.19 * P[i + 1])
    x, y, vx, vy = rel[:, 0], rel[:, 1], rel_v[:, 0], rel_v[:, 1]
    det = x * vy - y * vx
    s = np.array([np.linalg.svd(np.array([[a, b], [c, d]]), compute_uv=False)
                  for a, b, c, d in zip(x, y, vx, vy)])
    n = 18 if model == "fish" else 3
    x_true = np.zeros((k + 1, n))
    x_true[:, :2] = rel
    m = 3 if model == "fish" else 2
    u = np.zeros((k, m))
    u[:, :2] = np.array(inputs)
    if model == "fish":
        u_lo, u_hi = np.array([-0.095, -0.02, -0.785]), np.array([0.095, 0.02, 0.785])
        u = np.clip(u * np.array([0.3, 0.06, 1.0]), u_lo, u_hi)
    else:
        u_lo, u_hi = np.array([0.0, -math.pi / 4]), np.array([0.3, math.pi / 4])
    solve_ms = rng.lognormal(math.log(12.0), 0.35, k)
    ok = rng.random(k) > 0.01
    nees = np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e)
    x_est, P_full = x_true.copy(), np.zeros((k + 1, n, n))  # the other states as measured
    x_est[:, :2], P_full[:, :2, :2] = rel + e, P
    y = np.linalg.norm(rel, axis=1)[:, None]
    return {
        "t": t, "x_true": x_true, "x_est": x_est, "P": P_full, "pos_est": rel + e,
        "P_pos": P, "y": y, "y_pred": y, "innovations": np.zeros_like(y), "u": u, "target": tgt,
        "tracker": tracker, "est_error": np.linalg.norm(e, axis=1),
        "track_error": np.linalg.norm(rel, axis=1), "O1": -s[:, 1] / s[:, 0], "O2": -det**2,
        "sigma_min": s[:, 1], "nees": nees, "u_lo": u_lo, "u_hi": u_hi,
        "solve_ms": solve_ms, "solver_ok": ok,
    }


def _summary(traj, config, key):
    ms = traj["solve_ms"]
    return {
        "schema_version": SCHEMA_VERSION, "package_version": "0.1.0", "key": key,
        "config": config,
        "estimation_error": {"max": float(traj["est_error"].max()),
                             "mean": float(traj["est_error"].mean()),
                             "final": float(traj["est_error"][-1])},
        "estimation_error_by_state": {},
        "tracking_error": {"min": float(traj["track_error"].min()),
                           "mean": float(traj["track_error"].mean()),
                           "final": float(traj["track_error"][-1])},
        "solver": {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
                   "failures": int((~traj["solver_ok"]).sum()), "mean_iterations": 14.2,
                   "n_solves": int(ms.size), "name": "ipopt", "retries": 0, "killed": 0},
        "ekf": {"diverged": False, "divergence_time": None, "inconsistent": False,
                "inconsistency_time": None, "filter_failed": False,
                "nees_mean": float(traj["nees"].mean()), "nees_max": float(traj["nees"].max()),
                "nees_bound": 13.816,
                "fraction_above_bound": float(np.mean(traj["nees"] > 13.816))},
        "wall_time_s": float(ms.sum() / 1000 + 0.4),
    }


def _mean_ci(values):
    """Mean and 95 % interval of a positive quantity, as run_study writes them."""
    from obsanalysis.stats import positive_mean_ci

    return positive_mean_ci(values)


def _comparisons(holds, seeds):
    """Made-up paired differences of a claim whose verdict is ``holds`` (True/False/None)."""
    sign = {True: 1, False: -1, None: 0}[holds]
    lo, hi = {1: (0.01, 0.05), -1: (-0.05, -0.01), 0: (-0.02, 0.03)}[sign]
    return [{"kind": "paired_difference", "claim": "min tracking error: α = 0.02 above "
             "α = 0.05", "row": "tracking_error_min", "alpha_a": 0.02, "alpha_b": 0.05,
             "factor": 1.0, "n": seeds, "mean": (lo + hi) / 2, "ci95": [lo, hi],
             "sign": sign},
            {"kind": "fraction", "claim": "the EKF diverges at α = 0.5", "alpha_a": 0.5,
             "n": seeds, "mean": 0.0, "ci95": [0.0, 0.32], "sign": -1 if sign < 0 else 0}]


def make_study(root, *, seed: int = 0, k: int = 120, dt: float = 0.2,
               missing: tuple = (("VI", 2),), evil: bool = False, seeds: int = 1,
               tables: tuple | None = None, diverged: tuple = (), quick: bool = True) -> Path:
    """Write a study directory under ``root`` and return the path of its ``study.json``.

    Parameters
    ----------
    root : path-like
        Directory to create (parents too).
    seed : int
        Seed of the ``numpy.random.Generator`` behind every made-up number.
    k : int
        Control steps per run.
    dt : float
        Control step, seconds.
    missing : tuple of (table id, alpha index)
        Runs that produced nothing: ``None`` in study.json and no directory.
    evil : bool
        Put ``<script>alert(1)</script>`` into a model name and a configuration string,
        to test that the report escapes them.
    seeds : int
        Noise realisations per cell. Each table carries ``ours`` (the first seed),
        ``ensemble`` (per-seed values, means and positive 95 % intervals),
        ``divergence_fraction`` and claims with ``verdict``, ``robustness`` and
        ``comparisons``, as :func:`obsanalysis.study.tables.run_study` writes them.
    tables : tuple of str, optional
        Only these paper tables (default: all eight).
    diverged : tuple of (table id, alpha index, seed index)
        Runs whose EKF is recorded as diverged.
    quick : bool
        Recorded as the study's ``quick`` flag (shortened runs).
    """
    root = Path(root)
    (root / "runs").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    base = {"duration": k * dt, "dt": dt, "horizon": 5, "substeps": 4,
            "x0": [-6.0, -4.0, 0.3], "x0_est": [-6.0, -4.0], "P0": [[0.09, 0], [0, 0.09]],
            "noise": {"range_std": 0.1, "heading_std": 0.01}, "Q": [[1e-4, 0], [0, 1e-4]],
            "solver": {"name": "ipopt", "max_iter": 100},
            "assumptions": ["duration 24 s (the paper gives none)",
                            "range noise 0.1 m, heading noise 0.01 rad"]}
    out_tables = []
    for tid, model, target, metric, fig, alphas, rows in PAPER:
        if tables is not None and tid not in tables:
            continue
        label = f"{model} {EVIL}" if (evil and tid == "I") else model
        run_names, ours, ci = [], {r: [] for r in ROW_KEYS}, {r: [] for r in ROW_KEYS}
        first = {r: [] for r in ROW_KEYS}
        per_seed = {r: [] for r in (*ROW_KEYS, "diverged", "path_deviation")}
        div_frac = []
        for j, alpha in enumerate(alphas):
            names, cell, div = [], {r: [] for r in (*ROW_KEYS, "path_deviation")}, []
            for sd in range(seeds):
                config = dict(base, model=label, target=target, metric=metric, alpha=alpha,
                              seed=seed + sd,
                              bounds={"u_lo": [0.0, -0.785], "u_hi": [0.3, 0.785],
                                      "du_lo": [-0.1, -0.52], "du_hi": [0.1, 0.52]},
                              target_trajectory={"kind": target, "velocity": [0.08, 0.04]
                                                 if target == "moving" else [0.0, 0.0]})
                key = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]
                traj = _trajectory(rng, model, target, alpha, k, dt)
                summary = _summary(traj, config, key)
                if (tid, j, sd) in diverged:
                    summary["ekf"].update(diverged=True, divergence_time=float(traj["t"][-1]))
                if (tid, j) in missing:  # as run_study records a run that produced nothing
                    names.append(None)
                    continue
                for r in ROW_KEYS:
                    block, stat = r.rsplit("_", 1)
                    cell[r].append(summary[block][stat])
                cell["path_deviation"].append(0.05 + 0.3 * (1 - alpha))
                div.append(summary["ekf"]["diverged"])
                names.append(f"runs/{key}")
                # as the package writes runs: with the hashes the loader verifies
                write_run(root / "runs" / key, summary, traj)
            run_names.append(names)
            for r in ROW_KEYS:
                if cell[r]:
                    m, lo, hi = _mean_ci(cell[r])
                    ours[r].append(m)
                    ci[r].append([lo, hi])
                    first[r].append(cell[r][0])
                else:
                    ours[r].append(None)
                    ci[r].append(None)
                    first[r].append(None)
            for r in (*ROW_KEYS, "path_deviation"):
                per_seed[r].append(cell[r] or [None] * seeds)
            per_seed["diverged"].append(div or [None] * seeds)
            div_frac.append(float(np.mean(div)) if div else None)
        out_tables.append({"id": tid, "model": label, "target": target, "metric": metric,
                           "figure": fig, "alphas": alphas, "runs": run_names, "ours": first,
                           "ours_seed": seed,
                           "ensemble": {"seeds": seeds,
                                        "seed_list": list(range(seed, seed + seeds)),
                                        "mean": ours, "ci95": ci, "per_seed": per_seed,
                                        "interval": "95 % modified-Cox interval"},
                           "divergence_fraction": div_frac,
                           "paper": dict(zip(ROW_KEYS, rows)), "claims": []})
    tables = out_tables
    beside = next((t for t in tables if t["id"] == "VII" and all(t["runs"][i][0]
                                                                 for i in (0, -1))), None)
    if beside is not None:  # as run_study records its run in the paper's setting; the
        # fixture's stand-in for that run is the cell at the first alpha
        paper_setting = [{"model": "fish", "table": "VII", "alpha": beside["alphas"][-1],
                          "seed": seed, "changes": {"dt": 0.2, "horizon": 1.0},
                          "ours_run": beside["runs"][-1][0], "paper_run": beside["runs"][0][0],
                          "our_setting": {"dt": 1.0, "horizon": 10.0},
                          "paper_setting": {"dt": 0.2, "horizon": 1.0}}]
    else:
        paper_setting = []
    verdicts = [True, False, None, True, False, True, True, False, None]
    by_id = {t["id"]: t for t in tables}
    for i, (tid, holds) in enumerate(zip(["I", "I", "II", "II", "III", "VI", "IV", "VIII", "VII"],
                                         verdicts)):
        if tid not in by_id:
            continue
        robustness = (i % (seeds + 1)) / seeds
        verdict = {True: "holds", False: "does not hold", None: "within noise"}[holds]
        if seeds == 1:
            verdict, holds = "not judged", None
        by_id[tid]["claims"].append({
            "id": f"C{i + 1}", "table": tid, "text": f"Claim {i + 1} about Table {tid}.",
            "holds": holds, "verdict": verdict, "seeds": seeds,
            "held_in": [s for s in range(round(robustness * seeds))],
            "first_seed": "holds" if i % 2 else "does not hold",
            "evidence": "min tracking error: α = 0.02 above α = 0.05: paired difference "
                        "+0.03 m", "robustness": robustness,
            "comparisons": _comparisons(holds, seeds)})
    study = {"schema_version": SCHEMA_VERSION, "tables": tables, "quick": quick, "seeds": seeds,
             "base_config": {"note": f"fixture {EVIL}" if evil else "fixture"},
             "default_configs": {"unicycle": base, "fish": base},
             "assumptions": {"duration": "simulated time per run (paper: not given)",
                             "range_std": "std of the range noise (paper: not given)"},
             "not_given": NOT_GIVEN,
             "fish_assumptions": {"assumed_parameters": ["m_h", "K_D0"],
                                  "provenance": {"m_h": ["A", "hull mass, Grace-class"],
                                                 "K_D0": ["A", "drag coefficient guess"]},
                                  "parameters": [
                                      {"name": "m_h", "value": 20.0, "unit": "kg", "tag": "A",
                                       "reason": "hull mass, Grace-class"},
                                      {"name": "K_D0", "value": 6.0, "unit": "kg/m",
                                       "tag": "A", "reason": "drag coefficient guess"},
                                      {"name": "input_limits.u3", "value": [-0.785, 0.785],
                                       "unit": "rad", "tag": "A", "reason": "tail",
                                       "closed_loop_value": [-0.524, 0.524]}]},
             "paper_setup": {"step_s": 0.2, "horizon_s": 1.0},
             "models": _model_facts(base), "paper_setting": paper_setting,
             "versions": {"obsanalysis": "0.1.0", "numpy": np.__version__, "casadi": "3.6.7"}}
    path = root / "study.json"
    path.write_text(json.dumps(study, indent=1))
    return path


def _model_facts(config: dict) -> dict:
    """study.json ``models`` as :func:`obsanalysis.study.pipeline.model_facts` records them (the
    fish's departures from the paper as :func:`obsanalysis.models.glider.departures` words them
    for the fixture's configuration; written out, so that the fixture loads no model)."""
    step = f"{config['dt']:g} s / {config['horizon']:g} s"
    departures = [
        {"what": "control step / horizon", "paper": "0.2 s / 1 s",
         "ours": f"{step}: the tail steers through the slow yaw dynamics"},
        {"what": "duration", "paper": "not given", "ours": f"{config['duration']:g} s"},
        {"what": "vehicle parameters", "paper": "Zhang & Tan's model (values not given)",
         "ours": "a Grace-class set of assumptions [A]"}]
    uni = {"name": "unicycle", "states": ["x_r", "y_r", "psi"], "inputs": ["u1", "u2"],
           "outputs": ["range", "heading"],
           "units": {"x_r": "m", "y_r": "m", "psi": "rad", "u1": "m/s", "u2": "rad/s"},
           "input_labels": ["u₁ speed (m/s)", "u₂ turn rate (rad/s)"], "notes_key": None,
           "departures": [], "not_given": [], "description": "unicycle (fixture)"}
    fish = {"name": "fish", "states": ["x_r", "y_r", "z_r"], "inputs": ["u1", "u2", "u3"],
            "outputs": ["range", "z_r"], "units": {"u1": "kg", "u2": "m", "u3": "rad"},
            "input_labels": ["u₁ = m₀ (kg)", "u₂ = r_p1 (m)", "u₃ = δ (rad)"],
            "notes_key": "fish_assumptions", "description": "fish (fixture)",
            "departures": departures,
            "not_given": ["target trajectory in fish runs"]}
    return {"unicycle": uni, "fish": fish}


FRONT_METRICS = {"unicycle": ("O1", "O2", "O3"), "fish": ("O1", "O2")}


def _pareto(points):
    return [not any(c <= a and d <= b and (c < a or d < b) for j, (c, d) in enumerate(points)
                    if j != i) for i, (a, b) in enumerate(points)]


def make_sweeps(root, scenarios=(("unicycle", "static"), ("fish", "static")), *,
                alphas=(0.0, 0.25, 0.5, 0.75, 1.0), seeds: int = 3, ranges=(3.0, 7.0),
                noises=(0.1, 0.2), weights=None, seed: int = 0, missing: tuple = (),
                evil: bool = False) -> list:
    """Write one ``sweep.json`` per scenario and metric under ``root``; return their dirs.

    The layout is that of :func:`obsanalysis.study.sweep.run_sweep` (``points`` with means and
    95 % intervals, Pareto flags and objectives, ``best``, ``divergence_map`` over
    alpha x initial range x range noise). Numbers are made up but shaped like a real
    trade-off: tracking error grows and estimation error shrinks as alpha falls, and
    divergence is likelier at large alpha, long range and high noise.

    Parameters
    ----------
    missing : tuple of (metric, alpha)
        Grid points whose runs all failed (``runs`` 0, no means).
    evil : bool
        Put ``<script>alert(1)</script>`` into the first scenario's model name.
    """
    root = Path(root)
    rng = np.random.default_rng(seed)
    w = dict(weights or {"tracking": 1.0, "estimation": 1.0})
    out = []
    for si, (model, target) in enumerate(scenarios):
        label = f"{model} {EVIL}" if (evil and si == 0) else model
        for mi, metric in enumerate(FRONT_METRICS[model]):
            pts = []
            for a in alphas:
                if (metric, a) in missing:
                    pts.append({"alpha": a, "runs": 0, "missing": seeds})
                    continue
                tm = 0.6 + 0.3 * mi + 2.5 * (1 - a) ** 2 + rng.uniform(0, 0.15)
                em = 0.05 + 0.04 * mi + 0.3 * a ** 2 + rng.uniform(0, 0.03)
                pts.append({"alpha": a, "runs": seeds * len(ranges or [None])
                            * len(noises or [None]), "missing": 0,
                            "tracking_mean": tm, "tracking_ci95": [0.9 * tm, 1.1 * tm],
                            "estimation_mean": em, "estimation_ci95": [0.85 * em, 1.15 * em],
                            "divergence_fraction": float(a > 0.7 and metric == "O3") / 3})
            ok = [p for p in pts if p["runs"]]
            for p, f in zip(ok, _pareto([(p["tracking_mean"], p["estimation_mean"])
                                         for p in ok])):
                p["pareto"] = f
                p["objective"] = w["tracking"] * p["tracking_mean"] \
                    + w["estimation"] * p["estimation_mean"]
            dmap = []
            for a in alphas:
                for r in ranges or [None]:
                    for sd in noises or [None]:
                        p = a * (r or 5.0) / 10 * (sd or 0.1) / 0.1 * (1 + mi) / 3
                        frac = float(np.clip(np.round(p * seeds) / seeds, 0, 1))
                        dmap.append({"alpha": a, "initial_range": r, "range_std": sd,
                                     "runs": 0 if (metric, a) in missing else seeds,
                                     "divergence_fraction": None if (metric, a) in missing
                                     else frac})
            d = root / f"{model}_{target}_{metric}"
            d.mkdir(parents=True, exist_ok=True)
            sweep = {"schema_version": SCHEMA_VERSION, "package_version": "0.1.0", "model": label,
                     "target": target, "metric": metric, "seeds": seeds,
                     "alphas": list(alphas), "ranges": list(ranges) if ranges else None,
                     "noises": list(noises) if noises else None, "points": pts,
                     "best": min(ok, key=lambda p: p["objective"]) if ok else None,
                     "weights": w, "divergence_map": dmap,
                     "cache": {"dir": "runs", "hits": 0, "computed": 0, "corrupt": []},
                     "failed": [], "elapsed_s": 1.0,
                     "base_config": {"nees_bound": 13.816, "divergence_window": 10,
                                     "divergence_error": 1.0}}
            (d / "sweep.json").write_text(json.dumps(sweep, indent=1))
            out.append(d)
    return out


DERIVATIONS = {  # a hand-made derivation dict as obsanalysis.symbolic.latex makes them
    "unicycle": {
        "model": "unicycle", "states": ["x_r", "y_r", "psi"], "inputs": ["u1", "u2"],
        "output_names": ["range_sq", "heading"], "order": 3, "generic_rank": 3,
        "full_rank": True, "rank_method": "symbolic",
        "rank_loss_conditions": ["u1"], "rank_loss_explained": ["the speed u1 is zero"],
        "observability_matrix": [["x_r", "y_r", "0"], ["0", "0", "1"]],
        "identities": {"eq12_eq16": {"equation": "C^-1 (12) = C^-1 (16)", "holds": True,
                                     "method": "symbolic", "points": 20,
                                     "max_discrepancy": 1e-51}},
        "parameters": {"v_xta": 0.0, "v_yta": 0.0},
        "cases": [{"case": "moving", "values": {"v_xta": 0.1, "v_yta": 0.0},
                   "generic_rank": 3, "full_rank": True, "rank_method": "exact",
                   "rank_loss_explained": ["no factor is shared by all maximal minors"]},
                  {"case": "u2=0", "values": {"u2": 0.0}, "generic_rank": 3,
                   "full_rank": True, "rank_method": "exact",
                   "rank_loss_explained": ["u1 = 0: the speed is zero"],
                   "det": "u1*x_r*sin(psi) - u1*y_r*cos(psi)", "det_zero_exactly": True}],
        "latex": {"f": r"\begin{bmatrix} u_1\cos\psi \\ u_1\sin\psi \\ u_2 \end{bmatrix}",
                  "h": r"\begin{bmatrix} \tfrac12 (x_r^2 + y_r^2) \\ \psi \end{bmatrix}",
                  "position_block": r"\begin{bmatrix} x_r & y_r \\ v_{xr} & v_{yr} \end{bmatrix}",
                  "rank_loss_conditions": ["u_1 = 0"],
                  "metrics": {"det": r"\det(\mathcal{O}_p) = x_r v_{yr} - y_r v_{xr}",
                              "broken": r"x^"}},  # ziamath cannot typeset this one
    },
}


def table_html(html, tid):
    start = html.index(f'id="{tid}"')
    return html[start:html.index("</table>", start)]


def section_html(html, sid):
    start = html.index(f'<section id="{sid}"')
    return html[start:html.index("</section>", start)]


# the extended report's sweeps: scenarios and the weights of the recommendation
WEIGHTS = {"tracking": 1.0, "estimation": 4.0}
SCENARIOS = (("unicycle", "static"), ("unicycle", "moving"), ("fish", "static"))


def pdf_text(path, pages=None) -> str:
    """The text of a PDF's pages (all, or the indices ``pages``), whitespace collapsed.

    pdfium's text layer (``pypdfium2``), not pypdf's: pypdf re-reads every figure's font
    resources in each form XObject, 7 s for the test report's 30 pages against 0.2 s
    here. pdfium marks a hyphen at a line break with U+FFFE; it is the hyphen.
    """
    import re

    import pypdfium2

    doc = pypdfium2.PdfDocument(str(path))
    try:
        idx = range(len(doc)) if pages is None else pages
        text = " ".join(doc[i].get_textpage().get_text_range() for i in idx)
    finally:
        doc.close()
    return re.sub(r"\s+", " ", text.replace("\ufffe", "-"))
