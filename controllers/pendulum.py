"""Transition dynamics: the inverted pendulum about the rim contact, Eq. 6.

I_p theta'' + m g l cos(theta) = tau, with l = H_g, I_p = I_c + m l^2 (the paper has I_c = 0)
and tau = (F1 + F4) H. theta = 0 lying flat, pi/2 upright.
"""

from __future__ import annotations

import math

from rqd.config.vehicle import Vehicle


def pivot_inertia(vehicle: Vehicle) -> float:
    """I_p = I_c + m l^2 [kg m^2] about the rim contact."""
    l_ = vehicle.geometry.pivot_to_cg
    return vehicle.inertia.body_about_cg + vehicle.mass * l_ * l_


def gravity_torque(vehicle: Vehicle, theta: float) -> float:
    """m g l cos(theta) [N m]: the torque gravity applies against lifting."""
    return vehicle.weight * vehicle.geometry.pivot_to_cg * math.cos(theta)


def lift_torque(vehicle: Vehicle, f1: float, f4: float) -> float:
    """tau = (F1 + F4) H [N m] from the thrusts of rotors 1 and 4 [N]."""
    return (f1 + f4) * vehicle.geometry.pivot_to_thrust


def angular_acceleration(vehicle: Vehicle, theta: float, tau: float) -> float:
    """theta'' [rad/s^2] under lift torque tau [N m] (Eq. 6)."""
    return (tau - gravity_torque(vehicle, theta)) / pivot_inertia(vehicle)


def thrust_for_torque(vehicle: Vehicle, tau: float) -> float:
    """Total F1 + F4 [N] that makes tau [N m]."""
    return tau / vehicle.geometry.pivot_to_thrust
