"""The fake motion-capture system: poses of the plant with the sensor model of
``[fakes.sensors]`` (rate, latency, position and angle noise), and fault hooks (dropout, an
outlier), as a mocap bridge (Vicon, OptiTrack, VRPN) would publish them on ``rqd/<vid>/mocap``.

Pure: :meth:`MocapSensor.poll` is called with the plant at its own time; what it returns is
what arrives at the receiver by then, each as ``(arrival time [s], sample)``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rqd.config.runtime import Sensors
from rqd.config.truth import Truth
from rqd.controllers.estimator import MocapSample
from rqd.controllers.frames import enu_to_ned, euler_from_quat, qmul, quat_enu_flu_to_ned_frd
from rqd.drivers.fake.sensors import SensedPlant

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def mocap_payload(s: MocapSample) -> dict[str, Any]:
    """The JSON object of the ``rqd/<vid>/mocap`` key (``rqd.controllers.estimator.parse_mocap``
    reads it back): capture time [s, sender clock], position ENU [m], quaternion [w, x, y, z]
    body FLU -> world ENU."""
    return {"t": s.t, "position": list(s.position), "orientation": list(s.orientation)}


def vision_message(s: MocapSample, time_usec: int) -> Any:
    """The VISION_POSITION_ESTIMATE a mocap sample makes (NED position, FRD->NED Euler angles),
    as MAVSDK's mocap plugin sends it (no covariance)."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    n, e, d = enu_to_ned(s.position)
    roll, pitch, yaw = euler_from_quat(quat_enu_flu_to_ned_frd(s.orientation))
    return mav.MAVLink_vision_position_estimate_message(
        time_usec, n, e, d, roll, pitch, yaw, [math.nan] + [0.0] * 20, 0)


def _small_rotation(q: Quat, e: Vec3) -> Quat:
    """q turned by the small body-frame rotation vector e [rad]."""
    ang = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if ang < 1e-15:
        return q
    k = math.sin(ang / 2) / ang
    r = qmul(q, (math.cos(ang / 2), e[0] * k, e[1] * k, e[2] * k))
    n = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])
    return (r[0] / n, r[1] / n, r[2] / n, r[3] / n)


@dataclass
class MocapFaults:
    """Fault hooks [s, plant time]: no samples during [drop_from, drop_until); one sample
    displaced by ``outlier`` [m] along x at the first capture after ``outlier_at``; during
    [frozen_from, frozen_until) every sample repeats the pose of the window's first capture
    with fresh stamps (a tracker stuck on a lost rigid body); samples captured during
    [late_from, late_until) arrive ``late_by`` later than ``mocap_latency`` (a network that
    buffers), their stamps still the capture time."""

    drop_from: float = math.inf
    drop_until: float = math.inf
    outlier_at: float = math.inf
    outlier: float = 0.0
    frozen_from: float = math.inf
    frozen_until: float = math.inf
    late_from: float = math.inf
    late_until: float = math.inf
    late_by: float = 0.0


class MocapSensor:
    """Motion capture of one plant: samples at ``mocap_rate`` [Hz], delivered
    ``mocap_latency`` [s] after capture, with white position [m] and angle [rad] noise.
    ``truth`` (:class:`rqd.config.truth.Truth`) makes the true latency
    ``mocap_latency + mocap_latency_offset`` plus a per-sample delay uniform in
    [0, ``mocap_jitter``] (arrivals stay in capture order, as over one TCP stream)."""

    def __init__(self, cfg: Sensors, seed: int = 0, clock_offset: float = 0.0,
                 stamp_clock: Callable[[], float] | None = None,
                 truth: Truth | None = None) -> None:
        self.cfg = cfg
        tr = truth if truth is not None else Truth()
        self.latency = max(0.0, cfg.mocap_latency + tr.mocap_latency_offset)
        """The true latency [s] (the jitter comes on top)."""
        self.jitter = tr.mocap_jitter
        self._last_arrival = -math.inf
        self.period = 1.0 / cfg.mocap_rate
        self.clock_offset = clock_offset
        """Added to the capture time in the stamps (a sender clock that is not the plant's)."""
        self.stamp_clock = stamp_clock
        """The sender's clock [s] the stamps are read from at capture (a real mocap system's
        steady clock), instead of the plant's time plus ``clock_offset``: a plant that falls
        behind real time under load then looks like a late sender, not a jumping clock."""
        self.faults = MocapFaults()
        self._rng = np.random.default_rng(seed + 7919)
        self._next = 0.0
        self._queue: deque[tuple[float, MocapSample]] = deque()
        self._frozen: tuple[tuple[float, float, float], Quat] | None = None
        self.captured = 0

    def poll(self, plant: SensedPlant) -> list[tuple[float, MocapSample]]:
        """Capture if due at ``plant.t``; return the samples that have arrived by then."""
        now = plant.t
        if now + 1e-9 >= self._next:
            self._next = max(self._next + self.period, now - self.period)
            f = self.faults
            if not f.drop_from <= now < f.drop_until:
                self._capture(plant, now)
        out: list[tuple[float, MocapSample]] = []
        q = self._queue
        while q and q[0][0] <= now + 1e-9:
            out.append(q.popleft())
        return out

    def _capture(self, plant: SensedPlant, now: float) -> None:
        c, rng = self.cfg, self._rng
        p = plant.position()
        n = rng.standard_normal(6)
        sp, sa = c.mocap_position_noise, c.mocap_angle_noise
        x = float(p[0]) + float(n[0]) * sp
        y = float(p[1]) + float(n[1]) * sp
        z = float(p[2]) + float(n[2]) * sp
        if now >= self.faults.outlier_at:
            x += self.faults.outlier
            self.faults.outlier_at = math.inf
        a = plant.attitude()
        q = _small_rotation((float(a[0]), float(a[1]), float(a[2]), float(a[3])),
                            (float(n[3]) * sa, float(n[4]) * sa, float(n[5]) * sa))
        f = self.faults
        if f.frozen_from <= now < f.frozen_until:
            if self._frozen is None:
                self._frozen = ((x, y, z), q)
            (x, y, z), q = self._frozen
        else:
            self._frozen = None
        self.captured += 1
        stamp = self.stamp_clock() if self.stamp_clock is not None else now + self.clock_offset
        late = f.late_by if f.late_from <= now < f.late_until else 0.0
        arrival = now + self.latency + late
        if self.jitter > 0.0:
            arrival = max(self._last_arrival, arrival + float(rng.uniform(0.0, self.jitter)))
            self._last_arrival = arrival
        self._queue.append((arrival, MocapSample(stamp, (x, y, z), q)))
