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

The filter's own noise model (``R``, ``Q``, ``P0``) is the simulated one unless
``[ekf] filter_noise`` / ``filter_initial_std`` (a model file's ``[filter_noise]``,
``[filter_initial_std]``) say otherwise (:func:`filter_noise_model`). Outputs that are
angles (a model file's ``angles``, and every ``atan2`` output) read in (-pi, pi], and
their residuals are wrapped there (:func:`wrap_angle`, ``ekf_functions(angles=...)``).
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
    angles : tuple of int
        Rows of ``y`` that are angles: measured in (-pi, pi], innovations wrapped there.
    angle_states : tuple of int
        State indices measured directly by an angle output: their measurements (``x_o``
        too) read in (-pi, pi], their estimation errors are wrapped.
    noise_model : dict
        The filter's noise model as used, by name: ``measurement_std`` (rows of ``y``),
        ``process_std`` and ``initial_std`` (estimated states), and ``as_simulated``
        (``R`` and ``P0`` are the simulated noise and initial error).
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
    angles: tuple = ()
    angle_states: tuple = ()
    noise_model: dict = None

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
    row_of = _row_of_output(model, direct, extras)
    y_std_f, q_f, p0_f, record = filter_noise_model(
        model, e.filter_noise, e.filter_initial_std, row_of, out_names, est, y_std, q, p0)
    ang_out = angle_outputs(model)
    ang_rows = tuple(sorted({row_of[j] for j in ang_out if j in row_of}))
    ang_states = tuple(sorted({names.index(str(model.h[j])) for j in ang_out
                               if str(model.h[j]) in names}))
    return Sensors(kind, est, other, h, out_names, np.diag(y_std_f**2), np.diag(q_f**2),
                   np.diag(np.maximum(p0_f, P0_FLOOR) ** 2), direct, extra_std, init,
                   ang_rows, ang_states, record)


def wrap_angle(a):
    """``a`` wrapped to (-pi, pi] (numbers or arrays; -pi itself goes to pi)."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


def angle_outputs(model) -> tuple[int, ...]:
    """Indices of the outputs of ``model`` that are angles: those a model file marks
    (``angles``) and every output that is ``atan2`` of something
    (:func:`obsanalysis.models.modelfile.angle_outputs`)."""
    from ..models.modelfile import angle_outputs as of_model

    return of_model(model)


def _row_of_output(model, direct, extras) -> dict[int, int]:
    """``{output index: row of y}`` of the outputs the filter fuses: the range (row 0), a
    state measured directly (its row among ``direct``) and the other outputs."""
    names = model.state_names
    rows = {model.range_output: 0}
    for j, e in enumerate(model.h):
        if str(e) in names and names.index(str(e)) in direct and j != model.range_output:
            rows.setdefault(j, 1 + direct.index(names.index(str(e))))
    for k, j in enumerate(extras):
        rows[j] = 1 + len(direct) + k
    return rows


def filter_names(model) -> tuple[set, set]:
    """The names ``filter_noise`` may use: ``(outputs, states)``. Outputs are the
    model's output names and ``"range"``; a name in both means the output."""
    outs = set(model.output_names) | {"range"}
    return outs, set(model.state_names) - outs


def check_filter_tables(filter_noise: dict, filter_initial_std: dict, model) -> None:
    """Refuse names in ``[ekf] filter_noise`` / ``filter_initial_std`` that are neither
    outputs nor states of ``model``, and a measurement std that is not positive
    (:class:`~obsanalysis.errors.ConfigError`, one line)."""
    from ..errors import ConfigError

    outs, states = filter_names(model)
    for k, v in filter_noise.items():
        if k not in outs and k not in states:
            raise ConfigError(f"filter_noise.{k}: {k!r} is neither an output "
                              f"({', '.join(sorted(outs))}) nor a state "
                              f"({', '.join(model.state_names)})")
        if k in outs and not v > 0:
            raise ConfigError(f"filter_noise.{k}: the std of a measurement must be "
                              f"positive (the filter divides by it), not {v!r}")
    unknown = sorted(set(filter_initial_std) - set(model.state_names))
    if unknown:
        raise ConfigError(f"filter_initial_std names unknown state(s): {', '.join(unknown)}")


def filter_noise_model(model, filter_noise: dict, filter_initial_std: dict, rows: dict,
                       out_names, est, y_std, q, p0):
    """The filter's own ``(y_std, q, p0, record)``: the simulated measurement std
    ``y_std`` (per row of ``y``), the process noise ``q`` and the initial std ``p0`` (per
    estimated state), with what ``filter_noise`` and ``filter_initial_std`` change.

    ``filter_noise`` maps an output name (or ``"range"``) to the std of its row of ``R``
    and a state name to the std of its entry of ``Q``; ``filter_initial_std`` a state
    name to the std of its entry of ``P0``. Names that this filter neither fuses nor
    estimates (a direct measurement the position filter takes as a state) change
    nothing; ``record`` says what was used. With both tables empty the three arrays are
    the ones given, unchanged.
    """
    y_f, q_f, p0_f = (np.array(a, float, copy=True) for a in (y_std, q, p0))
    outs, states = filter_names(model)
    names = model.state_names
    for k, v in filter_noise.items():
        if k in outs:
            j = model.range_output if k == "range" else model.output_names.index(k)
            if j in rows:
                y_f[rows[j]] = float(v)
        elif names.index(k) in est:
            q_f[est.index(names.index(k))] = float(v)
    for k, v in filter_initial_std.items():
        if names.index(k) in est:
            p0_f[est.index(names.index(k))] = float(v)
    record = {"measurement_std": dict(zip(out_names, map(float, y_f))),
              "process_std": {names[i]: float(v) for i, v in zip(est, q_f)},
              "initial_std": {names[i]: float(v) for i, v in zip(est, p0_f)},
              "as_simulated": bool(np.array_equal(y_f, y_std) and np.array_equal(p0_f, p0))}
    return y_f, q_f, p0_f, record
