"""What a closed loop keeps per step, and the records computed from it after the run.

Both loops (:func:`obsanalysis.runtime.closed_loop._loop`, the watched generator, and
:mod:`obsanalysis.runtime.compiled_step`, the compiled step) fill one :class:`Trace` row by
row with what they computed anyway (true state, measurements, the estimate before and
after each update); everything derived from it (the assembled full estimate and its
covariance, the position blocks, the predicted measurements, the NEES) is computed once,
vectorised, by :meth:`Trace.records`, with the same arithmetic per step as a per-step
computation (batched LAPACK solves, one mapped evaluation of ``h``), so the records do not
depend on which loop ran.
"""

from __future__ import annotations

import numpy as np

from .sensors import wrap_angle


class Trace:
    """The per-step rows of one run of ``K`` control steps (``K + 1`` measurements):
    rows ``k = 0 .. K`` unless said.

    Attributes
    ----------
    x : (K+1, n)
        True state at the measurement of step ``k``.
    y : (K+1, ny)
        The fused measurement (angle rows in (-pi, pi]).
    xo : (K+1, len(other))
        The measured other states.
    z_prior : (K+1, ne)
        The estimate before the update of step ``k`` (rows where ``updated``).
    z, P : (K+1, ne), (K+1, ne, ne)
        The estimate and its covariance after the update of step ``k`` (after a filter
        failure: as the filter left them).
    innovations : (K+1, ny)
        The update's innovation (NaN where there was no update).
    updated : (K+1,) bool
        Whether the filter was healthy at step ``k``'s measurement (it updated).
    healthy : (K+1,) bool
        Whether it was healthy after that update.
    y_pred : (K+1, ny) or None
        The estimator's own predicted measurement (the UKF's sigma-point mean), where it
        has one; else the records evaluate ``h`` at ``z_prior``.
    u : (K, m)
        The applied input.
    solve_ms, solver_ok, iterations, retried, killed, ran : (K,)
        Per NMPC solve: its time, success, iterations, whether the primary failed (and
        was stopped at its time limit), and the attempt whose plan was applied.
    estimator_ms, estimator_ok : (K+1,)
        The estimator's milliseconds per step (update and prediction) and whether it
        needed no fallback.
    """

    def __init__(self, K: int, n: int, m: int, ne: int, no: int, ny: int):
        self.K = K
        self.x, self.y, self.xo = np.zeros((K + 1, n)), np.zeros((K + 1, ny)), np.zeros((K + 1, no))
        self.z_prior, self.z = np.zeros((K + 1, ne)), np.zeros((K + 1, ne))
        self.P = np.zeros((K + 1, ne, ne))
        self.innovations = np.full((K + 1, ny), np.nan)
        self.updated, self.healthy = np.zeros(K + 1, bool), np.zeros(K + 1, bool)
        self.y_pred = None
        self.u = np.zeros((K, m))
        self.solve_ms, self.solver_ok = np.zeros(K), np.zeros(K, bool)
        self.iterations = np.zeros(K, int)
        self.retried, self.killed = np.zeros(K, bool), np.zeros(K, bool)
        self.ran = np.full(K, "", dtype="<U16")
        self.estimator_ms, self.estimator_ok = np.zeros(K + 1), np.ones(K + 1, bool)

    def records(self, sens, position_in_z, position, p, angles) -> dict:
        """The derived arrays of ``trajectory.npz`` (docs/CONTRACTS.md): ``x_est``, ``P``
        (over every state), ``pos_est``, ``P_pos``, ``y_pred``, ``nees``, ``nees_full`` and
        the range ``innovation``.

        ``sens`` is the run's :class:`~obsanalysis.runtime.sensors.Sensors`,
        ``position_in_z`` where the position sits in ``z``, ``position`` its state
        indices, ``p`` the model parameters of the measurement and ``angles`` the angle
        rows of ``y``.
        """
        K1, n = self.x.shape
        est, other = list(sens.est), list(sens.other)
        x_est = np.empty((K1, n))
        x_est[:, est], x_est[:, other] = self.z, self.xo
        P_full = np.zeros((K1, n, n))
        P_full[np.ix_(range(K1), est, est)] = self.P
        ip = list(position_in_z)
        Z, P_pos = self.z[:, ip], self.P[np.ix_(range(K1), ip, ip)]
        nees_pos = _nees(self.x[:, list(position)] - Z, P_pos, self.healthy)
        e = self.x[:, est] - self.z
        wrapped = [m for m, i in enumerate(est) if i in sens.angle_states]
        e[:, wrapped] = wrap_angle(e[:, wrapped])
        nees_full = _nees(e, self.P, self.healthy)
        y_pred = np.full_like(self.y, np.nan)
        rows = np.flatnonzero(self.updated)
        if self.y_pred is not None:
            y_pred[rows] = self.y_pred[rows]
        elif rows.size:
            xp = np.empty((rows.size, n))
            xp[:, est], xp[:, other] = self.z_prior[rows], self.xo[rows]
            # one mapped evaluation: column by column the same arithmetic as h(x, p)
            y_pred[rows] = np.asarray(sens.h.map(rows.size)(xp.T, p), float).T
        if angles:
            y_pred[:, angles] = wrap_angle(y_pred[:, angles])
        innov = np.zeros(K1)
        innov[rows] = self.innovations[rows, 0]
        return {"x_est": x_est, "P": P_full, "pos_est": Z, "P_pos": P_pos, "y_pred": y_pred,
                "nees": nees_pos, "nees_full": nees_full, "innovation": innov}


def _nees(E: np.ndarray, P: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``e_k^T P_k^-1 e_k`` per row where ``ok`` (inf elsewhere, and where ``P_k`` is
    singular): batched solves, then the dot products, batched (as
    :func:`obsanalysis.runtime.ekf.nees` computes them, bit for bit)."""
    out = np.full(len(E), np.inf)
    rows = np.flatnonzero(ok)
    if not rows.size:
        return out
    try:
        S = np.linalg.solve(P[rows], E[rows][..., None])[..., 0]
        good = rows
    except np.linalg.LinAlgError:  # one singular P: solve row by row
        S, good = [], []
        for k in rows:
            try:
                S.append(np.linalg.solve(P[k], E[k]))
                good.append(k)
            except np.linalg.LinAlgError:
                pass
        S = np.array(S).reshape(len(good), E.shape[1])
    if len(good):  # stacked 1 x n @ n x 1: each row numpy's dot, as e @ s is
        out[good] = np.matmul(E[good][:, None, :], S[:, :, None])[:, 0, 0]
    return out


__all__ = ["Trace"]
