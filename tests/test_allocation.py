"""Allocation (wheel, yaw couple, transition pair) and the yaw-rate loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rqd.config import Config
from rqd.config.vehicle import Vehicle
from rqd.controllers import allocation, mixer, rotor, wheel
from rqd.controllers.yaw_loop import YawRateLoop, YawRateReference


@settings(max_examples=200, deadline=None)
@given(tau=st.floats(-5.0, 5.0))
def test_yaw_couple_is_pure(vehicle: Vehicle, tau: float) -> None:
    out = allocation.yaw_thrusts(vehicle, tau)
    f = out.thrusts
    assert np.all(f <= vehicle.rotor.thrust_max + 1e-9)
    assert np.all(f >= -vehicle.rotor.thrust_rev_max - 1e-9)
    yaw, lateral, tipping = mixer.rolling_wrench(vehicle, f)
    largest = float(np.max(np.abs(f))) if np.any(f) else 1.0
    assert abs(lateral) <= 0.01 * largest
    assert abs(tipping) <= 0.01 * largest * vehicle.geometry.wheel_radius
    if abs(tau) <= allocation.max_couple(vehicle):
        assert not out.saturated
        assert yaw == pytest.approx(tau, rel=0.01, abs=1e-12)
    else:  # scaled down, reported, same direction
        assert out.saturated and out.scale < 1
        assert yaw == pytest.approx(math.copysign(allocation.max_couple(vehicle), tau), rel=1e-9)
    # two rotors reversed for any non-zero couple
    if abs(tau) > 1e-9:
        assert int(np.sum(f < 0)) == 2


def test_yaw_couple_through_rotor_speeds(vehicle: Vehicle) -> None:
    """Thrust -> signed speed (Eq. 1 inverse, reversed spin) -> thrust keeps the couple."""
    tau = 0.2
    f = allocation.yaw_thrusts(vehicle, tau).thrusts
    demand = rotor.speed_for_thrust(vehicle.rotor, f)
    assert not demand.saturated.any()
    assert np.sum(demand.omega < 0) == 2
    back = rotor.thrust(vehicle.rotor, demand.omega)
    yaw, lateral, _ = mixer.rolling_wrench(vehicle, back)
    assert yaw == pytest.approx(tau, rel=0.01)
    assert abs(lateral) <= 0.01 * np.max(np.abs(back))
    assert mixer.eq9_couple(vehicle, f) == pytest.approx(-tau)  # Eq. 9's own sign


def test_transition_pair(vehicle: Vehicle) -> None:
    h = vehicle.geometry.pivot_to_thrust
    out = allocation.transition_thrusts(vehicle, 3.0)
    assert out.thrusts[1] == out.thrusts[2] == 0.0
    assert (out.thrusts[0] + out.thrusts[3]) * h == pytest.approx(3.0)
    assert not out.saturated
    brake = allocation.transition_thrusts(vehicle, -1.0)
    assert brake.thrusts[0] < 0 and not brake.saturated
    big = allocation.transition_thrusts(vehicle, 100.0)
    assert big.saturated == ("rotor1", "rotor4")
    assert big.thrusts[0] == vehicle.rotor.thrust_max
    lo, hi = allocation.transition_torque_range(vehicle)
    assert lo == pytest.approx(-2 * vehicle.rotor.thrust_rev_max * h)
    assert hi == pytest.approx(2 * vehicle.rotor.thrust_max * h)
    bad = allocation.transition_thrusts(vehicle, float("nan"))
    assert bad.saturated == ("bad input",) and np.all(bad.thrusts == 0)


@settings(max_examples=100, deadline=None)
@given(a=st.floats(-3.0, 3.0), v=st.floats(-0.6, 0.6))
def test_wheel_command_realises_the_acceleration(vehicle: Vehicle, a: float, v: float) -> None:
    cmd = allocation.wheel_command(vehicle, a, v)
    lim = wheel.servo_torque_limit(vehicle.wheel)
    assert abs(cmd.servo_torque) <= lim + 1e-12
    # forward through the gear model: what the wheel then does
    tau_w = wheel.wheel_torque(vehicle.wheel, cmd.servo_torque)
    force = wheel.wheel_force(vehicle, tau_w)
    accel = (force - allocation.resistance_force(vehicle, v)) / wheel.effective_mass(vehicle)
    if not cmd.saturated:
        assert accel == pytest.approx(a, abs=1e-9)
        assert cmd.current == pytest.approx(cmd.servo_torque / vehicle.wheel.torque_constant)
    else:
        assert "servo_torque" in cmd.saturated
        assert abs(cmd.servo_torque) == pytest.approx(lim)
        assert math.copysign(1, accel) == math.copysign(1, a) or abs(accel) < 1e-9
    # speed mode: servo speed for the ground speed, i = 2
    assert cmd.servo_speed == pytest.approx(2 * v / vehicle.geometry.wheel_radius)


def test_wheel_limits_reported(vehicle: Vehicle) -> None:
    cmd = allocation.wheel_command(vehicle, 50.0, 0.0, v_next=100.0)
    assert set(cmd.saturated) == {"servo_torque", "servo_speed"}
    assert cmd.servo_speed == vehicle.wheel.servo_speed_max
    assert allocation.wheel_command(vehicle, float("nan"), 0.0).saturated == ("bad input",)


def test_yaw_loop_tracks_a_rate_step(sim_config: Config) -> None:
    """Closed on I_yaw w' = tau - resistance: the rate follows and the integrator removes the
    error left by a wrong resistance estimate."""
    v = sim_config.vehicle
    loop = YawRateLoop(sim_config.controllers.yaw, v, allocation.max_couple(v))
    w, dt = 0.0, 0.005
    true_coulomb = 2 * v.wheel.turning_resistance  # the estimate is off by a factor of 2
    for i in range(int(3.0 / dt)):
        tau, st = loop.compute(w, YawRateReference(rate=0.72), i * dt)
        assert st.ok
        resist = true_coulomb * math.tanh(w / 0.05) + v.wheel.turning_damping * w
        w += (tau - resist) / v.inertia.yaw_rolling * dt
    assert w == pytest.approx(0.72, abs=0.01)


def test_yaw_loop_saturates_and_survives_bad_input(sim_config: Config) -> None:
    v = sim_config.vehicle
    loop = YawRateLoop(sim_config.controllers.yaw, v, torque_limit=0.05)
    tau, st = loop.compute(0.0, YawRateReference(rate=2.0, accel=50.0), 0.0)
    assert tau == 0.05 and st.saturated == ("yaw_torque",)
    tau, st = loop.compute(float("nan"), YawRateReference(rate=2.0), 0.01)
    assert tau == 0.0 and not st.ok
    # the integrator did not wind up during saturation
    assert abs(loop.integral) <= sim_config.controllers.yaw.integral_limit
