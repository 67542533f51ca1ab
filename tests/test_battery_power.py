"""The rotor power model at high load (drivers/fake/battery.py): momentum theory over the
rotor efficiency plus the copper loss of motor, ESC and leads, I^2 R with I = k_m w^2 / k_t.
Hover stays what momentum theory plus losses say; hard flying costs more than its mean
thrust's induced power; the config schema bounds the new parameters."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from rqd.bench.plant import hover_power
from rqd.config.vehicle import Power, Vehicle
from rqd.controllers import rotor
from rqd.drivers.fake.battery import PowerModel


def _speed(v: Vehicle, f: float) -> float:
    return float(rotor.speed_for_thrust(v.rotor, [f]).omega[0])


def _no_copper(v: Vehicle) -> Vehicle:
    return v.model_copy(update={"power": v.power.model_copy(update={"rotor_resistance": 0.0})})


def test_copper_loss_is_i_squared_r_of_the_shaft_torque(vehicle: Vehicle) -> None:
    pm = PowerModel.from_vehicle(vehicle)
    pw = vehicle.power
    k_t = 60.0 / (2 * math.pi * pw.motor_kv)  # N m/A, from the paper's 2550 KV
    assert k_t == pytest.approx(3.745e-3, rel=1e-3)
    f = 3.0
    w = _speed(vehicle, f)
    amps = float(rotor.drag_torque(vehicle.rotor, w)) / k_t
    assert pm.rotor_current(w) == pytest.approx(amps)
    area = math.pi * (pw.prop_diameter / 2) ** 2
    induced = f**1.5 / math.sqrt(2 * pw.air_density * area) / pw.rotor_efficiency
    assert pm.rotor_power(f, w) == pytest.approx(pw.rotor_idle_w + induced
                                                 + amps * amps * pw.rotor_resistance)
    # without resistance the model is momentum theory alone
    assert PowerModel.from_vehicle(_no_copper(vehicle)).rotor_power(f, w) == pytest.approx(
        pw.rotor_idle_w + induced)


def test_hover_is_momentum_theory_plus_losses(vehicle: Vehicle) -> None:
    p = hover_power(vehicle)
    pw = vehicle.power
    f = vehicle.weight / 4
    area = math.pi * (pw.prop_diameter / 2) ** 2
    ideal = 4 * f**1.5 / math.sqrt(2 * pw.air_density * area)  # ~160 W for 1.5 kg
    assert 400.0 < p < 470.0
    # overall induced/electrical at hover: a small prop's figure of merit x drive efficiency
    assert 0.33 < ideal / p < 0.42
    pm = PowerModel.from_vehicle(vehicle)
    w = _speed(vehicle, f)
    assert 0.05 < pm.rotor_copper_w(w) / pm.rotor_power(f, w) < 0.15  # copper: ~11 %


def test_copper_share_grows_with_load(vehicle: Vehicle) -> None:
    pm = PowerModel.from_vehicle(vehicle)
    hover = vehicle.weight / 4
    share = [pm.rotor_copper_w(_speed(vehicle, f)) / pm.rotor_power(f, _speed(vehicle, f))
             for f in (hover, 2 * hover, vehicle.rotor.thrust_max)]
    assert share[0] < share[1] < share[2] and share[2] > 0.15
    # at full thrust (8.2 N, DShot's top speed) the motor draws about 4 A per newton
    assert 30.0 < pm.rotor_current(_speed(vehicle, vehicle.rotor.thrust_max)) < 36.0
    # twice the weight costs more than 2^1.5 times hover (momentum theory alone)
    plain = _no_copper(vehicle)
    assert hover_power(vehicle, 2.0) / hover_power(vehicle) > \
        hover_power(plain, 2.0) / hover_power(plain)


@given(st.floats(0.1, 7.0), st.floats(0.05, 1.0))  # up to the 8.2 N the rotor makes
def test_rotor_power_rises_and_is_convex_in_thrust(f: float, df: float) -> None:
    v = Vehicle()
    v = v.model_copy(update={"power": v.power.model_copy(update={"rotor_resistance": 0.055})})
    pm = PowerModel.from_vehicle(v)

    def p(x: float) -> float:
        return float(pm.rotor_power(x, _speed(v, x)))
    assert p(f + df) > p(f)
    lo, hi = max(0.05, f - df), f + df
    assert p(lo) + p(hi) >= 2 * p((lo + hi) / 2) - 1e-9  # fluctuating thrust costs more


def test_power_schema_bounds() -> None:
    with pytest.raises(ValidationError, match="rotor_resistance"):
        Power(rotor_resistance=-0.01)
    with pytest.raises(ValidationError, match="motor_kv"):
        Power(motor_kv=0.0)
    assert Power().rotor_resistance == 0.0  # off unless a config sets it
