"""What the tracker measures, with which noise, and which states its EKF estimates.

The closed loop measures, at every step, ``y = h(x) + n_y`` (the outputs the filter fuses)
and ``x_o = x[other] + n_o`` (the states the filter takes as measured). Two layouts
(``[ekf] filter``):

``position``
    The paper's (Sec. II): ``y`` is the range, the filter estimates the planar position
    and every other state is measured directly (``n_o`` with ``state_std``).
``full``
    The filter estimates every state that is not measured exactly: the position, each
    state measured with noise (``state_std > 0``) and each state no output measures; ``y``
    is the range, those direct measurements and every other output of the model (a model
    file's ``[noise]``); ``x_o`` are the exactly measured states (``n_o = 0``).

Both draw their noise from the same streams in the same order, so a seed gives the same
range noise and the same state-measurement noise under either filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

P0_FLOOR = 1e-3
"""Smallest initial standard deviation of an estimated state (keeps ``P0`` definite)."""


@dataclass(frozen=True)
class Sensors:
    """The measurement layout of one closed loop.

    Attributes
    ----------
    kind : {"position", "full"}
    est, other : tuple of int
        State indices the filter estimates / takes from measurement.
    h : casadi.Function
        ``h(x, p) -> y``, the fused outputs (row 0 is the range).
    names : tuple of str
        A name per row of ``y``.
    R : numpy.ndarray
        ``diag(std_y^2)``: measurement noise covariance.
    Q : numpy.ndarray
        Process noise covariance over ``est``.
    P0 : numpy.ndarray
        Initial covariance over ``est``.
    direct : tuple of int
        State indices measured directly with noise, in the order of their rows of ``y``
        (rows ``1 .. len(direct)``); the rows after them are other outputs.
    extra_std : numpy.ndarray
        Noise std of the other outputs' rows.
    init_std : numpy.ndarray
        Std of the initial estimate's error of the estimated states that are not the
        position (drawn once per seed).
    """

    kind: str
    est: tuple
    other: tuple
    h: ca.Function
    names: tuple
    R: np.ndarray
    Q: np.ndarray
    P0: np.ndarray
    direct: tuple
    extra_std: np.ndarray
    init_std: np.ndarray

    def noise(self, rng, K: int, range_std: float, state_std: np.ndarray, position,
              est_init_std: float):
        """All measurement noise of a run, drawn up front in a fixed order.

        Returns ``(z0_err, n_y, n_o)``: the initial estimate's error over ``est``,
        ``(K+1, ny)`` noise of ``y`` and ``(K+1, len(other))`` noise of ``x_o``.
        ``state_std`` is the std of the direct measurement of each state (0 for the
        position and for exactly measured states).
        """
        n = state_std.size
        nonpos = [i for i in range(n) if i not in position]
        init_err = rng.normal(0.0, est_init_std, len(position))
        range_noise = rng.normal(0.0, range_std, K + 1)
        state_noise = np.zeros((K + 1, n))
        state_noise[:, nonpos] = rng.normal(0.0, 1.0, (K + 1, len(nonpos))) * state_std[nonpos]
        extra = rng.normal(0.0, 1.0, (K + 1, self.extra_std.size)) * self.extra_std
        rest = [i for i in self.est if i not in position]
        z0_err = np.zeros(len(self.est))
        z0_err[[self.est.index(i) for i in position]] = init_err
        z0_err[[self.est.index(i) for i in rest]] = rng.normal(0.0, 1.0, len(rest)) * \
            self.init_std
        n_y = np.column_stack([range_noise, state_noise[:, list(self.direct)], extra])
        return z0_err, n_y, state_noise[:, list(self.other)]


def sensors(kind: str, model, mf, h_range: ca.Function, settings, spec) -> Sensors:
    """The :class:`Sensors` of a run: ``kind`` resolved ("position" or "full"), the model
    and its CasADi functions, the range output, the run's settings and plant spec."""
    names = model.state_names
    n, pos = model.n, tuple(model.position)
    s, e = settings.scenario, settings.ekf
    std = {k: float(v) for k, v in s.state_std.items()}
    nonpos = [i for i in range(n) if i not in pos]
    unmeasured = [names.index(v) for v in spec.unmeasured]
    x, p = ca.SX.sym("x", n), ca.SX.sym("p", mf.np)
    if kind == "position":  # every other state measured (checked by closed_loop.resolve)
        est, other, direct, extras = pos, tuple(nonpos), (), []
    else:
        direct = tuple(i for i in nonpos if i not in unmeasured and std.get(names[i], 0) > 0)
        est = tuple(sorted(set(pos) | set(direct) | set(unmeasured)))
        other = tuple(i for i in range(n) if i not in est)
        extras = sorted(spec.output_std)
    rows = [h_range(x, p)] + [x[i] for i in direct] + [mf.h(x, p)[j] for j in extras]
    h = ca.Function("h_fused", [x, p], [ca.vertcat(*rows)], ["x", "p"], ["y"])
    extra_std = np.array([spec.output_std[j] for j in extras], float)
    y_std = np.concatenate([[s.range_std], [std[names[i]] for i in direct], extra_std])
    q = np.array([e.process_std if i in pos else e.state_process_std.get(names[i], 0.0)
                  for i in est], float)
    # initial error of an estimated state: its [initial_std], else its measurement's std
    sd0 = {i: s.est_init_std if i in pos else s.initial_std.get(names[i], std.get(names[i], 0.0))
           for i in est}
    init = np.array([sd0[i] for i in est if i not in pos], float)
    p0 = np.array([sd0[i] for i in est], float)
    out_names = ("range",) + tuple(names[i] for i in direct) + tuple(
        model.output_names[j] for j in extras)
    return Sensors(kind, est, other, h, out_names, np.diag(y_std**2), np.diag(q**2),
                   np.diag(np.maximum(p0, P0_FLOOR) ** 2), direct, extra_std, init)
