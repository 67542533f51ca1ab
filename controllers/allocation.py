"""Allocation: controller demands -> actuator commands (wheel servo, four rotor thrusts).

- :func:`wheel_command`: the MPC's acceleration -> tractive force (effective mass
  m + I_wheel/R_w^2, plus feed-forward of rolling resistance and gimbal drag), wheel torque,
  servo torque, phase current and servo speed (Eq. 3 through :mod:`rqd.controllers.wheel`),
  clipped to the current and speed limits.
- :func:`yaw_thrusts`: a yaw torque -> four signed thrusts while upright (Eq. 9). The wrench
  map W (3x4) of :func:`rqd.controllers.mixer.rolling_wrench` gives [yaw, lateral, tipping];
  the allocation is the closed form F = W^+ [tau, 0, 0] = -tau/(4a) [1, 1, -1, -1] (the pure
  couple F1 = F2 = -F3 = -F4, two rotors in reversed spin). W's null space is
  [1, -1, 1, -1]: adding it raises one reversed rotor while lowering the other, so it cannot
  widen the range; when a rotor limit binds, the whole vector is scaled down (lateral force and
  tipping moment stay zero, the couple is reduced) and the saturation is reported.
- :func:`transition_thrusts`: a pivot torque -> F1 = F4 = tau / (2 H) (Eq. 6); negative
  torques use reversed spin of the same pair (the largest lever arm; rotors 2 and 3 sit on the
  same side of the pivot, so their forward thrust lifts, it cannot brake).
Saturation is always reported, never silent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rqd.config.vehicle import Vehicle
from rqd.controllers import mixer, wheel

F64 = NDArray[np.float64]
RESISTANCE_SMOOTHING = 0.01  # m/s: speed over which the Coulomb feed-forward changes sign


@dataclass(frozen=True)
class WheelCommand:
    """Wheel drive command. Forces in N, torques in N m, speeds in rad/s, current in A."""

    force: float
    wheel_torque: float
    servo_torque: float
    current: float
    servo_speed: float
    saturated: tuple[str, ...]


def resistance_force(vehicle: Vehicle, v: float) -> float:
    """Rolling resistance and gimbal drag the wheel must overcome at speed v [m/s] [N]."""
    w = vehicle.wheel
    return (w.rolling_resistance * vehicle.weight * math.tanh(v / RESISTANCE_SMOOTHING)
            + w.gimbal_drag * v)


def wheel_command(vehicle: Vehicle, accel: float, v: float,
                  v_next: float | None = None) -> WheelCommand:
    """Servo command for acceleration ``accel`` [m/s^2] at speed ``v`` [m/s].

    ``v_next`` [m/s] is the speed to command in speed mode (default v); torque and current
    are what torque mode needs.
    """
    if not all(math.isfinite(q) for q in (accel, v)):
        return WheelCommand(0.0, 0.0, 0.0, 0.0, 0.0, ("bad input",))
    sat: list[str] = []
    force = wheel.effective_mass(vehicle) * accel + resistance_force(vehicle, v)
    tau_w = wheel.torque_for_force(vehicle, force)
    tau_s = wheel.servo_torque(vehicle.wheel, tau_w)
    lim = wheel.servo_torque_limit(vehicle.wheel)
    if abs(tau_s) > lim:
        tau_s = math.copysign(lim, tau_s)
        tau_w = wheel.wheel_torque(vehicle.wheel, tau_s)
        force = wheel.wheel_force(vehicle, tau_w)
        sat.append("servo_torque")
    vn = v if v_next is None or not math.isfinite(v_next) else v_next
    w_s = wheel.servo_speed(vehicle.wheel, wheel.wheel_speed_for_ground(vehicle, vn))
    if abs(w_s) > vehicle.wheel.servo_speed_max:
        w_s = math.copysign(vehicle.wheel.servo_speed_max, w_s)
        sat.append("servo_speed")
    return WheelCommand(force=force, wheel_torque=tau_w, servo_torque=tau_s,
                        current=wheel.current_for_torque(vehicle.wheel, tau_s),
                        servo_speed=w_s, saturated=tuple(sat))


@dataclass(frozen=True)
class RotorThrusts:
    """Four signed thrusts [N] (negative: reversed spin) and which rotors hit a limit."""

    thrusts: F64
    saturated: tuple[str, ...]
    scale: float = 1.0
    """Factor applied to the demand to stay inside the limits (1: none)."""


def _limits(vehicle: Vehicle) -> tuple[float, float]:
    return vehicle.rotor.thrust_max, vehicle.rotor.thrust_rev_max


def max_couple(vehicle: Vehicle) -> float:
    """Largest pure yaw couple [N m] the rotors make while upright: 4 a min(F_max, F_rev)."""
    fmax, frev = _limits(vehicle)
    return 4.0 * vehicle.geometry.arm * min(fmax, frev)


def yaw_thrusts(vehicle: Vehicle, torque: float) -> RotorThrusts:
    """Signed thrusts making yaw torque ``torque`` [N m] (counter-clockwise positive, the sign
    of :func:`mixer.rolling_wrench`) with zero net sideways force and tipping moment."""
    if not math.isfinite(torque):
        return RotorThrusts(np.zeros(4), ("bad input",), 0.0)
    f = -torque / (4.0 * vehicle.geometry.arm) * _COUPLE
    return _scale_into_limits(vehicle, f)


_COUPLE = np.array([1.0, 1.0, -1.0, -1.0])  # the pure couple's thrust pattern
_COUPLE.flags.writeable = False


def _scale_into_limits(vehicle: Vehicle, f: F64) -> RotorThrusts:
    fmax, frev = _limits(vehicle)
    # on Python floats: numpy's per-call cost dominates on four numbers (same arithmetic)
    ratio = [x / fmax if x > 0 else (-x / frev if x < 0 else 0.0) for x in f.tolist()]
    worst = max(ratio)
    if worst <= 1.0:
        return RotorThrusts(f, ())
    s = 1.0 / worst
    names = tuple(f"rotor{i + 1}" for i in range(4) if ratio[i] >= worst * (1 - 1e-9))
    return RotorThrusts(f * s, names, s)


def yaw_wrench(vehicle: Vehicle, thrusts: F64) -> F64:
    """[yaw torque, lateral force, tipping moment] of signed thrusts (Eq. 9's wrench)."""
    return np.asarray(mixer.rolling_wrench(vehicle, thrusts), dtype=np.float64)


def transition_thrusts(vehicle: Vehicle, torque: float) -> RotorThrusts:
    """Thrusts of rotors 1 and 4 giving pivot torque ``torque`` [N m] (Eq. 6); 2 and 3 off."""
    if not math.isfinite(torque):
        return RotorThrusts(np.zeros(4), ("bad input",), 0.0)
    each = torque / (2.0 * vehicle.geometry.pivot_to_thrust)
    fmax, frev = _limits(vehicle)
    c = min(max(each, -frev), fmax)
    sat = ("rotor1", "rotor4") if c != each else ()
    return RotorThrusts(np.array([c, 0.0, 0.0, c]), sat, 1.0 if each == 0 else c / each)


def transition_torque_range(vehicle: Vehicle) -> tuple[float, float]:
    """(min, max) pivot torque [N m] rotors 1 and 4 can make (min is reversed spin)."""
    fmax, frev = _limits(vehicle)
    h = vehicle.geometry.pivot_to_thrust
    return -2.0 * frev * h, 2.0 * fmax * h
