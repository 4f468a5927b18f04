"""Another estimator on the measurements of a recorded run: the path held, the filter changed.

A closed loop driven by the EKF records everything its filter saw (``trajectory.npz``):
the fused measurements ``y_k``, the states it took as measured ``x_o,k`` (the entries
``x_est[k, other]``), the applied inputs ``u_k`` and the true states. :func:`replay`
feeds those, step by step and in the loop's order (update with ``y_k``, predict with
``u_k`` and the target's mean velocity), to an estimator of another kind, starting from
the same initial estimate (the seed's draw). The path does not change, only the filter:
if the EKF diverged on a path where the UKF or the MHE on the same measurements stays
consistent, the divergence is the EKF's; if they all diverge, it is the path's.
"""

from __future__ import annotations

import time

import numpy as np

from .closed_loop import Run, _consistency, _divergence, _timing, build
from .ekf import nees
from .estimator import describe, estimator_functions, make_estimator
from .scenarios import Target
from .sensors import wrap_angle


def replay(run: Run, arrays: dict, estimator) -> dict:
    """Run the estimator of ``estimator`` (an
    :class:`~obsanalysis.settings.EstimatorSettings`) on the measurements of ``arrays``
    (a run of ``run``'s settings, as :func:`obsanalysis.runtime.closed_loop.simulate`
    returns or ``trajectory.npz`` holds).

    Returns ``{"summary": {...}, "x_est", "P", "est_error", "nees", "nees_full",
    "estimator_ms", "estimator_ok"}``: the summary holds what a run's ``estimation_error``,
    ``ekf`` (diverged, inconsistent, NEES, consistency) and ``estimator`` entries hold,
    judged by the run's own ``[divergence]`` settings.
    """
    c, model = run.settings, run.model
    b = build(run)
    sens, mf, sc = b.sensors, b.mf, c.scenario
    pos, est, other = list(model.position), list(sens.est), list(sens.other)
    K, dt = c.steps, c.simulation.dt
    X, Y, U = (np.asarray(arrays[k], float) for k in ("x_true", "y", "u"))
    XO = np.asarray(arrays["x_est"], float)[:, other]
    if X.shape[0] != K + 1 or U.shape[0] != K:
        raise ValueError(f"the arrays hold {X.shape[0] - 1} steps, the settings {K}")
    std = np.array([0.0 if i in pos else sc.state_std.get(s, 0.0)
                    for i, s in enumerate(model.state_names)])
    z0_err, _, _ = sens.noise(np.random.default_rng(sc.seed), K, sc.range_std, std, pos,
                              sc.est_init_std)
    fns = estimator_functions(estimator, b.ekf, b.F_pred, sens.h, sens.est, sens.Q,
                              model.position, b.ekf.angles)
    filt = make_estimator(estimator, fns, b.ekf, X[0, est] + z0_err, sens.P0, sens.Q, sens.R)
    target = Target(sc.target, sc.target_speed, sc.target_radius)
    p_default = np.asarray(mf.p_default, float)
    t = np.arange(K + 1) * dt
    n, ipos = model.n, [est.index(i) for i in pos]
    x_est, P = np.zeros((K + 1, n)), np.zeros((K + 1, n, n))
    nees_k, nees_f = np.full(K + 1, np.inf), np.full(K + 1, np.inf)
    ms, ok = np.zeros(K + 1), np.ones(K + 1, bool)
    wrapped = [m for m, i in enumerate(est) if i in sens.angle_states]
    healthy = True
    for k in range(K + 1):
        if healthy:
            t0 = time.perf_counter()
            filt.update(XO[k], Y[k], p_default)
            ms[k] += 1e3 * (time.perf_counter() - t0)
            ok[k] = getattr(filt, "status", "converged") == "converged"
            healthy = filt.healthy
        x_est[k, est], x_est[k, other] = filt.z, XO[k]
        P[k][np.ix_(est, est)] = filt.P
        if healthy:
            nees_k[k] = nees(X[k, pos] - filt.z[ipos], filt.P[np.ix_(ipos, ipos)])
            e = X[k, est] - filt.z
            e[wrapped] = wrap_angle(e[wrapped])
            nees_f[k] = nees(e, filt.P)
        if k == K or not healthy:
            continue
        p = p_default.copy()
        p[list(b.vel_idx)] = target.mean_velocity(t[k], dt)
        t0 = time.perf_counter()
        filt.predict(XO[k], U[k], p)
        ms[k] += 1e3 * (time.perf_counter() - t0)
        healthy = filt.healthy
    err = np.linalg.norm(X[:, pos] - x_est[:, pos], axis=1)
    d = c.divergence
    inconsistent, t_inc = _divergence(nees_k, d.nees_bound, d.window, t)
    diverged, t_div = _divergence(np.where(err > d.error, nees_k, 0.0), d.nees_bound,
                                  d.window, t)
    if not healthy:
        diverged, t_div = True, t_div if t_div is not None else float(t[-1])
    fin = nees_k[np.isfinite(nees_k)]
    summary = {
        "estimation_error": {"max": float(np.nanmax(err)), "mean": float(np.nanmean(err)),
                             "final": float(err[-1])},
        "ekf": {"diverged": bool(diverged), "divergence_time": t_div,
                "inconsistent": bool(inconsistent), "inconsistency_time": t_inc,
                "filter_failed": not healthy,
                "nees_mean": float(fin.mean()) if healthy and fin.size else None,
                "consistency": _consistency(nees_k, len(pos), d.nees_bound)},
        "estimator": {**describe(estimator, filt), **_timing(ms), "replayed": True},
    }
    return {"summary": summary, "x_est": x_est, "P": P, "est_error": err, "nees": nees_k,
            "nees_full": nees_f, "estimator_ms": ms, "estimator_ok": ok}
