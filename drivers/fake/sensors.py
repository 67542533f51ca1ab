"""Sensor models on top of the plant: what the real vehicle measures, with noise, rate, latency.

Channels (rates, noise and latency from ``cfg.fakes.sensors``):
  motion capture pose (default 100 Hz, 1 mm, 0.5 deg), IMU attitude, body rates and specific
  force, wheel speed (the servo's encoder), ESC RPM telemetry, battery voltage and current.
Each channel samples the plant's truth at its own rate and delivers the noisy measurement
``latency`` seconds later. Noise comes from one seeded numpy Generator, so a seed repeats.
:meth:`SensorSuite.poll` is called after plant steps (at any cadence at least as fast as the
fastest channel) and returns what has become available, oldest first.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from rqd.config import Config
from rqd.config.runtime import Sensors as SensorsConfig
from rqd.config.truth import Truth
from rqd.controllers.frames import qmul
from rqd.drivers.fake.ports import F64

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


class SensedPlant(Protocol):
    """What the sensors read from the plant (a subset of PlantPort)."""

    @property
    def t(self) -> float: ...
    def position(self) -> F64: ...
    def velocity(self) -> F64: ...
    def attitude(self) -> F64: ...
    def body_rates(self) -> F64: ...
    def rotor_speeds(self) -> F64: ...
    def servo_speed(self) -> float: ...
    def battery_voltage(self) -> float: ...
    def battery_current(self) -> float: ...
    def consumed_mah(self) -> float: ...


@dataclass(frozen=True)
class MocapPose:
    """Motion-capture pose: sample time [s], position ENU [m], quaternion body->world."""

    t: float
    position: Vec3
    attitude: Quat


@dataclass(frozen=True)
class ImuSample:
    """IMU: sample time [s], attitude quaternion, body rates FLU [rad/s], specific force
    FLU [m/s^2] (reads +g up at rest)."""

    t: float
    attitude: Quat
    rates: Vec3
    accel: Vec3


@dataclass(frozen=True)
class WheelSpeed:
    """Servo encoder: sample time [s], servo output speed [rad/s]."""

    t: float
    servo_speed: float


@dataclass(frozen=True)
class EscTelemetry:
    """ESC telemetry: sample time [s], mechanical rotor speed of each rotor [rpm] (unsigned)."""

    t: float
    rpm: tuple[float, float, float, float]


@dataclass(frozen=True)
class BatteryReading:
    """Battery monitor: sample time [s], voltage [V], current [A], consumed charge [mAh]."""

    t: float
    voltage: float
    current: float
    consumed_mah: float


Measurement = MocapPose | ImuSample | WheelSpeed | EscTelemetry | BatteryReading


def _perturb(q: Quat, e: F64) -> Quat:
    """q rotated by the small body-frame rotation vector e [rad]."""
    ang = math.sqrt(float(e @ e))
    if ang < 1e-15:
        return q
    s = math.sin(ang / 2) / ang
    r = qmul(q, (math.cos(ang / 2), float(e[0]) * s, float(e[1]) * s, float(e[2]) * s))
    n = math.sqrt(sum(c * c for c in r))
    return (r[0] / n, r[1] / n, r[2] / n, r[3] / n)


class _Channel:
    def __init__(self, rate: float, latency: float) -> None:
        self.period = 1.0 / rate
        self.latency = latency
        self.next_t = 0.0
        self.queue: deque[tuple[float, Measurement]] = deque()


class SensorSuite:
    """All sensors of the vehicle, sampling a plant. ``gravity`` [m/s^2] is the IMU's gravity
    model (the vehicle config's); ``seed`` seeds the noise; ``truth`` adds its gyro and
    accelerometer biases (body FLU) to the IMU's readings."""

    def __init__(self, cfg: SensorsConfig, *, gravity: float, seed: int = 0,
                 truth: Truth | None = None) -> None:
        self.cfg = cfg
        tr = truth if truth is not None else Truth()
        self._gyro_bias = np.array(tr.gyro_bias, dtype=float)
        self._accel_bias = np.array(tr.accel_bias, dtype=float)
        self._g = gravity
        self._rng = np.random.default_rng(seed)
        self._mocap = _Channel(cfg.mocap_rate, cfg.mocap_latency)
        self._imu = _Channel(cfg.imu_rate, cfg.imu_latency)
        self._wheel = _Channel(cfg.wheel_speed_rate, cfg.wheel_speed_latency)
        self._esc = _Channel(cfg.esc_rate, cfg.esc_latency)
        self._bat = _Channel(cfg.battery_rate, cfg.battery_latency)
        self._last_v: tuple[float, F64] | None = None

    def poll(self, plant: SensedPlant) -> list[Measurement]:
        """Sample the channels that are due at ``plant.t`` and return the delivered ones."""
        now = plant.t
        eps = 1e-9
        c = self.cfg
        rng = self._rng
        ch = self._mocap
        if now + eps >= ch.next_t:
            p = plant.position() + rng.standard_normal(3) * c.mocap_position_noise
            q = _perturb(tuple(float(x) for x in plant.attitude()),  # type: ignore[arg-type]
                         rng.standard_normal(3) * c.mocap_angle_noise)
            self._push(ch, now, MocapPose(now, (float(p[0]), float(p[1]), float(p[2])), q))
        ch = self._imu
        if now + eps >= ch.next_t:
            q = _perturb(tuple(float(x) for x in plant.attitude()),  # type: ignore[arg-type]
                         rng.standard_normal(3) * c.attitude_noise)
            w = plant.body_rates() + self._gyro_bias + rng.standard_normal(3) * c.gyro_noise
            acc = (self._specific_force(plant, now) + self._accel_bias
                   + rng.standard_normal(3) * c.accel_noise)
            self._push(ch, now, ImuSample(now, q, (float(w[0]), float(w[1]), float(w[2])),
                                          (float(acc[0]), float(acc[1]), float(acc[2]))))
        ch = self._wheel
        if now + eps >= ch.next_t:
            ws = plant.servo_speed() + float(rng.standard_normal()) * c.wheel_speed_noise
            self._push(ch, now, WheelSpeed(now, ws))
        ch = self._esc
        if now + eps >= ch.next_t:
            rpm = np.abs(plant.rotor_speeds()) * (60.0 / (2 * math.pi))
            rpm = np.maximum(rpm + rng.standard_normal(4) * c.esc_rpm_noise, 0.0)
            self._push(ch, now, EscTelemetry(now, (float(rpm[0]), float(rpm[1]),
                                                   float(rpm[2]), float(rpm[3]))))
        ch = self._bat
        if now + eps >= ch.next_t:
            v = plant.battery_voltage() + float(rng.standard_normal()) * c.voltage_noise
            i = plant.battery_current() + float(rng.standard_normal()) * c.current_noise
            self._push(ch, now, BatteryReading(now, v, i, plant.consumed_mah()))
        out: list[tuple[float, Measurement]] = []
        for chan in (self._mocap, self._imu, self._wheel, self._esc, self._bat):
            while chan.queue and chan.queue[0][0] <= now + eps:
                out.append(chan.queue.popleft())
        out.sort(key=lambda x: x[0])
        return [m for _, m in out]

    @staticmethod
    def _push(ch: _Channel, now: float, m: Measurement) -> None:
        ch.queue.append((now + ch.latency, m))
        ch.next_t += ch.period
        if ch.next_t <= now:  # polled too slowly: skip the missed samples
            ch.next_t = now + ch.period

    def _specific_force(self, plant: SensedPlant, now: float) -> F64:
        """Body-frame specific force from the change of velocity since the last IMU sample."""
        v = plant.velocity()
        a = np.zeros(3)
        if self._last_v is not None and now > self._last_v[0]:
            a = (v - self._last_v[1]) / (now - self._last_v[0])
        self._last_v = (now, v)
        w, x, y, z = (float(c) for c in plant.attitude())
        rt = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)],
                       [2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)],
                       [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]])
        out: F64 = rt @ (a + np.array([0.0, 0.0, self._g]))
        return out

    @classmethod
    def from_config(cls, cfg: Config) -> SensorSuite:
        """Sensors from a whole :class:`rqd.config.Config` (fakes.sensors, seed, gravity)."""
        return cls(cfg.fakes.sensors, gravity=cfg.vehicle.gravity, seed=cfg.fakes.seed,
                   truth=cfg.fakes.truth)
