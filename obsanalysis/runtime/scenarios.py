"""Targets (static and moving) as known functions of time.

The paper gives no moving-target trajectory (``setup_from_paper.not_given``); ours is a
slow circular arc a 0.3 m/s unicycle can follow: speed ``v`` on a circle of radius
``radius`` that starts at the origin heading along +x,

    x_ta(t) = R sin(v t / R),   y_ta(t) = R (1 - cos(v t / R)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

TARGETS = ("static", "moving")


@dataclass(frozen=True)
class Target:
    """A target trajectory ``(x_ta(t), y_ta(t))`` known to the tracker in advance."""

    kind: str = "static"
    speed: float = 0.1      # m/s, moving target only
    radius: float = 10.0    # m, moving target only

    def __post_init__(self):
        if self.kind not in TARGETS:
            raise ConfigError(f"unknown target {self.kind!r}: choose static or moving")
        if self.kind == "moving" and not (self.speed >= 0 and self.radius > 0):
            raise ConfigError("moving target needs speed >= 0 and radius > 0")

    def position(self, t) -> np.ndarray:
        """Target positions, shape ``t.shape + (2,)``."""
        t = np.asarray(t, dtype=float)
        if self.kind == "static":
            return np.zeros(t.shape + (2,))
        w = self.speed / self.radius
        return np.stack([self.radius * np.sin(w * t), self.radius * (1 - np.cos(w * t))], -1)

    def mean_velocity(self, t0, dt) -> np.ndarray:
        """Average velocity over ``[t0, t0 + dt]``: exact displacement for a zero-order hold."""
        return (self.position(np.asarray(t0) + dt) - self.position(t0)) / dt

    def describe(self) -> dict:
        if self.kind == "static":
            return {"kind": "static", "position": [0.0, 0.0]}
        return {"kind": "moving", "speed": self.speed, "radius": self.radius,
                "formula": "x = R sin(v t / R), y = R (1 - cos(v t / R))"}
