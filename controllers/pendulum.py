"""Transition dynamics: the inverted pendulum about the rim contact, Eq. 6.

I_p theta'' + m g l cos(theta) = tau + M_s, with l = H_g, I_p = I_c + m l^2 (the paper has
I_c = 0) and tau = (F1 + F4) H. theta = 0 lying flat, pi/2 upright.

M_s is the upright support of the horn gimbals (not in the paper; :class:`Support`): standing,
the vehicle rests on a footprint of width w (geometry.width_rolling), which holds it at pi/2
like a stiff spring (contact.support_stiffness, support_damping) whose moment cannot exceed the
weight's moment about the footprint edge, m g w/2. Once the tilt from upright passes
atan(w/2 / h) (h the centre of mass height upright) the CG is past the edge and the support is
gone; it comes back when theta reaches upright again (within contact.support_engage_angle, or
crossing pi/2). The plant (drivers/fake/plant.py) and the transition controller
(controllers/transition.py) both use this one model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rqd.config.vehicle import Vehicle

_HALF_PI = math.pi / 2.0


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


def angular_acceleration(vehicle: Vehicle, theta: float, tau: float,
                         support: float = 0.0) -> float:
    """theta'' [rad/s^2] under lift torque tau [N m] and support moment M_s [N m] (Eq. 6)."""
    return (tau + support - gravity_torque(vehicle, theta)) / pivot_inertia(vehicle)


def thrust_for_torque(vehicle: Vehicle, tau: float) -> float:
    """Total F1 + F4 [N] that makes tau [N m]."""
    return tau / vehicle.geometry.pivot_to_thrust


@dataclass(frozen=True, slots=True)
class Support:
    """The horn gimbals' upright support, as plain floats (cheap to call in a plant step)."""

    stiffness: float
    """k_s [N m/rad]: moment per radian of tilt from upright while engaged."""
    damping: float
    """c_s [N m s/rad]: moment per rad/s of theta rate while engaged."""
    limit: float
    """Largest support moment [N m]: m g w/2."""
    window: float
    """Tilt from upright [rad] beyond which the support lets go: atan(w/2 / h)."""
    engage: float
    """Tilt from upright [rad] within which a disengaged support takes hold again."""

    @classmethod
    def of(cls, vehicle: Vehicle, cg_height: float | None = None) -> Support:
        """The support of ``vehicle``; ``cg_height`` [m] is the centre of mass height upright
        (default geometry.pivot_to_cg, the controllers' estimate)."""
        h = vehicle.geometry.pivot_to_cg if cg_height is None else cg_height
        half_w = vehicle.geometry.width_rolling / 2.0
        cc = vehicle.contact
        return cls(stiffness=cc.support_stiffness, damping=cc.support_damping,
                   limit=vehicle.weight * half_w, window=math.atan2(half_w, h),
                   engage=cc.support_engage_angle)

    def torque(self, theta: float, rate: float, engaged: bool) -> float:
        """M_s [N m] (positive raises theta) at theta [rad], theta' [rad/s]: the spring-damper
        -k_s (theta - pi/2) - c_s theta' clipped to +-limit while engaged, else 0."""
        if not engaged:
            return 0.0
        ms = -self.stiffness * (theta - _HALF_PI) - self.damping * rate
        lim = self.limit
        return lim if ms > lim else (-lim if ms < -lim else ms)

    def engaged_after(self, engaged: bool, theta_before: float, theta_after: float) -> bool:
        """Whether the support holds after a step from theta_before to theta_after [rad]: an
        engaged support lets go beyond the window; a free one takes hold within ``engage`` of
        upright or when theta crosses pi/2."""
        d1 = theta_after - _HALF_PI
        if engaged:
            return abs(d1) <= self.window
        d0 = theta_before - _HALF_PI
        return abs(d1) < self.engage or (d0 <= 0.0 <= d1) or (d1 <= 0.0 <= d0)


def support_limit(vehicle: Vehicle) -> float:
    """m g w/2 [N m]: the largest moment the upright support can carry."""
    return Support.of(vehicle).limit


def support_window(vehicle: Vehicle) -> float:
    """atan(w/2 / l) [rad]: tilt from upright at which the support lets go."""
    return Support.of(vehicle).window


def support_torque(vehicle: Vehicle, theta: float, theta_rate: float, engaged: bool) -> float:
    """M_s [N m] of :class:`Support` at theta [rad], theta' [rad/s]."""
    return Support.of(vehicle).torque(theta, theta_rate, engaged)
