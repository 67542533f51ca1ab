"""A small rigid-body stand-in for the plant, implementing the PlantPort the fake FC uses.

Point mass plus attitude dynamics from four rotor thrusts (Eq. 1 via controllers.rotor, the X
geometry via controllers.mixer), first-order motor lag, linear drag, a flat floor at which the
vehicle rests level on its wheel face, and a battery with a linear voltage drop. World ENU,
body FLU, like the real plant (drivers/fake/plant.py), which :func:`make_plant` prefers.
"""

from __future__ import annotations

import math
import os

import numpy as np

from rqd.config import Config
from rqd.controllers.mixer import rotor_positions
from rqd.controllers.rotor import drag_torque, thrust
from rqd.drivers.fake.ports import F64, PlantPort


def _qmul(a: F64, b: F64) -> F64:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rot(q: F64) -> F64:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class StubPlant:
    """Rigid body with four rotors over a floor. Units SI, world ENU, body FLU."""

    def __init__(self, cfg: Config, *, z0: float | None = None, yaw: float = 0.0,
                 dt: float | None = None, voltage: float = 16.4) -> None:
        v = cfg.vehicle
        self.cfg = cfg
        self.rest_height = v.geometry.width_rolling / 2.0
        self._t = 0.0
        self.dt = dt if dt is not None else 1.0 / cfg.fakes.plant_rate
        self.p = np.array([0.0, 0.0, self.rest_height if z0 is None else z0])
        self.v = np.zeros(3)
        self.q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        self.w = np.zeros(3)
        self.omega = np.zeros(4)
        self.omega_cmd = np.zeros(4)
        self.j = np.array([v.inertia.ixx, v.inertia.iyy, v.inertia.izz])
        self.pos = rotor_positions(v)
        self.spin = np.asarray(v.rotor.spin, dtype=float)
        self.v0 = voltage
        self.drained_mah = 0.0
        self.mah = 0.0
        self.current = 0.0

    # PlantPort -------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Plant time [s]."""
        return self._t

    def set_rotor_commands(self, omega: F64) -> None:
        """Commanded signed rotor speeds [rad/s]."""
        self.omega_cmd = np.asarray(omega, dtype=float).copy()

    def rotor_speeds(self) -> F64:
        """Actual rotor speeds [rad/s]."""
        return self.omega.copy()

    def set_servo_torque(self, tau: float) -> None:
        """Unused by the FC tests."""

    def servo_speed(self) -> float:
        """No wheel here [rad/s]."""
        return 0.0

    def servo_angle(self) -> float:
        """No wheel here [rad]."""
        return 0.0

    def position(self) -> F64:
        """ENU [m]."""
        return self.p.copy()

    def velocity(self) -> F64:
        """ENU [m/s]."""
        return self.v.copy()

    def attitude(self) -> F64:
        """Quaternion body FLU -> world ENU [w, x, y, z]."""
        return self.q.copy()

    def body_rates(self) -> F64:
        """FLU [rad/s]."""
        return self.w.copy()

    def battery_voltage(self) -> float:
        """Terminal voltage [V]: linear in charge drawn, with sag."""
        return self.v0 - 0.002 * self.consumed_mah() - 0.01 * self.current

    def battery_current(self) -> float:
        """Pack current [A]."""
        return self.current

    def consumed_mah(self) -> float:
        """Charge drawn [mAh] (including what a test drained)."""
        return self.mah + self.drained_mah

    def on_ground(self) -> bool:
        """Resting on the floor."""
        return bool(self.p[2] <= self.rest_height + 1e-6)

    def drain_battery(self, mah: float) -> None:
        """Fault hook: take charge out of the pack [mAh]."""
        self.drained_mah += mah

    def step(self, dt: float) -> None:
        """Advance by dt [s] in fixed sub-steps."""
        n = max(1, round(dt / self.dt))
        h = dt / n
        for _ in range(n):
            self._step(h)

    def _step(self, h: float) -> None:
        r = self.cfg.vehicle.rotor
        m = self.cfg.vehicle.mass
        g = self.cfg.vehicle.gravity
        self.omega += (self.omega_cmd - self.omega) * (h / r.time_constant)
        f = thrust(r, self.omega)
        tq = np.array([self.pos[:, 1] @ f, -(self.pos[:, 0] @ f),
                       float(np.sum(-self.spin * drag_torque(r, self.omega)))])
        rot = _rot(self.q)
        acc = rot[:, 2] * (f.sum() / m) - np.array([0, 0, g]) - r.drag_coefficient * self.v / m
        w, jw = self.w, self.j * self.w
        gyro = np.array([w[1] * jw[2] - w[2] * jw[1], w[2] * jw[0] - w[0] * jw[2],
                         w[0] * jw[1] - w[1] * jw[0]])
        wd = (tq - gyro) / self.j
        self.v += acc * h
        self.w += wd * h
        self.p += self.v * h
        dq = _qmul(self.q, np.array([0.0, *(0.5 * self.w * h)]))
        self.q = self.q + dq
        self.q /= np.linalg.norm(self.q)
        if self.p[2] <= self.rest_height:
            # resting flat: the floor carries the weight, friction stops sliding, the wheel
            # face holds the body level (yaw kept)
            self.p[2] = self.rest_height
            if self.v[2] < 0:
                self.v[2] = 0.0
            self.v[:2] *= 0.5
            yaw = math.atan2(2 * (self.q[0] * self.q[3] + self.q[1] * self.q[2]),
                             1 - 2 * (self.q[2] ** 2 + self.q[3] ** 2))
            self.q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
            self.w[:2] = 0.0
        power = float(np.sum(np.abs(f) * 15.0)) + 12.0
        self.current = power / max(self.battery_voltage(), 1.0)
        self.mah += self.current * h / 3.6
        self._t += h


def make_plant(cfg: Config, **kw: float) -> PlantPort:
    """The plant the FC tests run against: the real one (drivers/fake/plant.py) when it
    imports, this stub when it does not or when RQD_TEST_PLANT=stub."""
    if os.environ.get("RQD_TEST_PLANT", "real") != "stub":
        try:
            from rqd.drivers.fake.plant import Plant
        except ImportError:
            pass
        else:
            if not kw:
                return Plant(cfg.vehicle, rate=cfg.fakes.plant_rate, seed=cfg.fakes.seed)
    return StubPlant(cfg, **kw)  # type: ignore[arg-type, unused-ignore]
