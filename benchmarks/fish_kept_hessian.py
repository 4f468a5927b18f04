"""Which fish plans a kept Hessian leaves worse than IPOPT's, and why.

``python -m benchmarks.fish_kept_hessian [--metric O1] [--alpha 0.6] [--seed 0]
[--duration 300] [--gap 1e-3] [--json FILE]``

One fish run (static target, the default ``sqp-stages`` solver) with every solve of the
SQP recorded: its inputs, the kept Hessian it started from, whether it kept one and
whether it was redone with a fresh one. Each plan that a kept-Hessian solve accepted is
solved again by IPOPT at 1e-6 from the same start; a plan worse than IPOPT's by more
than ``--gap`` (relative objective) is replayed through the compiled loop, step by step
(a budget of 1, 2, ... steps), and reported with:

- the objective and predicted relative decrease after each step;
- the secant ratio of each step ``s``: ``s'y / s'H s``, with ``y`` the change of the exact
  gradient and ``H`` the kept Hessian (above 1: the kept Hessian is softer than the truth
  along the step; far below 1: stiffer, and its predicted decrease too small);
- the Hessian's diagonal on the inputs of the warm start that sit at a bound, kept against
  fresh (an exact Hessian at the warm start): what :func:`obsanalysis.nmpc.solvers.sqp._pushed`
  reads to move an input off a bound;
- the same solve with a fresh Hessian: its objective and steps.

Also counted: how many kept-Hessian solves start with an input at a bound. It reads the
solver's private arrays (a diagnosis, not an interface). No timing is measured.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def _pushed(x, H, lo, hi) -> np.ndarray:
    """Which inputs of ``x`` the SQP's first step moves off their bound with the Hessian
    ``H`` (:func:`obsanalysis.nmpc.solvers.sqp._pushed` itself, evaluated on numbers)."""
    import casadi as ca

    from obsanalysis.nmpc.solvers.sqp import STAGES_LOOP
    from obsanalysis.nmpc.solvers.sqp import _pushed as pushed

    moved, _ = pushed(ca.DM(x), ca.DM(H), ca.DM(lo), ca.DM(hi), STAGES_LOOP["push"])
    return np.asarray(moved).ravel() != x


def _at_bound(x, lo, hi) -> np.ndarray:
    """The inputs of ``x`` at a bound (of a nonzero range): those :func:`_pushed` moves
    where every curvature is negative."""
    return _pushed(x, -np.eye(len(x)), lo, hi)


def record(metric: str, alpha: float, seed: int, duration: float):
    """The run's SQP solves (inputs, kept Hessian, outcome) and the solver itself."""
    from obsanalysis.nmpc.solvers import sqp as S
    from obsanalysis.runtime.closed_loop import build, resolve, simulate
    from obsanalysis.settings import make_settings

    c = make_settings(model="fish", target="static", metric=metric, alpha=alpha, seed=seed,
                      duration=duration)
    recs, call = [], S.SQPSolver.__call__

    def recorded(self, **kw):
        kept = self._kept and self._age + 1 < self.refresh_every
        H0 = self._in["H0"].copy() if self.reuse else None
        failed = self.stale_failed
        out = call(self, **kw)
        # redone: the kept Hessian was not accepted and the solve ran again with a fresh one
        recs.append({"kw": {k: None if v is None else np.array(v, float) for k, v in kw.items()},
                     "kept": kept, "redone": self.stale_failed > failed, "H0": H0,
                     "ok": self._stats["success"], "iters": self._stats["iter_count"],
                     "x": out["x"].copy()})
        return out

    S.SQPSolver.__call__ = recorded
    try:
        simulate(c)
    finally:
        S.SQPSolver.__call__ = call
    run = resolve(c)
    sq = build(run).nmpc.solver
    while not isinstance(sq, S.SQPSolver):
        sq = sq.sqp
    ipopt = build(run.replace(solver="ipopt", tol=1e-6)).nmpc.ipopt
    return recs, sq, ipopt


def _evaluate(sq, r, x0, fresh: bool, budget: int, lam=True):
    kw, i = r["kw"], sq._in
    for k in ("p", "lbx", "ubx", "lbg", "ubg"):
        i[k][:] = kw[k]
    i["x0"][:] = x0
    i["lam_x0"][:] = kw["lam_x0"] if lam and kw.get("lam_x0") is not None else 0.0
    i["lam_g0"][:] = kw["lam_g0"] if lam and kw.get("lam_g0") is not None else 0.0
    i["H0"][:] = r["H0"]
    i["fresh"][0], i["budget"][0] = float(fresh), float(budget)
    sq._eval()
    o = sq._out
    return o["x"].copy(), float(o["f"][0]), float(o["rel"][0]), o["H"].copy()


def replay(sq, ipopt, r, steps: int = 30) -> dict:
    """The kept-Hessian solve ``r`` step by step, its secant ratios and push diagonals,
    and the same solve with a fresh Hessian."""
    grad = ipopt.get_function("nlp_grad_f")
    n, p = len(r["kw"]["x0"]), r["kw"]["p"]
    H = r["H0"].reshape(n, n, order="F")
    H = (H + H.T) / 2
    xs, trace = [r["kw"]["x0"]], []
    for k in range(1, steps + 1):
        x, f, rel, _ = _evaluate(sq, r, r["kw"]["x0"], False, k)
        s = x - xs[-1]
        y = grad(x, p)[1].full().ravel() - grad(xs[-1], p)[1].full().ravel()
        sHs = float(s @ H @ s)
        trace.append({"f": f, "rel": rel, "step": float(np.linalg.norm(s)),
                      "secant_ratio": float(s @ y) / sHs if sHs else None})
        xs.append(x)
        if rel <= sq.decrease_tol:
            break
    fresh = [_evaluate(sq, r, r["kw"]["x0"], True, k)[1:3] for k in range(1, steps + 1)]
    until = next((k for k, (_f, rel) in enumerate(fresh) if rel <= sq.decrease_tol),
                 len(fresh) - 1)
    lo, hi = r["kw"]["lbx"], r["kw"]["ubx"]
    at = np.flatnonzero(_at_bound(r["kw"]["x0"], lo, hi))
    exact = _evaluate(sq, r, r["kw"]["x0"], True, 1, lam=False)[3].reshape(n, n, order="F")
    x0 = r["kw"]["x0"]
    return {"kept_steps": trace, "fresh_f": fresh[until][0], "fresh_steps": until + 1,
            "start_at_bound": at.tolist(),
            "diag_kept": np.diag(H)[at].round(5).tolist(),
            "diag_fresh": np.diag(exact)[at].round(5).tolist(),
            "pushed_kept": int(_pushed(x0, H, lo, hi).sum()),
            "pushed_fresh": int(_pushed(x0, exact, lo, hi).sum())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--metric", default="O1")
    ap.add_argument("--alpha", type=float, default=0.6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--gap", type=float, default=1e-3)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    from obsanalysis.errors import ObsError

    try:
        recs, sq, ipopt = record(a.metric, a.alpha, a.seed, a.duration)
    except ObsError as e:  # bad settings: one line, as the command line says it
        print(f"fish_kept_hessian: {e}", file=sys.stderr)
        return 2
    f = ipopt.get_function("nlp_f")
    kept = [i for i, r in enumerate(recs) if r["kept"]]
    worse = []
    for i in kept:
        r, kw = recs[i], recs[i]["kw"]
        if not r["ok"] or r["redone"]:  # only plans the kept Hessian itself accepted
            continue
        ref = float(ipopt(x0=kw["x0"], p=kw["p"], lbx=kw["lbx"], ubx=kw["ubx"], lbg=kw["lbg"],
                          ubg=kw["ubg"])["f"])
        gap = (float(f(r["x"], kw["p"])) - ref) / max(abs(ref), 1e-12)
        if gap > a.gap:
            worse.append({"solve": i, "gap": gap, "ipopt_f": ref, **replay(sq, ipopt, r)})
    out = {"run": vars(a), "solves": len(recs), "kept": len(kept),
           "kept_start_at_bound": int(sum(_at_bound(recs[i]["kw"]["x0"], recs[i]["kw"]["lbx"],
                                                    recs[i]["kw"]["ubx"]).any() for i in kept)),
           "worse": worse}
    text = json.dumps(out, indent=1)
    print(text)
    if a.json:
        try:
            with open(a.json, "w", encoding="utf-8") as fh:
                fh.write(text + "\n")
        except OSError as e:
            print(f"fish_kept_hessian: cannot write {a.json}: {e.strerror or e}",
                  file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
