"""What the controllers need, derived from a :class:`~rqd.pipeline.ports.Snapshot`: heading, the
pivot angle theta and its rate, yaw rate and ground speed. Pure.

Frames: the quaternion turns body FLU into world ENU. theta = atan2(y_b . up, z_b . up) is 0
lying flat (thrust axis up) and pi/2 upright (body y up, rotors 1 and 4 on top); past pi/2
the vehicle has overshot. Heading is the direction of body x on the floor (the rolling
direction upright, the nose flying), counter-clockwise from east.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rqd.controllers.frames import euler_from_quat, rotate
from rqd.pipeline.ports import Snapshot


@dataclass(frozen=True, slots=True)
class Estimate:
    """The vehicle's state as the controllers see it, at ``t`` [s]."""

    t: float
    x: float
    y: float
    z: float
    heading: float
    """[rad] direction of body x on the floor"""
    yaw_rate: float
    """[rad/s] about the world vertical"""
    theta: float
    """[rad] pivot angle, 0 flat, pi/2 upright"""
    theta_rate: float
    """[rad/s]"""
    speed: float
    """[m/s] rolling speed from the wheel (upright), else horizontal speed along body x"""
    roll: float
    pitch: float
    yaw: float
    theta_fresh: bool = True
    """False while theta is the raw attitude of a stalled source (the pivot-angle filter has
    had nothing for longer than its timeout): the transition controller then holds"""


def estimate(s: Snapshot, wheel_radius: float) -> Estimate | None:
    """The estimate, or None while pose or attitude is missing."""
    if s.pose is None or s.attitude is None:
        return None
    q = s.attitude.quaternion
    xb = rotate(q, (1.0, 0.0, 0.0))
    yb = rotate(q, (0.0, 1.0, 0.0))
    zb = rotate(q, (0.0, 0.0, 1.0))
    heading = math.atan2(xb[1], xb[0])
    theta = math.atan2(yb[2], zb[2])
    p, qr, r = s.attitude.rates
    # world angular velocity, vertical part; theta' is the rate about body x
    wz = rotate(q, (p, qr, r))[2]
    vx, vy, _ = s.pose.velocity
    if s.wheel is not None and abs(theta - math.pi / 2) < 0.5:
        speed = s.wheel.omega * wheel_radius
    else:
        speed = vx * math.cos(heading) + vy * math.sin(heading)
    roll, pitch, yaw = euler_from_quat(q)
    return Estimate(t=max(s.pose.t, s.attitude.t), x=s.pose.position[0], y=s.pose.position[1],
                    z=s.pose.position[2], heading=heading, yaw_rate=wz, theta=theta,
                    theta_rate=p, speed=speed, roll=roll, pitch=pitch, yaw=yaw)
