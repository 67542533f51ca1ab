"""Test helpers for the servo tests: a stand-in wheel plant (not the real plant).

A wheel spinning on its axle: inertia reflected to the servo shaft, viscous and Coulomb
friction, driven through the gear model. Implements only the PlantPort methods the fake
servo uses.
"""

from __future__ import annotations

import math
import threading

from rqd.config.vehicle import Wheel
from rqd.controllers import wheel as gear
from rqd.runtime.procs import free_port  # noqa: F401 (re-exported for the tests)


class WheelPlant:
    """Wheel inertia ``inertia`` [kg m^2] at the wheel, friction at the wheel."""

    def __init__(self, wheel: Wheel, inertia: float = 0.0097, viscous: float = 0.002,
                 coulomb: float = 0.005, voltage: float = 16.0, external: float = 0.0,
                 locked: bool = False) -> None:
        self.wheel = wheel
        self.inertia = inertia
        self.viscous = viscous
        self.coulomb = coulomb
        self.voltage = voltage
        self.t = 0.0
        self.omega_w = 0.0
        """wheel speed [rad/s]"""
        self.theta_w = 0.0
        self.tau_s = 0.0
        self.external = external
        self.locked = locked
        """wheel held still (against a wall)"""
        """external load torque at the wheel [N m]"""
        self.lock = threading.Lock()

    def set_servo_torque(self, tau: float) -> None:
        self.tau_s = tau

    def servo_speed(self) -> float:
        return gear.servo_speed(self.wheel, self.omega_w)

    def servo_angle(self) -> float:
        return gear.servo_speed(self.wheel, self.theta_w)

    def battery_voltage(self) -> float:
        return self.voltage

    def step(self, dt: float) -> None:
        n = max(1, math.ceil(dt / 0.0005))
        h = dt / n
        if self.locked:
            self.omega_w = 0.0
            self.t += dt
            return
        for _ in range(n):
            drive = gear.wheel_torque(self.wheel, self.tau_s) + self.external
            fric = self.viscous * self.omega_w
            if abs(self.omega_w) > 1e-3:
                fric += math.copysign(self.coulomb, self.omega_w)
            elif abs(drive) <= self.coulomb:
                self.omega_w = 0.0
                self.t += h
                continue
            self.omega_w += (drive - fric) / self.inertia * h
            self.theta_w += self.omega_w * h
            self.t += h


