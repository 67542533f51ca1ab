"""External navigation in the fake flight controller: what ArduPilot's EKF3 does with
VISION_POSITION_ESTIMATE when it is the position source (VISO_TYPE = 1, EK3_SRC1_POSXY = 6).

The position the FC flies on is then the last vision position, captured ``VISO_DELAY_MS``
before it arrived, carried forward to now with the IMU-propagated velocity (the plant's
velocity here: the EKF's velocity from IMU and vision is good to a few mm/s). With no vision
for :data:`EXTNAV_TIMEOUT` the FC has no position: position modes are refused and, in the air,
the EKF failsafe lands the vehicle (FS_EKF_ACTION). Pure: times come in as arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

Vec3 = tuple[float, float, float]

EXTNAV_TIMEOUT = 0.5
"""Vision older than this [s] leaves the EKF without a position (EKF3 falls back to dead
reckoning for a short while, then declares the position lost)."""
POSITION_LIMIT = 10_000.0
"""A vision position farther than this from the origin [m] is refused (no indoor or outdoor
motion-capture volume is that big; MAVLink's int32 millimetre and 1e-7 degree fields overflow
at about 2000 km)."""
SOURCE_EXTNAV = 6
"""EK3_SRC1_POSXY / _POSZ / _YAW value for external navigation."""


@dataclass
class VisionFix:
    """A vision pose in NED [m] captured at ``t`` [s, FC clock]."""

    t: float
    ned: Vec3


class ExternalNav:
    """The FC's external-navigation position (see the module docstring)."""

    def __init__(self) -> None:
        self.fix: VisionFix | None = None
        self.received = 0
        self.refused = 0
        self.last_refusal = ""

    def receive(self, msg: Any, now: float, delay_s: float) -> None:
        """A VISION_POSITION_ESTIMATE (x, y, z NED [m]) that arrived at ``now`` [s]."""
        try:
            ned = (float(msg.x), float(msg.y), float(msg.z))
        except (AttributeError, TypeError, ValueError) as e:
            self.refused += 1
            self.last_refusal = f"unreadable: {e}"
            return
        if not all(math.isfinite(c) for c in ned):
            self.refused += 1
            self.last_refusal = f"non-finite position {ned}"
            return
        if max(abs(c) for c in ned) > POSITION_LIMIT:
            self.refused += 1
            self.last_refusal = f"position {ned} beyond {POSITION_LIMIT:g} m of the origin"
            return
        self.received += 1
        self.fix = VisionFix(now - max(0.0, delay_s), ned)

    def valid(self, now: float) -> bool:
        """A position is known at ``now`` [s]."""
        return self.fix is not None and now - self.fix.t <= EXTNAV_TIMEOUT

    def position(self, now: float, vel_ned: Vec3, z_truth: float, use_z: bool) -> Vec3 | None:
        """The position at ``now`` [s]: the fix carried forward with ``vel_ned`` [m/s]; the
        down axis from vision when ``use_z`` else ``z_truth`` (barometer) [m]. None when no
        valid fix."""
        f = self.fix
        if f is None or not self.valid(now):
            return None
        dt = max(0.0, now - f.t)
        n = f.ned[0] + vel_ned[0] * dt
        e = f.ned[1] + vel_ned[1] * dt
        d = f.ned[2] + vel_ned[2] * dt if use_z else z_truth
        return (n, e, d)
