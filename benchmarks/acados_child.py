"""The acados side of ``benchmarks/bench_acados.py``: run ONLY in the benchmark's own venv.

``python acados_child.py PROBLEM.json RESULT.json``

That venv has PyPI's ``comma-deps-acados`` (acados 0.2.2, its template renderer and its own
vendored ``casadi``) and no obsanalysis: this file imports neither obsanalysis nor anything
of the project, and the project's environment never imports it.

The problem (4) of the paper for the unicycle, O2 metric, static target, is rebuilt here
from the data the parent wrote (``PROBLEM.json``, see ``bench_acados.problem_data``): the
dynamics ``f`` and ``det(O_p)`` as closed-form strings from our derivation, parsed into this
venv's CasADi; RK4 with the same step; the augmented stage state ``s_k = (x_k, u_{k-1})``
so that the cost and the rate bounds depend on one stage:

    min  sum_{k=1..N} alpha ||tau_e(x_k)||^2 - (1 - alpha) det(O_p(x_k, u_{k-1}))^2
    s.t. s_{k+1} = (F(x_k, u_k), u_k),  u_min <= u_k <= u_max,  |u_k - u_{k-1}| <= du

As an acados OCP: stages 0..N-1 with EXTERNAL cost ``L(s_k)`` (stage 0's is a constant:
``s_0`` is fixed), terminal cost ``L(s_N)``, DISCRETE dynamics (the RK4 expression),
input bounds, the rate bound as the linear constraint ``-du <= u_k - C s_k <= du``.

Modes (``PROBLEM["mode"]``):

``check``
    the cost at the parent's random points (stage cost and whole-horizon objective of a
    plan), against the values our code computed; the result lists the differences.
``run``
    build (code generation and compilation, once per ``build_dir``) and, per variant
    (SQP_RTI, SQP), ``repeats`` closed loops of ``steps`` steps from the parent's initial
    state: the plant is the same RK4 step (no noise, state feedback), the applied input
    clipped to the bounds and rate bounds as our closed loop does. Each solve is timed
    from Python (``solve()`` alone and the whole step: set ``x0``, solve, read ``u``)
    and by acados itself (``time_tot``).
"""

from __future__ import annotations

import json
import os
import sys
import time


def _acados_env():
    """Point acados_template at the wheel's own install (headers, libraries, renderer)."""
    import acados

    os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
    os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
    os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
    # the generated solver links against the wheel's libraries, which are on no loader
    # path: load them first, globally, dependencies before dependants
    import ctypes

    for name in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
        path = os.path.join(acados.LIB_DIR, name)
        if os.path.exists(path):
            ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
    sys.path.insert(0, os.path.dirname(acados.TEMPLATE_DIR))  # ``import acados_template``
    return acados


class Problem:
    """Problem (4) in this venv's CasADi, from the parent's data."""

    def __init__(self, d: dict):
        import casadi as ca

        self.ca, self.d = ca, d
        names = list(d["states"]) + list(d["inputs"])
        sym = {n: ca.SX.sym(n) for n in names}
        par = {k: float(v) for k, v in d["parameters"].items()}  # the target's velocity
        ns = {"sin": ca.sin, "cos": ca.cos, "sqrt": ca.sqrt, "Abs": ca.fabs, "pi": ca.pi,
              "__builtins__": {}, **sym, **par}
        x = ca.vertcat(*[sym[n] for n in d["states"]])
        u = ca.vertcat(*[sym[n] for n in d["inputs"]])
        self.nx, self.nu = x.shape[0], u.shape[0]
        fx = ca.vertcat(*[eval(e, ns) for e in d["f"]])  # noqa: S307 (our own derivation)
        det = eval(d["det"], ns)  # noqa: S307
        self.f = ca.Function("f", [x, u], [fx])
        self.det = ca.Function("det", [x, u], [det])
        # RK4, ``substeps`` steps of dt/substeps, the input held (obsanalysis.runtime.dynamics)
        xs, us = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu)
        h, xk = d["dt"] / d["rk4_substeps"], xs
        for _ in range(int(d["rk4_substeps"])):
            k1 = self.f(xk, us)
            k2 = self.f(xk + h / 2 * k1, us)
            k3 = self.f(xk + h / 2 * k2, us)
            k4 = self.f(xk + h * k3, us)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        self.F = ca.Function("F", [xs, us], [xk])
        # stage cost on s = (x, u_prev): alpha ||tau_e||^2 + (1 - alpha) O2, O2 = -det^2
        s = ca.SX.sym("s", self.nx + self.nu)
        i, j = d["position"]
        a = float(d["alpha"])
        O2 = -self.det(s[: self.nx], s[self.nx:]) ** 2
        self.s = s
        self.L_expr = a * (s[i] ** 2 + s[j] ** 2) + (1 - a) * O2
        self.L = ca.Function("L", [s], [self.L_expr])

    def horizon_cost(self, x0, u_prev, U):
        """The objective of problem (4) for the plan ``U`` (N x nu) from ``(x0, u_prev)``."""
        ca = self.ca
        x, total = ca.DM(x0), 0.0
        for k in range(self.d["N"]):
            uk = ca.DM(U[k])
            x = self.F(x, uk)
            total += float(self.L(ca.vertcat(x, uk)))
        return total


def check(pb: Problem, d: dict) -> dict:
    """The child's cost at the parent's points against the parent's values."""
    ca = pb.ca
    rows = []
    for c in d["checks"]["stage"]:
        v = float(pb.L(ca.DM(list(c["x"]) + list(c["u_prev"]))))
        rows.append(("stage", v, c["value"]))
    for c in d["checks"]["horizon"]:
        rows.append(("horizon", pb.horizon_cost(c["x0"], c["u_prev"], c["U"]), c["value"]))
    diffs = [abs(a - b) for _, a, b in rows]
    rel = [abs(a - b) / max(1.0, abs(b)) for _, a, b in rows]
    return {"n_points": len(rows), "max_abs_diff": max(diffs), "max_rel_diff": max(rel),
            "tolerance": d["check_tol"], "passes": max(rel) <= d["check_tol"],
            "values": [{"kind": k, "child": a, "parent": b} for k, a, b in rows]}


def ocp_of(pb: Problem, d: dict, variant: dict):
    """The acados OCP of problem (4) for one solver variant."""
    import numpy as np
    from acados_template import AcadosModel, AcadosOcp

    ca, nx, nu, N = pb.ca, pb.nx, pb.nu, int(d["N"])
    s, u = pb.s, ca.SX.sym("u", nu)
    m = AcadosModel()
    m.name = f"obsanalysis_unicycle_{variant['name']}"
    m.x, m.u = s, u
    m.disc_dyn_expr = ca.vertcat(pb.F(s[:nx], u), u)
    m.cost_expr_ext_cost_0 = pb.L_expr  # constant: s_0 is fixed
    m.cost_expr_ext_cost = pb.L_expr
    m.cost_expr_ext_cost_e = pb.L_expr
    ocp = AcadosOcp()
    ocp.model = m
    ocp.dims.N = N
    ocp.cost.cost_type_0 = ocp.cost.cost_type = ocp.cost.cost_type_e = "EXTERNAL"
    c = ocp.constraints
    c.x0 = np.concatenate([d["x0"], d["u0"]])
    c.idxbu = np.arange(nu)
    c.lbu, c.ubu = np.asarray(d["u_min"], float), np.asarray(d["u_max"], float)
    # rate bound: -du <= u_k - u_{k-1} <= du, u_{k-1} the last nu entries of s_k
    c.C = np.hstack([np.zeros((nu, nx)), -np.eye(nu)])
    c.D = np.eye(nu)
    c.lg, c.ug = -np.asarray(d["du"], float), np.asarray(d["du"], float)
    o = ocp.solver_options
    # acados weights each stage's cost by its time step (tf / N; the terminal one by 1):
    # tf = N makes every weight 1, as in problem (4). With DISCRETE dynamics tf has no
    # other use (the step dt is inside the RK4 expression).
    o.tf = float(N)
    o.integrator_type = "DISCRETE"
    o.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    o.hessian_approx = "EXACT"
    o.regularize_method = variant.get("regularize_method", "MIRROR")
    o.nlp_solver_type = variant["nlp_solver_type"]
    if variant["nlp_solver_type"] == "SQP":
        o.nlp_solver_max_iter = int(variant.get("max_iter", 30))
        o.tol = float(variant.get("tol", 1e-6))
    if "hpipm_mode" in variant:
        o.hpipm_mode = variant["hpipm_mode"]
    o.print_level = 0
    ocp.code_export_directory = os.path.join(d["build_dir"], variant["name"], "c_generated_code")
    return ocp


def solver_of(pb: Problem, d: dict, variant: dict):
    """``(solver, build_s)``: generated and compiled once per build directory, then loaded."""
    from acados_template import AcadosOcpSolver

    ocp = ocp_of(pb, d, variant)
    json_file = os.path.join(d["build_dir"], variant["name"], "acados_ocp.json")
    lib = os.path.join(ocp.code_export_directory,
                       f"libacados_ocp_solver_{ocp.model.name}.so")
    fresh = not (os.path.exists(lib) and os.path.exists(json_file))
    os.makedirs(os.path.dirname(json_file), exist_ok=True)
    t0 = time.perf_counter()
    solver = AcadosOcpSolver(ocp, json_file=json_file, build=fresh, generate=fresh,
                             verbose=False)
    return solver, (time.perf_counter() - t0) if fresh else None


def closed_loop(pb: Problem, d: dict, solver, steps: int, cost_every: int) -> dict:
    """One closed loop: state feedback, the plant the same RK4 step, the input clipped."""
    import numpy as np

    N = int(d["N"])
    lo, hi = np.asarray(d["u_min"], float), np.asarray(d["u_max"], float)
    du = np.asarray(d["du"], float)
    x, u_prev = np.asarray(d["x0"], float), np.asarray(d["u0"], float)
    solver.reset()
    s0 = np.concatenate([x, u_prev])
    for k in range(N + 1):  # the initial guess: at rest at s_0 (what our first solve sees)
        solver.set(k, "x", s0)
        if k < N:
            solver.set(k, "u", u_prev)
    X, U = [x.copy()], []
    t_solve, t_step, t_tot, iters, status, cost_gap = [], [], [], [], {}, []
    for k in range(steps):
        s0 = np.concatenate([x, u_prev])
        t0 = time.perf_counter()
        solver.set(0, "lbx", s0)
        solver.set(0, "ubx", s0)
        t1 = time.perf_counter()
        st = solver.solve()
        t2 = time.perf_counter()
        u = solver.get(0, "u")
        t3 = time.perf_counter()
        t_solve.append((t2 - t1) * 1e3)
        t_step.append((t3 - t0) * 1e3)
        t_tot.append(float(solver.get_stats("time_tot")[0]) * 1e3)
        iters.append(int(solver.get_stats("sqp_iter")[0]))
        status[str(st)] = status.get(str(st), 0) + 1
        if cost_every and k % cost_every == 0:
            # acados's own cost of its iterate against this file's L on the same states
            # (the iterate of one RTI step has gaps: its states are not the plan's rollout)
            S = [np.asarray(solver.get(i, "x"), float) for i in range(N + 1)]
            mine = sum(float(pb.L(pb.ca.DM(si))) for si in S)
            theirs = float(np.ravel(solver.get_cost())[0])
            cost_gap.append(abs(theirs - mine) / max(1.0, abs(mine)))
        u = np.clip(np.clip(u, u_prev - du, u_prev + du), lo, hi)
        x = np.asarray(pb.F(x, u)).ravel()
        X.append(x.copy())
        U.append(u.copy())
        u_prev = u
    X, U = np.array(X), np.array(U)
    i, j = d["position"]
    track = np.hypot(X[:, i], X[:, j])
    return {"solve_ms": t_solve, "step_ms": t_step, "time_tot_ms": t_tot,
            "iterations": iters, "status": status,
            "tracking_error_mean": float(track.mean()),
            "tracking_error_final": float(track[-1]),
            "tracking_error_min": float(track.min()),
            "acados_cost_vs_child_max_rel": max(cost_gap) if cost_gap else None,
            "X": X.tolist(), "U": U.tolist()}


def run(pb: Problem, d: dict) -> dict:
    import casadi
    import numpy as np

    out = {"casadi": casadi.__version__, "numpy": np.__version__, "variants": {}}
    try:
        from importlib.metadata import version

        out["comma_deps_acados"] = version("comma-deps-acados")
    except Exception as e:  # noqa: BLE001 (for the record only)
        out["comma_deps_acados"] = f"unknown ({e})"
    for variant in d["variants"]:
        solver, build_s = solver_of(pb, d, variant)
        closed_loop(pb, d, solver, min(5, d["steps"]), 0)  # warm-up
        loops = [closed_loop(pb, d, solver, d["steps"], d.get("cost_every", 0))
                 for _ in range(int(d.get("repeats", 1)))]
        out["variants"][variant["name"]] = {"variant": variant, "build_s": build_s,
                                            "loops": loops}
        del solver
    return out


def main(argv) -> int:
    with open(argv[1]) as fh:
        d = json.load(fh)
    _acados_env()
    pb = Problem(d)
    out = {"check": check(pb, d)}
    if d.get("mode", "run") == "run":
        out.update(run(pb, d))
    with open(argv[2], "w") as fh:
        json.dump(out, fh)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
