"""Collision detection while rolling: an impact stops the wheel faster than anything rqd
commands. Pure: fed the tick's estimate and mode, with time as an argument.

While rqd drives the wheel with the MPC's torque, the rolling speed changes at most by
``controllers.mpc.accel_max`` (1 m/s^2) plus what the floor and noise add; a deceleration
beyond ``failsafe.collision_decel`` (2.5 m/s^2) from a speed above ``failsafe.collision_speed``
between two ticks is something the vehicle ran into: a wall stops the wheel within one servo
sample (5-10 m/s^2 at 0.2 m/s in the plant). While the servo holds the wheel itself (a stop
request, a failsafe's hold) it brakes at up to 5 m/s^2 from 0.6 m/s, so those ticks are not
judged. A drop is confirmed on the next tick (the speed stays below half of what it was): a
single odd wheel reading (a lost or late CAN frame) comes back up, an impact does not. The
speed is the tick's (the EKF's, or the wheel's w_w R_w). Flying, the flight
controller's own crash check is the authority; rqd does not judge aggressive flight as a
collision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rqd.config.runtime import Failsafe

MAX_GAP = 0.1
"""Ticks further apart than this [s] (a host stall) are not compared."""


@dataclass(frozen=True)
class Impact:
    """A detected collision: when [s], the deceleration [m/s^2] and the speed before [m/s]."""

    t: float
    decel: float
    speed: float

    def describe(self) -> str:
        """For the failsafe's event."""
        return (f"collision: the wheel stopped at {self.decel:.1f} m/s^2 from "
                f"{self.speed:.2f} m/s")


class CollisionDetector:
    """The deceleration check (see the module docstring)."""

    def __init__(self, cfg: Failsafe) -> None:
        self.cfg = cfg
        self._last: tuple[float, float] | None = None
        self._candidate: Impact | None = None
        self.last_impact: Impact | None = None
        self.unconfirmed = 0
        """Drops that came back up on the next tick (odd readings, not impacts)."""

    def step(self, t: float, speed: float | None, driving: bool) -> Impact | None:
        """The speed [m/s, signed] at ``t`` [s]; ``driving``: rolling on the MPC's torque
        since the last tick. An impact, or None."""
        if speed is None or not math.isfinite(speed):
            self._last = self._candidate = None
            return None
        cand, self._candidate = self._candidate, None
        if cand is not None:  # confirm or drop last tick's candidate
            if abs(speed) < 0.5 * cand.speed:
                self.last_impact = cand
                self._last = (t, speed)
                return cand
            self.unconfirmed += 1
        if not driving:
            self._last = None
            return None
        last, self._last = self._last, (t, speed)
        if last is None:
            return None
        t0, v0 = last
        dt = t - t0
        if not 0.0 < dt <= MAX_GAP or abs(v0) < self.cfg.collision_speed:
            return None
        decel = (v0 - speed) * (1.0 if v0 > 0 else -1.0) / dt  # along the motion
        if decel > self.cfg.collision_decel:
            self._candidate = Impact(t, decel, abs(v0))
        return None
