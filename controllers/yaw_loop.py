"""Yaw-rate loop while rolling: the MPC's yaw-rate demand -> a yaw torque (Eq. 9).

tau = I_yaw dw_d/dt + tau_c tanh(w_d / w_s) + c_v w_d + k_p (w_d - w) + k_i int (w_d - w) dt

I_yaw from the vehicle config, the turning resistance estimate (Coulomb tau_c, viscous c_v,
smoothing w_s) and the gains from ``controllers.yaw``. The integrator is clamped to
``integral_limit`` and stops integrating while the output saturates at ``torque_limit``
(conditional anti-windup). Units: rad/s, rad/s^2, N m, s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rqd.config.controllers import YawLoop as YawLoopConfig
from rqd.config.vehicle import Vehicle
from rqd.controllers.base import Status


@dataclass(frozen=True)
class YawRateReference:
    """Yaw-rate demand [rad/s] and its rate of change [rad/s^2] (feed-forward)."""

    rate: float
    accel: float = 0.0


class YawRateLoop:
    """PI + feed-forward yaw-rate controller: ``compute(measured_rate, reference, t)``."""

    def __init__(self, cfg: YawLoopConfig, vehicle: Vehicle, torque_limit: float) -> None:
        """``torque_limit`` [N m]: the largest couple allocation can make."""
        self.cfg = cfg
        self.inertia = vehicle.inertia.yaw_rolling
        self.torque_limit = torque_limit
        self.reset(None)

    def reset(self, state: float | None) -> None:
        """Clear the integrator (``state`` is unused: the loop has no other memory)."""
        self.integral = 0.0
        self._t: float | None = None

    def compute(self, measurement: float, reference: YawRateReference,
                t: float) -> tuple[float, Status]:
        """Yaw torque [N m] for the measured yaw rate [rad/s] at time t [s]; never raises."""
        vals = (measurement, reference.rate, reference.accel, t)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in vals):
            self._t = None
            return 0.0, Status(ok=False, reason="bad input: yaw rate, demand or time not finite")
        c = self.cfg
        dt = 0.0 if self._t is None else min(max(t - self._t, 0.0), 0.1)
        self._t = t
        err = reference.rate - measurement
        ff = (self.inertia * reference.accel
              + c.resistance_estimate * math.tanh(reference.rate / c.resistance_smoothing)
              + c.damping_estimate * reference.rate)
        raw = ff + c.kp * err + c.ki * self.integral
        sat = abs(raw) >= self.torque_limit
        # integrate unless that drives further into saturation
        if not (sat and err * raw > 0):
            self.integral += err * dt
            if c.ki > 0:
                lim = c.integral_limit / c.ki
                self.integral = min(max(self.integral, -lim), lim)
        out = ff + c.kp * err + c.ki * self.integral
        if abs(out) > self.torque_limit:
            out = math.copysign(self.torque_limit, out)
            return out, Status(ok=True, saturated=("yaw_torque",))
        return out, Status()
