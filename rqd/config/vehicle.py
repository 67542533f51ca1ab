"""The vehicle's physical parameters: geometry, inertia, rotors, DShot, wheel drive, battery.

Every field says its unit. Values marked *estimate* in ``configs/roller-quadrotor.toml`` come
from ../shared/spec/vehicle.md and are meant to be replaced by calibration.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from rqd.config.base import Model

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]

DSHOT_TOP = 2047  # the highest DShot throttle value (the protocol's; controllers/dshot.py)
THRUST_AGREEMENT = 0.03
"""A thrust limit given in a config may differ from k_f at Eq. 2's top speed by this much [-]."""


def _fill_thrust_limits(rotor: dict[str, Any], top_speed: float) -> dict[str, Any]:
    """``rotor`` (a [vehicle.rotor] table) with thrust_max and thrust_rev_max derived from
    k_f, k_f_rev and the top speed [rad/s] where left out: one truth for thrust."""
    out = dict(rotor)
    w2 = top_speed * top_speed
    for key, coef in (("thrust_max", "k_f"), ("thrust_rev_max", "k_f_rev")):
        if out.get(key) is None:
            k = out.get(coef, Rotor.model_fields[coef].default)
            if isinstance(k, int | float) and not isinstance(k, bool):
                out[key] = float(k) * w2
    return out


class Geometry(Model):
    """Dimensions of frame and wheel."""

    wheel_radius: float = Field(0.18, gt=0, le=2.0, description="Rim radius R_w [m]")
    width_rolling: float = Field(0.12, gt=0, le=1.0, description="Width standing upright [m]")
    motor_diagonal: float = Field(0.22, gt=0, le=2.0,
                                  description="Motor-to-motor diagonal D [m]")
    pivot_to_cg: float = Field(0.18, gt=0, le=2.0,
                               description="H_g: rim contact to centre of gravity (Eq. 6) [m]")
    pivot_to_thrust: float = Field(0.26, gt=0, le=2.0,
                                   description="H: rim contact to thrust line of rotors 1, 4 [m]")

    @property
    def arm(self) -> float:
        """X-frame lever arm a = sqrt(2) D / 4 [m]."""
        return math.sqrt(2.0) * self.motor_diagonal / 4.0


class Inertia(Model):
    """Moments of inertia."""

    ixx: float = Field(0.012, gt=0, le=10, description="Body roll inertia, flying [kg m^2]")
    iyy: float = Field(0.012, gt=0, le=10, description="Body pitch inertia, flying [kg m^2]")
    izz: float = Field(0.020, gt=0, le=10, description="Body yaw inertia, flying [kg m^2]")
    yaw_rolling: float = Field(0.012, gt=0, le=10,
                               description="I_yaw: about the vertical while upright [kg m^2]")
    wheel_spin: float = Field(0.0097, ge=0, le=10,
                              description="I_wheel: wheel about its axle [kg m^2]")
    body_about_cg: float = Field(0.0, ge=0, le=10,
                                 description="I_c: body about its CG for the pivot, Eq. 6 "
                                             "(paper: 0) [kg m^2]")


class Rotor(Model):
    """Rotor model, Eq. 1, and motor dynamics. Rotors numbered as in the paper (1..4)."""

    k_f: float = Field(6.9e-7, gt=0, le=1e-3, description="Thrust coefficient [N/(rad/s)^2]")
    k_m: float = Field(1.035e-8, gt=0, le=1e-4,
                       description="Drag-torque coefficient [N m/(rad/s)^2]")
    k_f_rev: float = Field(4.14e-7, gt=0, le=1e-3,
                           description="Thrust coefficient in reversed spin [N/(rad/s)^2]")
    # exclude: a dumped config re-validates with whatever k_f or DShot fit it then has
    thrust_max: float = Field(..., gt=0, le=200, exclude=True,
                              description="Forward thrust limit [N]: k_f at Eq. 2's top speed "
                                          "(derived when left out; a given value must agree)")
    thrust_rev_max: float = Field(..., gt=0, le=200, exclude=True,
                                  description="Reversed thrust limit (magnitude) [N]: k_f_rev "
                                              "at Eq. 2's top speed (derived when left out)")
    time_constant: float = Field(0.03, gt=0, le=1.0,
                                 description="First-order motor lag of rotor speed [s]")
    spin: tuple[int, int, int, int] = Field(
        (1, -1, 1, -1),
        description="Spin of rotors 1..4 in forward thrust: +1 counter-clockwise seen from "
                    "above (reaction torque -k_m w^2 about body z), -1 clockwise [-]")
    drag_coefficient: float = Field(0.25, ge=0, le=100,
                                    description="Linear aerodynamic drag of the body [N/(m/s)]")

    @model_validator(mode="before")
    @classmethod
    def _derive_limits(cls, data: Any) -> Any:
        # a Rotor on its own: the limits at the default DShot fit's top speed (a Vehicle fills
        # them first from its own [vehicle.dshot])
        return _fill_thrust_limits(data, DShot().top_speed) if isinstance(data, dict) else data

    @model_validator(mode="after")
    def _spin_signs(self) -> Rotor:
        if any(s not in (-1, 1) for s in self.spin):
            raise ValueError("spin entries must be +1 or -1")
        if sum(self.spin) != 0:
            raise ValueError("spin must have two rotors each way to cancel yaw torque")
        return self


class DShot(Model):
    """DShot throttle to rotor speed, Eq. 2: w = p1 U^2 + p2 U + p3 (w in rad/s)."""

    p1: float = Field(-3.0e-4, ge=-1.0, le=1.0, description="Quadratic coefficient [rad/s]")
    p2: float = Field(2.3, ge=-100.0, le=100.0, description="Linear coefficient [rad/s]")
    p3: float = Field(0.0, ge=-5000.0, le=5000.0, description="Offset [rad/s]")
    forward_band: Literal["low", "high"] = Field(
        "low", description="3D mode: which throttle band (48..1047 low, 1048..2047 high) "
                            "spins the rotor forward; depends on the ESC's direction setting")

    @property
    def top_speed(self) -> float:
        """Highest rotor speed DShot commands on Eq. 2's rising branch [rad/s] (at U = 2047,
        or where the parabola peaks if that comes first)."""
        u = DSHOT_TOP if self.p1 >= 0 else min(DSHOT_TOP, -self.p2 / (2.0 * self.p1))
        return max(0.0, self.p1 * u * u + self.p2 * u + self.p3)

    @model_validator(mode="after")
    def _monotonic_over_some_range(self) -> DShot:
        # speed must rise with throttle at the bottom of the range at least
        if 2.0 * self.p1 * 48 + self.p2 <= 0:
            raise ValueError("speed must increase with DShot at U=48 (2*p1*48 + p2 > 0)")
        return self


class Wheel(Model):
    """Servo, bevel gears and rolling wheel, Eq. 3."""

    gear_ratio: float = Field(2.0, gt=0, le=100, description="i = w_servo / w_wheel [-]")
    gear_efficiency: float = Field(0.95, gt=0, le=1.0,
                                   description="eta_g, mechanical efficiency of the gears [-]")
    torque_constant: float = Field(0.1, gt=0, le=10,
                                   description="Servo torque per phase current k_t [N m/A]")
    current_limit: float = Field(8.0, gt=0, le=200, description="Servo current limit [A]")
    servo_speed_max: float = Field(40.0, gt=0, le=1000,
                                   description="Servo output shaft speed limit [rad/s]")
    winding_resistance: float = Field(0.6, ge=0, le=100,
                                      description="Servo winding resistance (copper loss) [ohm]")
    rolling_resistance: float = Field(0.02, ge=0, le=1,
                                      description="Rolling-resistance coefficient C_rr [-]")
    gimbal_drag: float = Field(0.3, ge=0, le=100,
                               description="Horn-gimbal floor drag, linear in speed [N/(m/s)]")
    turning_resistance: float = Field(0.02, ge=0, le=10,
                                      description="Yaw resistance torque at the contact "
                                                  "(Coulomb part) [N m]")
    turning_damping: float = Field(0.01, ge=0, le=10,
                                   description="Yaw resistance, viscous part [N m/(rad/s)]")
    wheel_bearing_friction: float = Field(0.0, ge=0, le=10,
                                          description="Wheel bearing friction torque "
                                                      "(Coulomb, on the wheel) [N m]")


class Battery(Model):
    """A LiPo pack: open-circuit voltage against charge, sag, capacity."""

    cells: int = Field(4, ge=1, le=14, description="Series cells [-]")
    capacity_mah: float = Field(2000.0, gt=0, le=100000, description="Capacity [mAh]")
    internal_resistance: float = Field(0.02, ge=0, le=2, description="Pack resistance [ohm]")
    soc_points: tuple[float, ...] = Field(
        (0.0, 0.05, 0.1, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0),
        description="State-of-charge breakpoints of the OCV curve [-]")
    cell_ocv: tuple[float, ...] = Field(
        (3.3, 3.5, 3.6, 3.7, 3.8, 3.9, 4.02, 4.1, 4.2),
        description="Open-circuit cell voltage at each soc point [V]")
    low_voltage: float = Field(14.0, gt=0, le=100, description="Pack low warning [V]")
    critical_voltage: float = Field(13.2, gt=0, le=100, description="Pack critical [V]")

    @model_validator(mode="after")
    def _curve(self) -> Battery:
        if len(self.soc_points) != len(self.cell_ocv) or len(self.soc_points) < 2:
            raise ValueError("soc_points and cell_ocv need the same length (>= 2)")
        if any(b <= a for a, b in zip(self.soc_points, self.soc_points[1:], strict=False)):
            raise ValueError("soc_points must increase strictly")
        if any(b < a for a, b in zip(self.cell_ocv, self.cell_ocv[1:], strict=False)):
            raise ValueError("cell_ocv must not decrease with charge")
        if self.critical_voltage >= self.low_voltage:
            raise ValueError("critical_voltage must be below low_voltage")
        return self


class Power(Model):
    """Electrical loads besides propulsion, and conversion efficiencies (calibrated)."""

    avionics_w: float = Field(10.0, ge=0, le=1000,
                              description="Onboard computer (Jetson) draw [W]")
    flight_controller_w: float = Field(1.5, ge=0, le=100, description="FC and ESC idle [W]")
    servo_idle_w: float = Field(2.0, ge=0, le=100, description="Servo driver idle draw [W]")
    servo_efficiency: float = Field(0.8, gt=0, le=1,
                                    description="Servo electronics efficiency, copper aside [-]")
    rotor_efficiency: float = Field(0.45, gt=0, le=1,
                                    description="Rotor efficiency at light load: induced "
                                                "power (momentum theory) / electrical power "
                                                "less the copper loss, i.e. figure of merit "
                                                "x motor iron/ESC switching efficiency [-]")
    motor_kv: float = Field(2550.0, gt=0, le=100000,
                            description="Rotor motor speed constant K_v [rpm/V]; its torque "
                                        "constant is k_t = 60 / (2 pi K_v) [N m/A]")
    rotor_resistance: float = Field(0.0, ge=0, le=1.0,
                                    description="Per rotor: motor winding (phase to phase) + "
                                                "ESC conduction + leads; copper loss "
                                                "I^2 R with I = k_m w^2 / k_t [ohm] "
                                                "(0: no load-dependent loss)")
    rotor_idle_w: float = Field(1.0, ge=0, le=100,
                                description="Per-rotor electrical draw spinning at idle [W]")
    prop_diameter: float = Field(0.127, gt=0, le=1, description="Propeller diameter [m]")
    air_density: float = Field(1.225, gt=0, le=2, description="Air density [kg/m^3]")
    rotor_idle_speed: float = Field(50.0, ge=0, le=1000,
                                    description="Rotor speed below which a rotor counts as "
                                                "stopped and draws no idle power [rad/s]")


class Contact(Model):
    """Floor contact parameters."""

    friction: float = Field(0.8, gt=0, le=3, description="Rim/floor friction coefficient [-]")
    stiffness: float = Field(2.0e4, gt=0, le=1e7, description="Floor penalty stiffness [N/m]")
    damping: float = Field(150.0, ge=0, le=1e5, description="Floor penalty damping [N s/m]")
    support_stiffness: float = Field(300.0, gt=0, le=1e6,
                                     description="Horn-gimbal support holding the upright "
                                                 "pose, angular stiffness [N m/rad]")
    support_damping: float = Field(4.0, ge=0, le=1e4,
                                   description="Horn-gimbal support, angular damping "
                                               "[N m s/rad]")
    support_engage_angle: float = Field(0.01, gt=0, le=0.5,
                                        description="The gimbals touch down this close to "
                                                    "upright [rad]")
    stick_speed: float = Field(0.002, gt=0, le=1,
                               description="Slip speed below which a sliding contact "
                                           "sticks again [m/s]")
    flat_touchdown_angle: float = Field(0.02, gt=0, le=1.0,
                                        description="Touching down tilted less than this lands "
                                                    "flat at once (no edge pivot) [rad]")
    restitution: float = Field(0.0, ge=0, le=1,
                               description="Coefficient of restitution against boxes [-]")
    disturbance_force: float = Field(0.0, ge=0, le=100,
                                     description="1-sigma random horizontal force on the "
                                                 "rolling vehicle (floor irregularity) [N]")
    disturbance_period: float = Field(0.05, gt=0, le=10,
                                      description="How long each disturbance sample holds [s]")


class Vehicle(Model):
    """The whole vehicle."""

    name: str = Field("roller-quadrotor", min_length=1, max_length=64)
    mass: float = Field(1.5, gt=0, le=50, description="Total mass m [kg]")
    gravity: float = Field(9.80665, gt=0, le=30, description="Gravitational acceleration [m/s^2]")
    geometry: Geometry = Geometry()
    inertia: Inertia = Inertia()
    rotor: Rotor = Rotor.model_validate({})  # thrust limits derived
    dshot: DShot = DShot()
    wheel: Wheel = Wheel()
    battery: Battery = Battery()
    power: Power = Power()
    contact: Contact = Contact()

    @property
    def weight(self) -> float:
        """m g [N]."""
        return self.mass * self.gravity

    @model_validator(mode="before")
    @classmethod
    def _thrust_from_top_speed(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        rotor, dshot = data.get("rotor", {}), data.get("dshot", {})
        if not isinstance(rotor, dict):
            return data
        try:
            top = (dshot if isinstance(dshot, DShot) else DShot.model_validate(dshot)).top_speed
        except (ValueError, TypeError):
            return data  # the dshot table's own errors are reported by its validation
        return {**data, "rotor": _fill_thrust_limits(rotor, top)}

    @model_validator(mode="after")
    def _thrust_agrees(self) -> Vehicle:
        w2 = self.dshot.top_speed ** 2
        r = self.rotor
        for key, given, coef in (("thrust_max", r.thrust_max, r.k_f),
                                 ("thrust_rev_max", r.thrust_rev_max, r.k_f_rev)):
            derived = coef * w2
            if abs(given - derived) > THRUST_AGREEMENT * derived:
                raise ValueError(
                    f"rotor.{key} = {given:.3g} N disagrees with Eq. 1 at Eq. 2's top speed "
                    f"({self.dshot.top_speed:.0f} rad/s): {derived:.3g} N; leave it out to "
                    f"derive it, or calibrate the DShot fit and k_f together")
        return self

    @model_validator(mode="after")
    def _hover_possible(self) -> Vehicle:
        if 4 * self.rotor.thrust_max <= self.weight:
            raise ValueError(
                f"rotor.thrust_max: four rotors ({4 * self.rotor.thrust_max:.2f} N) cannot "
                f"lift the weight m g = {self.weight:.2f} N")
        return self
