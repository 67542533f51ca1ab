"""Frames and rotations, in one place: quaternions [w, x, y, z], ZYX Euler angles, and the
ENU/NED (world) and FLU/FRD (body) conventions. Plain floats for speed in the plant's and the
fakes' inner loops; every function is also fine on a tuple from numpy (``tuple(a)``).

rqd is world ENU and body FLU; MAVLink is world NED and body FRD. A quaternion q maps body
vectors into the world: v_world = q v_body q*.
"""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

_S2 = math.sqrt(0.5)
_Q_NED_ENU: Quat = (0.0, _S2, _S2, 0.0)  # 180 deg about (1, 1, 0) / sqrt 2
_Q_FLU_FRD: Quat = (0.0, 1.0, 0.0, 0.0)  # 180 deg about x


def qmul(a: Quat, b: Quat) -> Quat:
    """Hamilton product a b."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def qconj(q: Quat) -> Quat:
    """Conjugate (the inverse of a unit quaternion)."""
    return (q[0], -q[1], -q[2], -q[3])


def qnormalize(q: Quat) -> Quat:
    """q scaled to unit length, w >= 0 (the same rotation)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    s = (1.0 if q[0] >= 0 else -1.0) / n
    return (q[0] * s, q[1] * s, q[2] * s, q[3] * s)


def rotate(q: Quat, v: Vec3) -> Vec3:
    """v (body) in the world: q v q* for a unit quaternion q."""
    w, x, y, z = q
    vx, vy, vz = v
    tx = 2 * (y * vz - z * vy)
    ty = 2 * (z * vx - x * vz)
    tz = 2 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def rotation_matrix(q: Quat) -> tuple[Vec3, Vec3, Vec3]:
    """Rows of the rotation matrix of a unit quaternion (body -> world)."""
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def euler_from_quat(q: Quat) -> Vec3:
    """(roll, pitch, yaw) [rad], ZYX, of a unit quaternion."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_from_euler(roll: float, pitch: float, yaw: float) -> Quat:
    """Unit quaternion of ZYX Euler angles [rad]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def quat_about_x(a: float) -> Quat:
    """Rotation by a [rad] about x."""
    return (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)


def quat_about_z(a: float) -> Quat:
    """Rotation by a [rad] about z."""
    return (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))


def enu_to_ned(v: Vec3) -> Vec3:
    """A world vector ENU -> NED (its own inverse)."""
    return (v[1], v[0], -v[2])


ned_to_enu = enu_to_ned


def flu_to_frd(v: Vec3) -> Vec3:
    """A body vector FLU -> FRD (its own inverse)."""
    return (v[0], -v[1], -v[2])


frd_to_flu = flu_to_frd


def wrap_pi(a: float) -> float:
    """Angle wrapped to (-pi, pi] [rad]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi


def yaw_ned_to_enu(yaw_ned: float) -> float:
    """Heading clockwise from north [rad] -> yaw counter-clockwise from east [rad]."""
    return wrap_pi(math.pi / 2.0 - yaw_ned)


yaw_enu_to_ned = yaw_ned_to_enu


def quat_enu_flu_to_ned_frd(q: Quat) -> Quat:
    """Attitude body FLU -> world ENU  into  body FRD -> world NED (and back: an involution)."""
    r = qmul(qmul(_Q_NED_ENU, q), _Q_FLU_FRD)
    return r if r[0] >= 0 else (-r[0], -r[1], -r[2], -r[3])


quat_ned_frd_to_enu_flu = quat_enu_flu_to_ned_frd


def euler_frd_ned_to_flu_enu(roll: float, pitch: float, yaw: float) -> Vec3:
    """ZYX Euler angles of body FRD in NED -> of body FLU in ENU [rad]."""
    return wrap_pi(roll), wrap_pi(-pitch), yaw_ned_to_enu(yaw)
