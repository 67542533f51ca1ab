"""What the fakes need of the plant: the simulated vehicle's actuator inputs and sensor outputs.

The fake flight controller and the fake servomotor talk to the plant only through this
protocol, so their behaviour runs the same over sockets (``rqd fakes``) and in one process
(``rqd sim --fast``).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


class PlantPort(Protocol):
    """The plant as the fakes see it. Units SI; body frame FLU; world ENU."""

    @property
    def t(self) -> float:
        """Plant time [s]."""
        ...

    def set_rotor_commands(self, omega: F64) -> None:
        """Commanded signed rotor speeds [rad/s] (negative: reversed spin, 3D mode)."""
        ...

    def rotor_speeds(self) -> F64:
        """Actual signed rotor speeds [rad/s] after the motor lag."""
        ...

    def set_servo_torque(self, tau: float) -> None:
        """Torque the servo applies at its output shaft (before the gears) [N m]."""
        ...

    def servo_speed(self) -> float:
        """Servo output shaft speed relative to the frame [rad/s] (wheel speed times i)."""
        ...

    def servo_angle(self) -> float:
        """Servo output shaft angle [rad], unwrapped."""
        ...

    def position(self) -> F64:
        """Centre of mass in the world, ENU [m]."""
        ...

    def velocity(self) -> F64:
        """World velocity, ENU [m/s]."""
        ...

    def attitude(self) -> F64:
        """Quaternion [w, x, y, z] body FLU to world ENU."""
        ...

    def body_rates(self) -> F64:
        """Angular velocity in body FLU [rad/s]."""
        ...

    def battery_voltage(self) -> float:
        """Terminal voltage [V]."""
        ...

    def battery_current(self) -> float:
        """Pack current [A]."""
        ...

    def consumed_mah(self) -> float:
        """Charge drawn since start [mAh]."""
        ...

    def drain_battery(self, mah: float) -> None:
        """Fault hook: take ``mah`` [mAh] out of the battery at once."""
        ...

    def on_ground(self) -> bool:
        """True while any part touches the floor."""
        ...

    def step(self, dt: float) -> None:
        """Advance the physics by dt [s] (the plant subdivides to its own fixed step)."""
        ...
