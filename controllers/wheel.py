"""Wheel drive through the bevel gears, Eq. 3 with the paper's torque slip fixed.

Eq. 3 as printed says tau_w = tau_s / i, which with w_w = w_s / i would create power. The
power-consistent model used here: w_w = w_s / i and tau_w = eta_g * i * tau_s, so that the
wheel's mechanical power is eta_g times the servo's (P_w = tau_w w_w = eta_g tau_s w_s).
v = w_w R_w and F_w = tau_w / R_w. The servo carries current, not torque: tau_s = k_t iq.
"""

from __future__ import annotations

from rqd.config.vehicle import Vehicle, Wheel


def wheel_speed(wheel: Wheel, servo_speed: float) -> float:
    """Wheel speed w_w [rad/s] from servo output speed w_s [rad/s]."""
    return servo_speed / wheel.gear_ratio


def servo_speed(wheel: Wheel, wheel_speed_: float) -> float:
    """Servo output speed w_s [rad/s] for wheel speed w_w [rad/s]."""
    return wheel_speed_ * wheel.gear_ratio


def wheel_torque(wheel: Wheel, servo_torque: float) -> float:
    """Wheel torque tau_w [N m] from servo torque tau_s [N m]: eta_g * i * tau_s."""
    return wheel.gear_efficiency * wheel.gear_ratio * servo_torque


def servo_torque(wheel: Wheel, wheel_torque_: float) -> float:
    """Servo torque tau_s [N m] needed for wheel torque tau_w [N m]."""
    return wheel_torque_ / (wheel.gear_efficiency * wheel.gear_ratio)


def ground_speed(vehicle: Vehicle, wheel_speed_: float) -> float:
    """Rolling speed v [m/s] = w_w R_w."""
    return wheel_speed_ * vehicle.geometry.wheel_radius


def wheel_speed_for_ground(vehicle: Vehicle, v: float) -> float:
    """Wheel speed w_w [rad/s] for rolling speed v [m/s]."""
    return v / vehicle.geometry.wheel_radius


def wheel_force(vehicle: Vehicle, wheel_torque_: float) -> float:
    """Tractive force F_w [N] = tau_w / R_w."""
    return wheel_torque_ / vehicle.geometry.wheel_radius


def torque_for_force(vehicle: Vehicle, force: float) -> float:
    """Wheel torque tau_w [N m] for tractive force F_w [N]."""
    return force * vehicle.geometry.wheel_radius


def effective_mass(vehicle: Vehicle) -> float:
    """Mass [kg] the tractive force accelerates: m + I_wheel / R_w^2."""
    r = vehicle.geometry.wheel_radius
    return vehicle.mass + vehicle.inertia.wheel_spin / (r * r)


def current_for_torque(wheel: Wheel, servo_torque_: float) -> float:
    """Servo phase current iq [A] for servo torque [N m] (tau_s = k_t iq)."""
    return servo_torque_ / wheel.torque_constant


def torque_for_current(wheel: Wheel, current: float) -> float:
    """Servo torque [N m] from phase current iq [A]."""
    return wheel.torque_constant * current


def servo_torque_limit(wheel: Wheel) -> float:
    """Largest servo torque [N m] the current limit allows."""
    return wheel.torque_constant * wheel.current_limit
