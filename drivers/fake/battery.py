"""The simulated battery and the vehicle's electrical power model.

Battery: a LiPo pack (config ``vehicle.battery``): open-circuit voltage against state of
charge (piecewise linear through the config curve, per cell times cells), a series internal
resistance that sags the terminal voltage under load, and the charge drawn in mAh.

Power (config ``vehicle.power``), all in W:
  avionics + flight controller + servo-driver idle
  + servo: mechanical output / servo_efficiency + copper loss I^2 R (I = tau_s / k_t)
  + rotors: per rotor, induced power from momentum theory |F|^1.5 / sqrt(2 rho A) over the
    rotor efficiency, plus the copper loss I^2 R of motor, ESC and leads, plus an idle draw
    while the rotor spins. The motor current is the shaft torque over the torque constant,
    I = k_m w^2 / k_t (Eq. 1's drag torque; k_t = 60 / (2 pi K_v)), so the copper loss grows
    with torque squared, i.e. with thrust squared: small at hover, a large share near full
    thrust, which is why hard manual flying costs more than its mean thrust suggests.
The rotor efficiency lumps the propeller figure of merit with the motor's iron and the ESC's
switching losses (everything but copper).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rqd.config.vehicle import Battery as BatteryConfig
from rqd.config.vehicle import Power, Vehicle


@dataclass(frozen=True)
class PowerModel:
    """Precomputed constants of the electrical power model (from ``vehicle.power``)."""

    base_w: float
    """Avionics + flight controller + servo idle [W]."""
    servo_efficiency: float
    winding_resistance: float
    torque_constant: float
    induced_factor: float
    """1 / (sqrt(2 rho A) * rotor_efficiency) [W / N^1.5]."""
    rotor_idle_w: float
    rotor_idle_speed: float
    copper_factor: float = 0.0
    """Per-rotor copper loss per speed^4, R (k_m / k_t)^2 [W / (rad/s)^4]."""
    rotor_torque_constant: float = math.inf
    """Rotor motor k_t = 60 / (2 pi K_v) [N m/A]."""
    rotor_drag_coefficient: float = 0.0
    """k_m of Eq. 1 [N m/(rad/s)^2]."""

    @staticmethod
    def from_vehicle(vehicle: Vehicle) -> PowerModel:
        """Build the model from the vehicle config."""
        p: Power = vehicle.power
        area = math.pi * (p.prop_diameter / 2.0) ** 2
        k_t = 60.0 / (2.0 * math.pi * p.motor_kv)
        k_m = vehicle.rotor.k_m
        return PowerModel(
            base_w=p.avionics_w + p.flight_controller_w + p.servo_idle_w,
            servo_efficiency=p.servo_efficiency,
            winding_resistance=vehicle.wheel.winding_resistance,
            torque_constant=vehicle.wheel.torque_constant,
            induced_factor=1.0 / (math.sqrt(2.0 * p.air_density * area) * p.rotor_efficiency),
            rotor_idle_w=p.rotor_idle_w,
            rotor_idle_speed=p.rotor_idle_speed,
            copper_factor=p.rotor_resistance * (k_m / k_t) ** 2,
            rotor_torque_constant=k_t,
            rotor_drag_coefficient=k_m)

    def servo_power(self, servo_torque: float, servo_speed: float) -> float:
        """Servo electrical draw beyond idle [W] for torque [N m] at speed [rad/s]."""
        mech = servo_torque * servo_speed
        cur = servo_torque / self.torque_constant
        return max(mech, 0.0) / self.servo_efficiency + cur * cur * self.winding_resistance

    def rotor_current(self, speed: float) -> float:
        """One rotor's motor (phase) current [A] at signed speed [rad/s]: k_m w^2 / k_t."""
        return self.rotor_drag_coefficient * speed * speed / self.rotor_torque_constant

    def rotor_copper_w(self, speed: float) -> float:
        """One rotor's copper loss [W] at signed speed [rad/s]: R (k_m w^2 / k_t)^2."""
        w2 = speed * speed
        return self.copper_factor * w2 * w2

    def rotor_power(self, thrust: float, speed: float) -> float:
        """One rotor's electrical draw [W] at signed thrust [N] and signed speed [rad/s]."""
        if abs(speed) < self.rotor_idle_speed:
            return 0.0
        f = abs(thrust)
        w2 = speed * speed
        return self.rotor_idle_w + f * math.sqrt(f) * self.induced_factor \
            + self.copper_factor * w2 * w2

    def total(self, thrusts: tuple[float, ...], speeds: tuple[float, ...],
              servo_torque: float, servo_speed: float) -> float:
        """Whole-vehicle electrical power [W]."""
        p = self.base_w + self.servo_power(servo_torque, servo_speed)
        for f, w in zip(thrusts, speeds, strict=True):
            p += self.rotor_power(f, w)
        return p


class Battery:
    """A LiPo pack drained by an electrical power demand.

    ``draw(power, dt)`` solves P = (OCV - I R) I for the current, integrates the charge and
    updates terminal voltage and current. State of charge starts at ``soc`` (0..1).
    """

    def __init__(self, cfg: BatteryConfig, soc: float = 1.0) -> None:
        if not 0.0 <= soc <= 1.0:
            raise ValueError(f"battery soc must be within 0..1 (got {soc!r})")
        self.cfg = cfg
        self._soc_pts = cfg.soc_points
        self._ocv_pts = tuple(v * cfg.cells for v in cfg.cell_ocv)
        self._cap_c = cfg.capacity_mah * 3.6  # coulombs
        self._r = cfg.internal_resistance
        self._q0 = soc * self._cap_c
        self._drawn_c = 0.0
        self.current = 0.0
        """Pack current [A] at the last draw."""
        self.power = 0.0
        """Electrical power at the last draw [W]."""
        self.energy_j = 0.0
        """Energy delivered at the terminals since start [J]."""
        self.voltage = self.ocv()
        """Terminal voltage [V] at the last draw."""

    @property
    def soc(self) -> float:
        """State of charge [0..1]."""
        return max(0.0, (self._q0 - self._drawn_c) / self._cap_c)

    @property
    def consumed_mah(self) -> float:
        """Charge drawn since start [mAh]."""
        return self._drawn_c / 3.6

    def ocv(self) -> float:
        """Open-circuit pack voltage [V] at the present state of charge."""
        s = self.soc
        xs, ys = self._soc_pts, self._ocv_pts
        if s <= xs[0]:
            return ys[0]
        for i in range(1, len(xs)):
            if s <= xs[i]:
                f = (s - xs[i - 1]) / (xs[i] - xs[i - 1])
                return ys[i - 1] + f * (ys[i] - ys[i - 1])
        return ys[-1]

    def draw(self, power: float, dt: float) -> None:
        """Deliver ``power`` [W] for ``dt`` [s]: updates current, voltage, charge."""
        e = self.ocv()
        r = self._r
        p = max(power, 0.0)
        if r > 0.0:
            disc = e * e - 4.0 * r * p
            # beyond the pack's maximum power the current is capped at the peak-power point
            i = (e - math.sqrt(disc)) / (2.0 * r) if disc > 0.0 else e / (2.0 * r)
        else:
            i = p / e if e > 0 else 0.0
        self.current = i
        self.voltage = e - i * r
        self.power = p
        self.energy_j += self.voltage * i * dt
        self._drawn_c += i * dt

    def drain(self, mah: float) -> None:
        """Fault hook: take ``mah`` [mAh] out of the pack at once."""
        self._drawn_c += mah * 3.6
        self.voltage = self.ocv() - self.current * self._r
