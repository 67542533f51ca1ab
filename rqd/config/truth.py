"""``[fakes.truth]``: how the simulated vehicle differs from the config's nominal vehicle.

The controllers read ``[vehicle]`` (nominal, what a user measured or estimated); the fakes'
plant, servo friction, rotors and sensors read ``[vehicle]`` plus these deviations, which the
controllers never see. All zero (the default) is a plant that is exactly the controllers'
model. Relative deviations (``*_rel``) scale a nominal value: true = nominal x (1 + value).
The named sampling distributions over these fields are :mod:`rqd.drivers.fake.profiles`.

:func:`true_vehicle` applies the vehicle-level deviations (mass, inertias, mean rotor
coefficients, wheel drive, resistances, contact); the per-rotor spread, CG offset, ESC
behaviour, floor compliance, floor irregularity and sensor errors act in the plant and the
sensor fakes (``drivers/fake/plant.py``, ``drivers/fake/mocap.py``).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import Field

from rqd.config.base import Model
from rqd.config.vehicle import Vehicle

Rel = Annotated[float, Field(ge=-0.9, le=5.0)]
"""A relative deviation: true = nominal x (1 + value) [-]."""
Rel4 = tuple[Rel, Rel, Rel, Rel]
Vec3 = tuple[float, float, float]
_ZERO4 = (0.0, 0.0, 0.0, 0.0)


class Truth(Model):
    """Deviations of the simulated vehicle from the nominal one (all 0: the nominal)."""

    mass_rel: Rel = Field(0.0, description="Mass [-]")
    cg_along_axis: float = Field(0.0, ge=-0.05, le=0.05,
                                 description="Centre of gravity off the wheel plane, along "
                                             "the axle (body z) [m]")
    cg_across_axis: tuple[float, float] = Field(
        (0.0, 0.0), description="Centre of gravity off the wheel centre in the wheel plane "
                                "(body x, y) [m]; changes H_g of each pivot")
    ixx_rel: Rel = Field(0.0, description="Body roll inertia [-]")
    iyy_rel: Rel = Field(0.0, description="Body pitch inertia [-]")
    izz_rel: Rel = Field(0.0, description="Body yaw inertia [-]")
    yaw_rolling_rel: Rel = Field(0.0, description="Yaw inertia upright [-]")
    wheel_spin_rel: Rel = Field(0.0, description="Wheel spin inertia [-]")
    k_f_rel: Rel4 = Field(_ZERO4, description="Thrust coefficient of rotors 1..4 [-]")
    k_m_rel: Rel4 = Field(_ZERO4, description="Drag-torque coefficient of rotors 1..4 [-]")
    k_f_rev_rel: Rel4 = Field(_ZERO4, description="Reversed thrust coefficient, rotors 1..4 [-]")
    time_constant_rel: Rel4 = Field(_ZERO4, description="Motor time constant, rotors 1..4 [-]")
    esc_reversal_delay: float = Field(0.0, ge=0, le=1.0,
                                      description="A reversing rotor stays stopped this long "
                                                  "before it spins up the other way [s]")
    esc_dead_band: float = Field(0.0, ge=0, le=2000,
                                 description="Speeds commanded below this give a stopped "
                                             "rotor (the ESC's minimum spin) [rad/s]")
    torque_constant_rel: Rel = Field(0.0, description="Servo torque per current [-]")
    servo_friction: float = Field(0.0, ge=0, le=5,
                                  description="Servo and gear Coulomb friction at the wheel [N m]")
    rolling_resistance_rel: Rel = Field(0.0, description="Rolling resistance C_rr [-]")
    gimbal_drag_rel: Rel = Field(0.0, description="Horn-gimbal drag [-]")
    turning_resistance_rel: Rel = Field(0.0, description="Turning resistance, Coulomb [-]")
    turning_damping_rel: Rel = Field(0.0, description="Turning resistance, viscous [-]")
    support_stiffness_rel: Rel = Field(0.0, description="Horn-gimbal support stiffness [-]")
    support_damping_rel: Rel = Field(0.0, description="Horn-gimbal support damping [-]")
    friction_rel: Rel = Field(0.0, description="Rim/floor friction coefficient [-]")
    wheel_slip: float = Field(0.0, ge=0, le=0.3,
                              description="Longitudinal slip: ground speed = (1 - s) w_w R_w "
                                          "(a soft rim on foam) [-]")
    floor_compliance: bool = Field(False,
                                   description="The rim sinks into the floor "
                                               "(vehicle.contact.stiffness, damping): a "
                                               "pivot resistance during transitions")
    floor_stiffness_rel: Rel = Field(0.0, description="Floor stiffness [-]")
    floor_damping_rel: Rel = Field(0.0, description="Floor damping [-]")
    floor_force: float = Field(0.0, ge=0, le=20,
                               description="Floor irregularity: 1-sigma horizontal force on "
                                           "the rolling vehicle, added to "
                                           "vehicle.contact.disturbance_force [N]")
    floor_torque: float = Field(0.0, ge=0, le=5,
                                description="Floor irregularity: 1-sigma torque about the "
                                            "pivot line and about the vertical, held "
                                            "contact.disturbance_period [N m]")
    mocap_latency_offset: float = Field(0.0, ge=-0.1, le=0.5,
                                        description="True mocap latency minus "
                                                    "fakes.sensors.mocap_latency [s]")
    mocap_jitter: float = Field(0.0, ge=0, le=0.5,
                                description="Extra mocap delay, uniform in [0, jitter], per "
                                            "sample (arrivals stay in order) [s]")
    gyro_bias: Vec3 = Field((0.0, 0.0, 0.0), description="Gyro bias, body FLU [rad/s]")
    accel_bias: Vec3 = Field((0.0, 0.0, 0.0), description="Accelerometer bias, body FLU "
                                                          "[m/s^2]")
    profile: str = Field("", max_length=64,
                         description="The profile it was sampled from (reports only)")
    seed: int | None = Field(None, ge=0, description="Its sample's seed (reports only)")

    @property
    def nominal(self) -> bool:
        """True when no field deviates (the plant is the controllers' model)."""
        return self.deviations() == {}

    def deviations(self) -> dict[str, Any]:
        """The fields that differ from nominal, by name (not profile or seed)."""
        base = Truth()
        return {k: getattr(self, k) for k in type(self).model_fields
                if k not in ("profile", "seed") and getattr(self, k) != getattr(base, k)}


def _scaled(x: float, rel: float) -> float:
    return x * (1.0 + rel)


def _mean(xs: tuple[float, ...]) -> float:
    return sum(xs) / len(xs)


def true_vehicle(nominal: Vehicle, truth: Truth) -> Vehicle:
    """The vehicle the plant simulates: ``nominal`` with ``truth``'s vehicle-level deviations
    (the rotor coefficients at the four rotors' mean; the plant applies each rotor's own).
    The thrust limits follow from the true coefficients at the same DShot top speed."""
    if truth.nominal:
        return nominal
    d = nominal.model_dump()
    t = truth
    d["mass"] = _scaled(nominal.mass, t.mass_rel)
    inr = d["inertia"]
    inr["ixx"] = _scaled(inr["ixx"], t.ixx_rel)
    inr["iyy"] = _scaled(inr["iyy"], t.iyy_rel)
    inr["izz"] = _scaled(inr["izz"], t.izz_rel)
    inr["yaw_rolling"] = _scaled(inr["yaw_rolling"], t.yaw_rolling_rel)
    inr["wheel_spin"] = _scaled(inr["wheel_spin"], t.wheel_spin_rel)
    rot = d["rotor"]
    rot["k_f"] = _scaled(rot["k_f"], _mean(t.k_f_rel))
    rot["k_m"] = _scaled(rot["k_m"], _mean(t.k_m_rel))
    rot["k_f_rev"] = _scaled(rot["k_f_rev"], _mean(t.k_f_rev_rel))
    rot["time_constant"] = _scaled(rot["time_constant"], _mean(t.time_constant_rel))
    rot.pop("thrust_max", None)  # derived again from the true k_f (dumps leave it out)
    rot.pop("thrust_rev_max", None)
    wh = d["wheel"]
    wh["torque_constant"] = _scaled(wh["torque_constant"], t.torque_constant_rel)
    wh["rolling_resistance"] = _scaled(wh["rolling_resistance"], t.rolling_resistance_rel)
    wh["gimbal_drag"] = _scaled(wh["gimbal_drag"], t.gimbal_drag_rel)
    wh["turning_resistance"] = _scaled(wh["turning_resistance"], t.turning_resistance_rel)
    wh["turning_damping"] = _scaled(wh["turning_damping"], t.turning_damping_rel)
    wh["wheel_bearing_friction"] = wh["wheel_bearing_friction"] + t.servo_friction
    co = d["contact"]
    co["support_stiffness"] = _scaled(co["support_stiffness"], t.support_stiffness_rel)
    co["support_damping"] = _scaled(co["support_damping"], t.support_damping_rel)
    co["friction"] = _scaled(co["friction"], t.friction_rel)
    co["stiffness"] = _scaled(co["stiffness"], t.floor_stiffness_rel)
    co["damping"] = _scaled(co["damping"], t.floor_damping_rel)
    co["disturbance_force"] = co["disturbance_force"] + t.floor_force
    return Vehicle.model_validate(d)
