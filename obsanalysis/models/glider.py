"""Gliding robotic fish runs (Sec. IV-B): run defaults and the depth supervisor.

The paper runs the fish "in an identical fashion to that of the unicycle". Two things
cannot be carried over unchanged, and this module is where they are decided and
documented (everything here is recorded in every results file through the config):

Step and horizon: 1 s steps, 10 s horizon (the paper: 0.2 s steps, 1 s horizon)
    The tail is the only input that steers and it acts through the slow yaw dynamics.
    Holding the tail at +30 deg rather than -30 deg from the reference glide moves the
    planar position by 0.011 m after 1 s, 0.009 m after 5 s (the tail's side force first
    pushes the body the wrong way: a non-minimum-phase response), 0.33 m after 10 s and
    1.9 m after 20 s. Buoyancy and mass position are rate-limited to 1 g/s and 5 mm/s,
    so over 1 s they change by 2 % of their range. A 1 s horizon therefore sees
    essentially no, or the wrong, effect of any input on the tracking term (measured: from
    the default start the 1 s-horizon NMPC saturates the tail and turns away from the
    target), so the fish uses ``dt = 1 s`` and ``horizon = 10 s`` (N = 10). The
    prediction model takes ``predict_substeps = 2`` RK4 sub-steps (0.5 s): the fastest
    mode of the fish (roll, eigenvalue -4.05 1/s at the reference glide) makes 1 s RK4
    steps diverge, 0.5 s steps are stable (``|lambda h| = 2.0 < 2.79``). The plant takes 10
    sub-steps (0.1 s) and re-orthonormalises R after every step.

Depth: a sawtooth between ``z_min`` and ``z_max`` (:class:`DepthSupervisor`)
    A heavy glider sinks while it glides; without propulsion the only way back up is to
    pump water out. The supervisor keeps a mode, dive or climb. In the dive mode the net
    mass ``m0`` is bounded to ``[m0_glide]`` (heavy), in the climb mode to its mirror
    (light). The movable mass ``r_p1`` is bounded to the sign of the current ``m0``
    (nose down while heavy, nose up while light), so the glider never pitches against its
    weight. By default both bands have zero width (``|m0| = 0.05 kg``,
    ``|r_p1| = 0.01 m``, the reference glide): the supervisor owns the vertical plane and
    the NMPC steers with the tail (see "Circling" below for why).
    The pump needs ``|m0| / (1 g/s)`` seconds to reverse the vertical motion, during which
    the glider keeps moving towards the boundary, so the mode switches early, when the
    depth that will still be travelled, estimated as
    ``lead * |z_dot| * (2/3) * |m0| / pump_rate`` (the vertical speed falls like
    ``sqrt(m0)``), reaches the boundary. Each switch is allowed only while moving towards
    that boundary, so measurement noise cannot make the mode chatter. While ``m0``
    crosses zero the glider slows almost to a stop (``V^2`` is proportional to ``|m0|``);
    that is the physics of a pump-driven glider and is not hidden.

Circling: glide fixed, turn committed (``docs/fish_circling.md``)
    Problem (4) rewards being near the target over the horizon only. Once the glider has
    flown past the target, coming back needs a half turn of 35-50 s at the tail bound
    (radius 1.2-1.7 m at 0.1-0.12 m/s), beyond the 10 s (or 20 s) horizon; over the
    horizon two other plans keep the glider nearer, and the receding horizon repeats
    them into a steady outward drift: braking (the smallest ``|m0|`` and a toggled
    ``r_p1`` that makes the glider porpoise, pitch -35 to +85 deg, at 0.01-0.04 m/s) and
    reversing the tail (an S-turn: at each reversal it beats holding the turn by 7-11 %
    in sum of squared range over the horizon, while nothing ties one step's choice of
    side to the next, so the reversals repeat into an outward zigzag). Hence two
    supervisor rules, each configurable: the glide magnitudes are pinned (no
    braking or porpoising) and, within ``turn_commit_range`` (3 m) of the estimated
    target, the tail keeps the side of the turn in progress until the range exceeds
    ``turn_release_range`` (6 m). The NMPC still chooses how hard to turn, which moves
    the circle's centre; with one side allowed, turning is the cheaper choice over the
    horizon whenever the glider heads away, as it is in the long run. The cost: about
    21 FATROP iterations a step instead of 10-12, spent in the pump's reversal ramps
    (200 of the 300 steps of a default run; 6 a step in a steady glide).

Measurement noise (``state_std``, assumptions: the paper gives none)
    Depth 0.02 m (pressure sensor), body velocities 0.002 m/s (about 1 % of the glide
    speed, Doppler-velocity-log class), body rates 0.001 rad/s (gyro), each entry of R
    0.002 (about 0.1 deg, AHRS class), all independent and Gaussian. Every entry can be
    changed in a config file (``[state_std]``); 0 makes that state exact.

Tail bound: +-30 deg (``u_min``/``u_max``; mechanical limit +-45 deg)
    ``fish_model.md`` advises staying within 30 deg for the linear hydrodynamic model to
    remain credible. Problem (4) has no input cost, so the NMPC drives the tail to its
    bound whenever that helps at all; at 45 deg the tail's drag (``K_Dd delta^2``, 2.5 times
    the hull's) halved the speed in a trial run. Buoyancy and mass position keep their
    physical limits (+-0.095 kg, +-0.02 m), tightened per step by the supervisor.

The initial state is the reference straight glide of ``fish_model.md`` section 5
(``u0 = (0.05 kg, 0.01 m, 0)``) at ``(x_r, y_r) = (-5, -5) m`` from the static target and
2 m deep, heading along +x; the run lasts 300 s.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

SUPERVISOR_DEFAULTS: dict = {
    "z_min": 1.0,            # m, shallowest depth of the sawtooth
    "z_max": 9.0,            # m, deepest depth of the sawtooth
    # kg and m, |m0| and |r_p1| while gliding: pinned to the reference glide, since free
    # magnitudes let the NMPC brake and porpoise instead of turning back
    "m0_glide": [0.05, 0.05],
    "rp1_glide": [0.01, 0.01],
    "lead": 1.2,             # safety factor on the depth still travelled after a switch
    "turn_commit_range": 3.0,   # m, commit the tail to one side within this range (0: off)
    "turn_release_range": 6.0,  # m, free the tail again beyond this range
}
"""Depth-supervisor settings; override any of them with ``supervisor = {...}`` in a config."""

STATE_STD: dict = {
    "z_r": 0.02,
    **{f"v{i}": 0.002 for i in (1, 2, 3)},
    **{f"w{i}": 0.001 for i in (1, 2, 3)},
    **{f"r{i}{j}": 0.002 for i in (1, 2, 3) for j in (1, 2, 3)},
}
"""Noise std of the 16 measured states other than the planar position (see above)."""

TAIL_MAX = math.pi / 6
"""Tail bound used in the runs: 30 deg, where the notes' linear hydrodynamics stay credible
(the mechanical limit is 45 deg; an NMPC without an input cost otherwise saturates the tail
and the delta^2 drag halves the speed)."""

_TAIL_CENTRED = 1e-3
"""rad; a tail this close to 0 gives no turn direction (the yaw rate decides)."""

X0_POSITION = (-5.0, -5.0, 2.0)
"""Initial relative position (x_r, y_r, z_r) in metres; z_r is depth (positive down)."""


def _x0() -> tuple:
    from .fish import suggested_initial_state

    x = suggested_initial_state()
    x[0:3] = X0_POSITION
    return tuple(float(v) for v in x)


FISH_RUN_DEFAULTS: dict = {
    "x0": _x0(),
    "u0": (0.05, 0.01, 0.0),
    "u_min": (-0.095, -0.02, -TAIL_MAX),
    "u_max": (0.095, 0.02, TAIL_MAX),
    "duration": 300.0,
    "dt": 1.0,
    "horizon": 10.0,
    "plant_substeps": 10,
    "predict_substeps": 2,
    # IPOPT's and FATROP's tolerance on the fish. FATROP ("fatrop-stages") at 1e-4 takes
    # fewer iterations a step than at 1e-6, per step its objective stays within 1e-3 of
    # IPOPT's at 1e-6 in almost every step, and its 8-seed closed-loop statistics compare
    # with IPOPT's as those at 1e-6 do (benchmarks/bench_fish.py). The default, the
    # compiled SQP ("sqp-stages"), has its own acceptance test
    # (nmpc.solvers.sqp.STAGES_DECREASE_TOL) and ignores this; its IPOPT retries use it.
    "tol": 1e-4,
    "state_std": dict(STATE_STD),
    "supervisor": {k: (list(v) if isinstance(v, list) else v)
                   for k, v in SUPERVISOR_DEFAULTS.items()},
}
"""Settings of the fish (bare field names), applied by ``settings.make_settings`` before the
user's."""


# -- validation -----------------------------------------------------------------------
def validate_initial_state(config) -> None:
    """Refuse a fish initial state that is not physical.

    Parameters
    ----------
    config : Settings
        A fish configuration (called by the fish's supervisor, its plant spec's hook).

    Raises
    ------
    ConfigError
        If ``x0`` does not have 18 finite entries or the body speed is zero (the flow
        angles are undefined at ``V = 0``).
    ModelError
        If the nine ``r_ij`` of ``x0`` do not form a rotation matrix
        (:func:`obsanalysis.models.fish.check_rotation`).
    """
    if config.scenario.x0 is None:
        return
    from .fish import check_rotation

    x0 = np.asarray(config.scenario.x0, float)
    if x0.shape != (18,):
        raise ConfigError(f"fish x0 needs 18 entries, not {x0.size}")
    if not np.all(np.isfinite(x0)):
        raise ConfigError("fish x0 has non-finite entries")
    try:
        check_rotation(x0[9:18])
    except ValueError as e:
        raise type(e)(f"initial state x0: {e}") from None
    if not np.linalg.norm(x0[3:6]) > 1e-6:
        raise ConfigError("fish x0: body speed |v_b| must be positive (flow angles "
                          "are undefined at rest)")


def _number(name, v, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
        raise ConfigError(f"supervisor.{name} must be a finite number, not {v!r}")
    if positive and v <= 0:
        raise ConfigError(f"supervisor.{name} must be positive, not {v!r}")
    return float(v)


def _band(name, v) -> tuple[float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ConfigError(f"supervisor.{name} must be a pair [low, high] of magnitudes")
    lo, hi = (_number(name, a) for a in v)
    if not 0.0 <= lo <= hi:
        raise ConfigError(f"supervisor.{name} = [{lo}, {hi}] needs 0 <= low <= high")
    return lo, hi


# -- the supervisor -------------------------------------------------------------------
@dataclass
class DepthSupervisor:
    """Sawtooth depth profile and committed turn through per-step input bounds.

    Parameters
    ----------
    z_min, z_max : float
        Depth band in metres (positive down), ``z_min < z_max``.
    m0_glide, rp1_glide : tuple of float
        ``(low, high)`` magnitudes of the net mass [kg] and the mass position [m] while
        gliding; the sign is that of the mode (``m0``) or of the current ``m0``
        (``r_p1``).
    pump_rate : float
        Rate bound of ``m0`` in kg/s (the config's ``du_max[0]``).
    lead : float
        Safety factor (>= 1 is conservative) on the depth still travelled after a switch.
    mode : int
        +1 dive, -1 climb; the initial mode is the sign of ``u0[0]``.
    turn_commit_range, turn_release_range : float
        Planar ranges [m] within which the tail is committed to the side of the turn in
        progress, and beyond which it is free again (:meth:`update_turn`); 0 and 0:
        never committed.
    turn : int
        The committed turn direction: +1 (tail >= 0), -1 (tail <= 0) or 0 (free).
    """

    z_min: float
    z_max: float
    m0_glide: tuple
    rp1_glide: tuple
    pump_rate: float
    lead: float = 1.2
    mode: int = 1
    turn_commit_range: float = 0.0
    turn_release_range: float = 0.0
    turn: int = 0

    def __post_init__(self):
        if not self.z_min < self.z_max:
            raise ConfigError(f"supervisor: z_min {self.z_min} must be below z_max {self.z_max}")
        if not self.pump_rate > 0:
            raise ConfigError("supervisor: the pump rate (du_max of u1) must be positive")
        if self.mode not in (1, -1):
            raise ConfigError("supervisor: mode must be +1 (dive) or -1 (climb)")
        if self.turn_commit_range < 0 or (self.turn_commit_range > 0 and not
                                          self.turn_release_range >= self.turn_commit_range):
            raise ConfigError(f"supervisor: turn_release_range {self.turn_release_range} must "
                              f"be at least turn_commit_range {self.turn_commit_range} >= 0")

    @classmethod
    def from_config(cls, config) -> DepthSupervisor:
        """Build from ``config.supervisor`` over :data:`SUPERVISOR_DEFAULTS`.

        Also runs :func:`validate_initial_state`. Raises
        :class:`~obsanalysis.errors.ConfigError` for unknown keys or bad values.
        """
        validate_initial_state(config)
        given = dict(config.supervisor or {})
        unknown = sorted(set(given) - set(SUPERVISOR_DEFAULTS))
        if unknown:
            raise ConfigError(f"unknown supervisor key(s): {', '.join(unknown)} "
                              f"(known: {', '.join(SUPERVISOR_DEFAULTS)})")
        s = {**SUPERVISOR_DEFAULTS, **given}
        pump = float(config.nmpc.du_max[0]) if config.nmpc.du_max is not None else 0.001
        mode = -1 if (config.scenario.u0 is not None and config.scenario.u0[0] < 0) else 1
        return cls(z_min=_number("z_min", s["z_min"]), z_max=_number("z_max", s["z_max"]),
                   m0_glide=_band("m0_glide", s["m0_glide"]),
                   rp1_glide=_band("rp1_glide", s["rp1_glide"]), pump_rate=pump,
                   lead=_number("lead", s["lead"], positive=True), mode=mode,
                   turn_commit_range=_number("turn_commit_range", s["turn_commit_range"]),
                   turn_release_range=_number("turn_release_range", s["turn_release_range"]))

    def still_travelled(self, z_dot: float, m0: float) -> float:
        """Depth [m] still travelled while the pump brings ``m0`` to zero at full rate.

        ``lead * |z_dot| * (2/3) * |m0| / pump_rate``: the vertical speed falls like
        ``sqrt(m0)`` while ``m0`` ramps linearly to zero.
        """
        return self.lead * abs(z_dot) * (2.0 / 3.0) * abs(m0) / self.pump_rate

    def update_mode(self, z: float, z_dot: float, m0: float) -> int:
        """Advance the dive/climb mode from depth ``z``, its rate and the current ``m0``."""
        ahead = self.still_travelled(z_dot, m0)
        if self.mode > 0 and (z >= self.z_max or (z_dot > 0 and z + ahead >= self.z_max)):
            self.mode = -1
        elif self.mode < 0 and (z <= self.z_min or (z_dot < 0 and z - ahead <= self.z_min)):
            self.mode = 1
        return self.mode

    def bounds(self, t, x_hat, u_prev) -> tuple[np.ndarray, np.ndarray]:
        """Input bounds ``(u_lo, u_hi)`` for this step's NMPC solve.

        Parameters
        ----------
        t : float
            Time [s] (unused; part of the supervisor interface).
        x_hat : array_like, shape (18,)
            The state the NMPC starts from (estimated position, measured rest).
        u_prev : array_like, shape (3,)
            The input applied over the previous step.

        Returns
        -------
        (numpy.ndarray, numpy.ndarray)
            Lower and upper bounds of ``(m0, r_p1, delta)``; ``delta`` is free
            (``-inf``, ``inf``) or, with a committed turn (:meth:`update_turn`), bounded
            by 0 on the other side. The closed loop and the NMPC relax them towards
            ``u_prev`` as far as the rate bounds require.
        """
        x_hat = np.asarray(x_hat, float)
        u_prev = np.asarray(u_prev, float)
        R = x_hat[9:18].reshape(3, 3)
        z_dot = float(R[2] @ x_hat[3:6])
        mode = self.update_mode(float(x_hat[2]), z_dot, float(u_prev[0]))
        (m_lo, m_hi), (r_lo, r_hi) = self.m0_glide, self.rp1_glide
        lo1, hi1 = (m_lo, m_hi) if mode > 0 else (-m_hi, -m_lo)
        lo2, hi2 = (r_lo, r_hi) if u_prev[0] >= 0 else (-r_hi, -r_lo)
        # yaw rate w_b . e (e = R^T k, the third row of R)
        turn = self.update_turn(float(np.hypot(x_hat[0], x_hat[1])), float(u_prev[2]),
                                float(x_hat[6:9] @ R[2]))
        lo3 = 0.0 if turn > 0 else -np.inf
        hi3 = 0.0 if turn < 0 else np.inf
        return np.array([lo1, lo2, lo3]), np.array([hi1, hi2, hi3])

    def update_turn(self, rng: float, tail: float, yaw_rate: float) -> int:
        """Advance the committed turn direction (+1, -1 or 0 = free) and return it.

        Within ``turn_commit_range`` of the target (estimated planar range ``rng``) the
        direction is fixed to that of the turn in progress: the sign of the current
        ``tail`` (or, with the tail centred, of the ``yaw_rate``). It is freed again
        beyond ``turn_release_range``. Both ranges 0: never committed.
        """
        if self.turn_commit_range <= 0:
            return 0
        if self.turn == 0 and rng <= self.turn_commit_range:
            s = tail if abs(tail) > _TAIL_CENTRED else yaw_rate
            self.turn = 1 if s >= 0 else -1
        elif self.turn != 0 and rng > self.turn_release_range:
            self.turn = 0
        return self.turn


# -- circling criteria ----------------------------------------------------------------
CIRCLING_LIMITS: dict = {
    "min_turns": 1.0,  # |winding number| of the relative position over the second half
    "max_band": 4.0,   # m, max - min of the tracking error over the second half
    "max_drift": 1.0,  # m, |slope of the tracking error| times the length of the half
}
"""Thresholds of :func:`circling_criteria` (the glider keeps circling its target)."""


def circling_criteria(t, rel_xy, limits: dict | None = None) -> dict:
    """Does a static-target run keep circling over its second half?

    Parameters
    ----------
    t : array_like, shape (K,)
        Times [s].
    rel_xy : array_like, shape (K, 2)
        True planar position relative to the target [m] (``x_true[:, :2]``).
    limits : dict, optional
        Overrides of :data:`CIRCLING_LIMITS`.

    Returns
    -------
    dict
        ``turns`` (winding number of the relative position angle around the target,
        signed: positive counter-clockwise in the x-y plane), ``band`` [m] (max - min of
        the tracking error), ``slope`` [m/s] (least-squares slope of the tracking error
        against time), ``drift`` [m] (``slope`` times the duration of the half),
        ``mean`` [m] (mean tracking error), all over ``t >= t[-1] / 2``, and ``ok``:
        ``|turns| >= min_turns``, ``band <= max_band`` and ``|drift| <= max_drift``.
    """
    lim = {**CIRCLING_LIMITS, **(limits or {})}
    t = np.asarray(t, float)
    xy = np.asarray(rel_xy, float)[:, :2]
    half = t >= t[-1] / 2
    th, xy = t[half], xy[half]
    angle = np.unwrap(np.arctan2(xy[:, 1], xy[:, 0]))
    err = np.hypot(xy[:, 0], xy[:, 1])
    turns = float((angle[-1] - angle[0]) / (2 * np.pi))
    slope = float(np.polyfit(th, err, 1)[0])
    out = {"turns": turns, "band": float(err.max() - err.min()), "slope": slope,
           "drift": slope * float(th[-1] - th[0]), "mean": float(err.mean())}
    out["ok"] = bool(abs(turns) >= lim["min_turns"] and out["band"] <= lim["max_band"]
                     and abs(out["drift"]) <= lim["max_drift"])
    return out


# -- the departures from the paper, in words (study.json, the report) -----------------
def _deg(rad) -> str:
    return f"{math.degrees(float(rad)):.0f}°"


def departures(cfg: dict, setup: dict, params: dict | None = None) -> list[dict]:
    """How the fish runs depart from the paper, from a fish run's resolved (flattened)
    configuration ``cfg`` and the paper's ``setup_from_paper``.

    Returns ``[{"what", "paper", "ours"}]``: step and horizon, duration, the depth
    supervisor, the tail bound, the vehicle parameters and the flow-angle regularisation.
    ``params`` maps fish parameter names to the values used (the study's parameter
    table). Empty without a fish configuration.
    """
    if not cfg:
        return []
    rows = []
    step, hor = setup.get("step_s"), setup.get("horizon_s")
    if cfg.get("dt") is not None and cfg.get("horizon") is not None:
        rows.append({"what": "control step / horizon",
                     "paper": f"{step:g} s / {hor:g} s" if step and hor else "not given",
                     "ours": f"{float(cfg['dt']):g} s / {float(cfg['horizon']):g} s: the tail "
                             f"steers through the slow yaw dynamics, which a 1 s horizon "
                             f"does not see (obsanalysis/models/glider.py; the run in the paper's "
                             f"setting below shows it)"})
    if cfg.get("duration") is not None:
        rows.append({"what": "duration", "paper": "not given",
                     "ours": f"{float(cfg['duration']):g} s"})
    sup = cfg.get("supervisor") or {}
    if sup:
        m0, rp = sup.get("m0_glide"), sup.get("rp1_glide")
        text = (f"depth kept in {sup.get('z_min', '?')}–{sup.get('z_max', '?')} m by a "
                f"sawtooth supervisor that switches between a diving and a climbing glide")
        if m0 and rp:
            text += (f"; while gliding |m0| is bounded to {m0[0]:g}–{m0[1]:g} kg and |r_p1| to "
                     f"{rp[0]:g}–{rp[1]:g} m")
        rows.append({"what": "depth", "paper": "not described", "ours": text})
    if cfg.get("u_max") and len(cfg["u_max"]) > 2:
        rows.append({"what": "tail angle bound", "paper": "not given",
                     "ours": f"±{_deg(cfg['u_max'][2])} (mechanical limit of the model notes "
                             f"±45°; the linear tail model is credible to ±30°)"})
    rows.append({"what": "vehicle parameters", "paper": "Zhang & Tan's model (values not "
                 "given)", "ours": "a Grace-class set of assumptions [A] (every value and "
                 "unit in “Fish parameters are assumptions”, under Configuration)"})
    v_eps = (params or {}).get("V_eps")
    if v_eps is not None:
        rows.append({"what": "flow angles", "paper": "atan2(v3, v1), asin(v2/V)",
                     "ours": f"regularised below V_eps = {float(v_eps) * 1000:g} mm/s "
                             f"(exact with V_eps = 0)"})
    return rows


__all__ = ["CIRCLING_LIMITS", "DepthSupervisor", "FISH_RUN_DEFAULTS", "STATE_STD",
           "SUPERVISOR_DEFAULTS", "X0_POSITION", "circling_criteria", "departures",
           "validate_initial_state"]
