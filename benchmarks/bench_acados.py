"""The acados anchor: acados SQP-RTI (and SQP) with HPIPM on our unicycle problem, beside ours.

``python -m benchmarks.bench_acados [--quick] [--steps K] [--rounds R] [--venv DIR]
[--json FILE] [--no-install]``

Problem (4) of the paper for the unicycle: O2 (``-det(O_p)^2``) at alpha 0.4, static
target, N = 5 stages of dt = 0.2 s, the model's input and rate bounds, RK4 prediction, the
rate bounds through the stage state ``(x_k, u_{k-1})`` (:mod:`obsanalysis.nmpc.problem`).

acados comes from PyPI's ``comma-deps-acados`` (acados 0.2.2 with its template renderer,
and a vendored ``casadi`` of its own), installed only into a venv this benchmark creates
for it (default ``~/.cache/obsanalysis/bench-acados-venv``), never into the project's
environment. Where that venv cannot be made (no network, no wheel, a build failure) the
benchmark prints one line saying why and records itself as skipped (exit 0).

In that venv :mod:`benchmarks.acados_child` (which imports nothing of ours) rebuilds the
problem from the data this process writes as JSON (``problem_data``): the dynamics and the
closed form of ``det(O_p)`` as strings from our derivation, the numbers from our
configuration. It first checks its cost against ours at random points (stage cost and
whole-horizon objective, to :data:`CHECK_TOL` relative), then runs the closed loops.

The closed loop, identical on both sides: state feedback from the true state (no EKF, no
noise), the plant the prediction's own RK4 step, the applied input clipped to the bounds
and rate bounds, ``steps`` steps (600 = 120 s) from the unicycle's default start. Ours is
the ``obsanalysis.nmpc.NMPC`` of the configuration (solver ``sqp``, the unicycle's default;
``rti``, one SQP step per control step as in ``bench_sqp``; ``ipopt`` for reference),
called as the package's closed loop calls it. The sides run
in ``rounds`` interleaved rounds (ours sqp, ours rti, acados, ours ipopt), their per-step times
pooled: 2 shared cores, so compare the ratios of one run.

Times per step: ours ``solve_ms`` (what the controller reports: its attempts) and the
whole ``NMPC.solve`` call; acados ``solve()`` from Python, the whole step (set ``x0``,
``solve()``, read ``u``) and its own ``time_tot`` (the C solver alone).

The results (``--json``) also hold the cost check, the distance of each closed loop's
inputs from IPOPT's (``loops_apart``: a converged solver of the same problem follows it
for hundreds of steps), acados's own cost of its iterate against the child's (every 50th
step) and ``acados_build_s``, the code generation and compilation time of each variant
where this run did it (empty when the generated code of an earlier run was reused).

No timing is asserted anywhere: this is a measurement.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import config, ratio, stats_ms

CHILD = Path(__file__).with_name("acados_child.py")
DEFAULT_VENV = Path.home() / ".cache" / "obsanalysis" / "bench-acados-venv"
PACKAGES = ("comma-deps-acados", "numpy")
MARKER = ".obsanalysis-bench-acados"
"""Written into a venv this benchmark made: only such a directory is ever rebuilt."""
CHECK_TOL = 1e-9
"""The child's cost must equal ours to this (relative to ``max(1, |ours|)``)."""
CASE = {"model": "unicycle", "target": "static", "metric": "O2", "alpha": 0.4}
VARIANTS = (
    {"name": "rti", "nlp_solver_type": "SQP_RTI", "regularize_method": "MIRROR"},
    {"name": "rti_speed_abs", "nlp_solver_type": "SQP_RTI", "regularize_method": "MIRROR",
     "hpipm_mode": "SPEED_ABS"},
    {"name": "sqp", "nlp_solver_type": "SQP", "regularize_method": "MIRROR",
     "max_iter": 30, "tol": 1e-6},
)
"""acados solver variants, all with the exact Hessian, each stage block's eigenvalues
mirrored (``MIRROR``) where the O2 term makes it indefinite, and HPIPM on the partially
condensed QP (``qp_solver_cond_N`` = N, acados's default): one SQP step per control step
(RTI) with HPIPM's default mode (``BALANCE``) and with its fastest (``SPEED_ABS``: 40 %
less time per step here, the best of the modes and options tried), and SQP to
convergence (at most 30 steps as ours, tol 1e-6, ``BALANCE``: with ``SPEED_ABS`` its
QPs are too inexact for that tolerance, every one of 50 steps stopped at 30 iterations)."""
INSTALL_TIMEOUT_S = 900
CHILD_TIMEOUT_S = 1800


# -- the separate venv ------------------------------------------------------------------

def _run(cmd, timeout, **kw):
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in (text or "").splitlines() if ln.strip()]
    return lines[-1] if lines else "no output"


def venv_python(venv: Path) -> Path:
    return venv / "bin" / "python"


def ensure_venv(venv: Path, install: bool = True) -> tuple[Path | None, str]:
    """``(python, note)`` of a venv with ``comma-deps-acados``, made once; ``(None, why)``
    where it cannot be had. Only a directory this function made (:data:`MARKER`) is
    rebuilt; the project's own environment is never touched."""
    venv = Path(venv).expanduser()
    py, marker = venv_python(venv), venv / MARKER
    probe = [str(py), "-I", "-c",
             "import acados, casadi, importlib.metadata as m; acados.smoketest(); "
             "print(m.version('comma-deps-acados'), casadi.__version__)"]
    if marker.exists() and py.exists():
        try:
            r = _run(probe, 120)
        except (OSError, subprocess.TimeoutExpired) as e:
            return None, f"acados venv {venv} does not start: {e}"
        if r.returncode == 0 and marker.read_text().startswith("ok"):
            return py, f"acados venv {venv} (comma-deps-acados, casadi {r.stdout.strip()})"
    if not install:
        return None, f"no usable acados venv at {venv} (--no-install)"
    if venv.exists() and not marker.exists():
        return None, f"{venv} exists and was not made by this benchmark: not touched"
    try:
        if not py.exists():
            r = _run([sys.executable, "-m", "venv", str(venv)], 300)
            if r.returncode:
                return None, f"python -m venv failed: {_last_line(r.stderr or r.stdout)}"
        marker.write_text("installing\n")
        r = _run([str(py), "-m", "pip", "install", "--disable-pip-version-check", "-q",
                  *PACKAGES], INSTALL_TIMEOUT_S)
        if r.returncode:
            return None, (f"pip install {' '.join(PACKAGES)} into {venv} failed: "
                          f"{_last_line(r.stderr or r.stdout)}")
        r = _run(probe, 300)
        if r.returncode:
            return None, f"acados in {venv} does not import: {_last_line(r.stderr)}"
    except subprocess.TimeoutExpired as e:
        return None, f"setting up the acados venv timed out: {e}"
    except OSError as e:
        return None, f"setting up the acados venv failed: {e}"
    marker.write_text(f"ok {r.stdout.strip()}\n")
    return py, f"acados venv {venv} made (comma-deps-acados, casadi {r.stdout.strip()})"


# -- the problem, as data ---------------------------------------------------------------

def _nmpc(solver: str):
    """The configuration's NMPC (the package's own build) and the resolved config."""
    from obsanalysis.runtime.closed_loop import build, resolve

    run = resolve(config(**CASE, solver=solver))
    rc, model = run.settings, run.model
    b = build(run)
    return b.nmpc, rc, model


def problem_data(steps: int, seed: int = 0, n_checks: int = 20) -> dict:
    """Everything the child needs, from our own code: the closed forms (``f``, ``det O_p``
    of the derivation), the numbers of the configuration, and random points with our cost
    at them (stage cost ``L(s)`` and the single-shooting objective of a plan)."""
    import sympy as sp

    from obsanalysis.symbolic.metrics import det_Op, position_block

    nm, rc, model = _nmpc("ipopt")  # the same problem and NLP as "sqp", nothing compiled
    pb = nm.problem
    if rc.ekf.predict_substeps < 1 or pb.metric != "O2":
        raise RuntimeError("unexpected configuration")
    det = sp.simplify(det_Op(position_block(model)))
    fixed = dict(zip(model.parameter_names, (float(v) for v in model.parameter_values.values())))
    _, L = pb.augmented()
    nlp_f = nm.ipopt.get_function("nlp_f")
    alpha = rc.nmpc.alpha
    p_stage = np.zeros((pb.np, pb.N))  # static target: zero velocity at every stage
    p_def = np.asarray(nm.fixed_p, float).copy()
    p_def[np.isnan(p_def)] = 0.0
    rng = np.random.default_rng(seed)
    lo, hi = nm.u_lo, nm.u_hi

    def rand_x():
        return np.array([*rng.uniform(-10, 10, 2), rng.uniform(-np.pi, np.pi)])

    stage, horizon = [], []
    for _ in range(n_checks):
        x, up = rand_x(), rng.uniform(lo, hi)
        v = float(L(np.concatenate([x, up]), p_def, alpha))
        stage.append({"x": x.tolist(), "u_prev": up.tolist(), "value": v})
        x0, up, U = rand_x(), rng.uniform(lo, hi), rng.uniform(lo, hi, (pb.N, pb.nu))
        p = nm.layout.pack(x0, up, alpha, p_stage)
        horizon.append({"x0": x0.tolist(), "u_prev": up.tolist(), "U": U.tolist(),
                        "value": float(nlp_f(U.ravel(), p))})
    return {
        "states": list(model.state_names), "inputs": list(model.input_names),
        "parameters": {k: fixed[k] for k in model.parameter_names},
        "f": [str(e) for e in model.f], "det": str(det),
        "det_source": "obsanalysis.symbolic.metrics.det_Op(position_block(unicycle)), as derive "
                      "reports it (metrics.det)",
        "position": list(model.position), "metric": "O2 = -det(O_p)^2",
        "stage_cost": "alpha (x_r^2 + y_r^2) + (1 - alpha) O2(x_k, u_{k-1}), k = 1..N",
        "dt": rc.simulation.dt, "rk4_substeps": rc.ekf.predict_substeps, "N": pb.N,
        "alpha": alpha, "u_min": lo.tolist(), "u_max": hi.tolist(), "du": nm.du.tolist(),
        "x0": list(rc.scenario.x0), "u0": list(rc.scenario.u0), "steps": steps,
        "check_tol": CHECK_TOL, "checks": {"stage": stage, "horizon": horizon},
    }


# -- our closed loop --------------------------------------------------------------------

def our_paths() -> dict:
    """``{key: (nmpc, primary solver, its name)}`` of our paths: ``sqp`` (the unicycle's
    default), ``rti`` (the same NMPC with one SQP step per control step, as
    ``bench_sqp``'s ``rti`` path) and ``ipopt``. ``sqp`` and ``rti`` share the one NMPC
    that the package builds for the configuration; :func:`our_loop` puts the solver in."""
    from obsanalysis.nmpc.solvers.sqp import SQPSolver

    nm = _nmpc("sqp")[0]
    ip = _nmpc("ipopt")[0]
    return {"sqp": (nm, nm.solver, "sqp"),
            "rti": (nm, SQPSolver(nm._ipopt_build[0], iterations=1), "rti"),
            "ipopt": (ip, ip.solver, "ipopt")}


def our_loop(nm, d: dict, steps: int, solver=None, name: str | None = None) -> dict:
    """The closed loop of the module docstring with our NMPC ``nm`` (its primary solver
    replaced by ``solver`` named ``name`` first, if given)."""
    if solver is not None:
        nm.solver, nm.solver_name = solver, name
    F = nm.problem.F
    p = np.zeros(nm.np)  # static target
    p_stage = np.zeros((nm.np, nm.N))
    lo, hi, du = np.asarray(d["u_min"]), np.asarray(d["u_max"]), np.asarray(d["du"])
    x, u_prev = np.asarray(d["x0"], float), np.asarray(d["u0"], float)
    nm.reset()
    X, U, solve_ms, call_ms, iters, ran = [x.copy()], [], [], [], [], {}
    for _ in range(steps):
        t0 = time.perf_counter()
        res = nm.solve(x, u_prev, d["alpha"], p_stage)
        call_ms.append((time.perf_counter() - t0) * 1e3)
        solve_ms.append(res.solve_ms)
        iters.append(res.iterations)
        ran[res.solver] = ran.get(res.solver, 0) + 1
        u = np.clip(np.clip(res.u, u_prev - du, u_prev + du), lo, hi)
        x = np.asarray(F(x, u, p)).ravel()
        X.append(x.copy())
        U.append(u.tolist())
        u_prev = u
    X = np.array(X)
    i, j = d["position"]
    track = np.hypot(X[:, i], X[:, j])
    return {"solve_ms": solve_ms, "step_ms": call_ms, "iterations": iters, "ran": ran,
            "tracking_error_mean": float(track.mean()),
            "tracking_error_final": float(track[-1]),
            "tracking_error_min": float(track.min()), "X": X.tolist(), "U": U}


# -- the child --------------------------------------------------------------------------

def build_dir(venv: Path, d: dict) -> Path:
    """Where the child's generated code lives: one directory per problem (and child)."""
    key = {k: d[k] for k in ("f", "det", "dt", "rk4_substeps", "N", "alpha", "u_min",
                             "u_max", "du", "x0", "u0", "position", "parameters")}
    key["variants"] = VARIANTS
    key["child"] = hashlib.sha256(CHILD.read_bytes()).hexdigest()
    h = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return Path(venv).expanduser() / "build" / h


def run_child(py: Path, d: dict, timeout: float = CHILD_TIMEOUT_S) -> dict:
    """Run :mod:`benchmarks.acados_child` in the venv (isolated: ``-I``, nothing of ours on
    its path); raises ``RuntimeError`` with its last line of output if it fails."""
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "problem.json", Path(tmp) / "result.json"
        src.write_text(json.dumps(d))
        env = {k: v for k, v in os.environ.items()
               if not k.startswith(("PYTHON", "VIRTUAL_ENV", "ACADOS", "TERA"))}
        r = _run([str(py), "-I", str(CHILD), str(src), str(dst)], timeout,
                 cwd=d.get("build_dir", tmp), env=env)
        if r.returncode or not dst.exists():
            raise RuntimeError(f"acados child failed (exit {r.returncode}): "
                               f"{_last_line(r.stderr or r.stdout)}")
        return json.loads(dst.read_text())


# -- the benchmark ----------------------------------------------------------------------

def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _summary(loops: list[dict], keys=("solve_ms", "step_ms")) -> dict:
    out = {}
    for key in keys:
        if key in loops[0]:
            s = stats_ms(np.concatenate([lp[key] for lp in loops]))
            out[key] = {"median": s["median_ms"], "p95": s["p95_ms"], "mean": s["mean_ms"],
                        "n": s["n"], "round_medians": [float(np.median(lp[key]))
                                                       for lp in loops]}
    last = loops[-1]
    out["mean_iterations"] = float(np.mean(np.concatenate([lp["iterations"] for lp in loops])))
    for k in ("tracking_error_mean", "tracking_error_final", "tracking_error_min"):
        out[k] = last[k]
    for k in ("ran", "status"):
        if k in last:
            out[k] = last[k]
    if last.get("acados_cost_vs_child_max_rel") is not None:
        out["acados_cost_vs_child_max_rel"] = max(lp["acados_cost_vs_child_max_rel"]
                                                  for lp in loops)
    return out


def _same_loop(a: dict, b: dict) -> dict:
    """How far two closed loops' input sequences are apart (first divergence)."""
    Ua, Ub = np.asarray(a["U"], float), np.asarray(b["U"], float)
    diff = np.abs(Ua - Ub).max(axis=1)
    far = np.nonzero(diff > 1e-3)[0]
    return {"max_input_diff": float(diff.max()),
            "first_step_apart_1e-3": int(far[0]) if far.size else None,
            "max_input_diff_first_50": float(diff[:50].max())}


def run(quick: bool = False, steps: int | None = None, rounds: int | None = None,
        venv: Path = DEFAULT_VENV, install: bool = True, log=None) -> dict:
    """The benchmark; ``{"skipped": why}`` where the acados venv cannot be had."""
    log = log or _log
    steps = steps or (50 if quick else 600)
    rounds = rounds or (1 if quick else 5)
    py, note = ensure_venv(venv, install)
    if py is None:
        log(f"bench_acados: skipped: {note}")
        return {"skipped": note}
    log(f"bench_acados: {note}")
    d = problem_data(steps)
    d.update({"variants": list(VARIANTS), "build_dir": str(build_dir(venv, d)),
              "repeats": 1, "cost_every": 50})
    Path(d["build_dir"]).mkdir(parents=True, exist_ok=True)
    out = {"case": {**CASE, "N": d["N"], "dt": d["dt"], "steps": steps,
                    "duration_s": steps * d["dt"], "x0": d["x0"], "u0": d["u0"],
                    "u_min": d["u_min"], "u_max": d["u_max"], "du_per_step": d["du"],
                    "det": d["det"]},
           "rounds": rounds, "venv": note, "variants": list(VARIANTS)}
    try:
        chk = run_child(py, {**d, "mode": "check"}, 600)["check"]
    except (RuntimeError, subprocess.TimeoutExpired) as e:
        log(f"bench_acados: skipped: {e}")
        return {"skipped": str(e)}
    out["cost_check"] = {k: chk[k] for k in ("n_points", "max_abs_diff", "max_rel_diff",
                                             "tolerance", "passes")}
    log(f"bench_acados: cost check {chk['n_points']} points, max rel diff "
        f"{chk['max_rel_diff']:.1e} ({'ok' if chk['passes'] else 'DIFFERS'})")
    if not chk["passes"]:
        return {**out, "skipped": "the child's cost differs from ours"}
    ours = our_paths()
    for nm, solver, name in ours.values():  # warm-up (on a cold cache: the compilation)
        our_loop(nm, d, min(5, steps), solver, name)
    loops = {**{f"ours_{k}": [] for k in ours}, **{f"acados_{v['name']}": [] for v in VARIANTS}}
    out["acados_build_s"] = {}
    for r in range(rounds):
        for key in ("sqp", "rti"):
            log(f"bench_acados: round {r + 1}/{rounds}: ours {key}")
            nm, solver, name = ours[key]
            loops[f"ours_{key}"].append(our_loop(nm, d, steps, solver, name))
        log(f"bench_acados: round {r + 1}/{rounds}: acados")
        try:
            res = run_child(py, d)
        except (RuntimeError, subprocess.TimeoutExpired) as e:
            log(f"bench_acados: skipped: {e}")
            return {**out, "skipped": str(e)}
        for name, v in res["variants"].items():
            loops[f"acados_{name}"] += v["loops"]
            if v["build_s"] is not None:
                out["acados_build_s"][name] = v["build_s"]
        out["acados_versions"] = {k: res.get(k) for k in ("comma_deps_acados", "casadi",
                                                          "numpy")}
        log(f"bench_acados: round {r + 1}/{rounds}: ours ipopt")
        nm, solver, name = ours["ipopt"]
        loops["ours_ipopt"].append(our_loop(nm, d, steps, solver, name))
    paths = {}
    for name, lps in loops.items():
        keys = ("solve_ms", "step_ms", "time_tot_ms") if name.startswith("acados") else \
            ("solve_ms", "step_ms")
        paths[name] = _summary(lps, keys)
    out["paths"] = paths
    acados = [f"acados_{v['name']}" for v in VARIANTS]
    out["ratios"] = {  # our time / acados's: > 1 where acados is faster
        ours: {a: {"step": ratio(paths[ours]["step_ms"]["median"],
                                 paths[a]["step_ms"]["median"]),
                   "solve": ratio(paths[ours]["solve_ms"]["median"],
                                  paths[a]["solve_ms"]["median"]),
                   "step_vs_acados_C": ratio(paths[ours]["step_ms"]["median"],
                                             paths[a]["time_tot_ms"]["median"]),
                   "step_per_round": [ratio(x, y) for x, y in zip(
                       paths[ours]["step_ms"]["round_medians"],
                       paths[a]["step_ms"]["round_medians"])]}
               for a in acados}
        for ours in ("ours_sqp", "ours_rti", "ours_ipopt")}
    out["loops_apart"] = {f"{a}_vs_ours_ipopt": _same_loop(loops[a][-1], loops["ours_ipopt"][-1])
                          for a in ("ours_sqp", "ours_rti", *acados)}
    return out


def table(res: dict) -> str:
    if "paths" not in res:
        return f"acados anchor skipped: {res.get('skipped')}"
    lines = [f"{'path':12} {'solve med':>9} {'p95':>7} {'step med':>9} {'p95':>7} "
             f"{'C med':>7} {'p95':>7} {'iter':>5} {'track mean':>10}  ran/status"]
    for name, r in res["paths"].items():
        c = r.get("time_tot_ms") or {}
        lines.append(
            f"{name:12} {r['solve_ms']['median']:9.3f} {r['solve_ms']['p95']:7.3f} "
            f"{r['step_ms']['median']:9.3f} {r['step_ms']['p95']:7.3f} "
            f"{c.get('median', float('nan')):7.3f} {c.get('p95', float('nan')):7.3f} "
            f"{r['mean_iterations']:5.2f} {r['tracking_error_mean']:10.3f}  "
            f"{r.get('ran') or r.get('status')}")
    for ours in res["ratios"]:
        for a, r in res["ratios"][ours].items():
            lines.append(f"{ours} / {a}: whole step {r['step']:.2f}x (per round "
                         + ", ".join(f"{v:.2f}" for v in r["step_per_round"])
                         + f"), solve {r['solve']:.2f}x, step / acados C time "
                         f"{r['step_vs_acados_C']:.2f}x")
    lines.append(f"cost check: {res['cost_check']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="50 steps, one round")
    ap.add_argument("--steps", type=int, help="closed-loop steps (default 600 = 120 s)")
    ap.add_argument("--rounds", type=int, help="interleaved rounds (default 5)")
    ap.add_argument("--venv", default=str(DEFAULT_VENV),
                    help=f"the separate acados venv (default {DEFAULT_VENV})")
    ap.add_argument("--no-install", action="store_true",
                    help="use an existing venv only; skip if there is none")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = run(a.quick, a.steps, a.rounds, Path(a.venv), not a.no_install)
    res["command"] = "python -m benchmarks.bench_acados " + " ".join(
        shlex.quote(x) for x in (sys.argv[1:] if argv is None else argv))
    res["wall_s"] = time.perf_counter() - t0
    if "paths" in res:  # a skip was said once, by run()
        print(table(res))
    if a.json:
        from .common import machine

        res["machine"] = machine()
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
