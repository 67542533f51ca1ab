"""The vehicle models of rqd.controllers: Eqs. 1-4, 6 and 9."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rqd.config.vehicle import DShot, Vehicle
from rqd.controllers import dshot, mixer, pendulum, rotor, wheel

finite = dict(allow_nan=False, allow_infinity=False)


def test_hover_equilibrium(vehicle: Vehicle) -> None:
    w = rotor.hover_speed(vehicle.rotor, vehicle.weight)
    f = rotor.thrust(vehicle.rotor, np.full(4, w))
    assert f == pytest.approx(np.full(4, vehicle.weight / 4))
    u = mixer.mix(vehicle, f)
    assert u[0] == pytest.approx(vehicle.weight)
    assert u[1:] == pytest.approx(np.zeros(3), abs=1e-12)
    # the spec's estimate: hover near 2300 rad/s
    assert 2200 < w < 2400


def test_reversed_spin_is_weaker_and_negative(vehicle: Vehicle) -> None:
    f = rotor.thrust(vehicle.rotor, [1000.0, -1000.0])
    assert f[0] > 0 > f[1]
    assert -f[1] / f[0] == pytest.approx(vehicle.rotor.k_f_rev / vehicle.rotor.k_f)


@given(st.lists(st.floats(-6.0, 15.0, **finite), min_size=4, max_size=4))
def test_thrust_speed_round_trip(vehicle: Vehicle, f: list[float]) -> None:
    d = rotor.speed_for_thrust(vehicle.rotor, f)
    fa = np.asarray(f)
    inside = (fa >= -vehicle.rotor.thrust_rev_max) & (fa <= vehicle.rotor.thrust_max)
    assert not d.saturated[inside].any()
    assert d.saturated[~inside].all()
    back = rotor.thrust(vehicle.rotor, d.omega)
    np.testing.assert_allclose(back, d.thrust, atol=1e-9)


def test_thrust_saturation_reported(vehicle: Vehicle) -> None:
    d = rotor.speed_for_thrust(vehicle.rotor, [100.0, -100.0, 1.0, float("nan")])
    assert d.saturated.tolist() == [True, True, False, True]
    assert d.thrust[0] == vehicle.rotor.thrust_max
    assert d.thrust[1] == -vehicle.rotor.thrust_rev_max
    assert d.omega[3] == 0.0


@given(st.lists(st.floats(-20.0, 20.0, **finite), min_size=4, max_size=4))
def test_mixer_round_trip(vehicle: Vehicle, f: list[float]) -> None:
    np.testing.assert_allclose(mixer.unmix(vehicle, mixer.mix(vehicle, f)), f, atol=1e-9)


def test_mixer_signs(vehicle: Vehicle) -> None:
    a = vehicle.geometry.arm
    assert a == pytest.approx(math.sqrt(2) * 0.22 / 4)
    # more thrust on the left side (rotors 1, 4) rolls right-side-down: +tau_x in FLU
    assert mixer.mix(vehicle, [1, 0, 0, 1])[1] == pytest.approx(2 * a)
    # more thrust at the back (3, 4) pitches the nose down: +tau_y in FLU
    assert mixer.mix(vehicle, [0, 0, 1, 1])[2] == pytest.approx(2 * a)
    # Eq. 4: U4 = tau2 + tau4 - tau1 - tau3
    kappa = vehicle.rotor.k_m / vehicle.rotor.k_f
    assert mixer.mix(vehicle, [0, 1, 0, 1])[3] == pytest.approx(2 * kappa)
    assert mixer.mix(vehicle, [1, 0, 1, 0])[3] == pytest.approx(-2 * kappa)


def test_rolling_pure_couple(vehicle: Vehicle) -> None:
    c = 0.4
    f = np.array([c, c, -c, -c]) / 4
    yaw, lateral, tip = mixer.rolling_wrench(vehicle, f)
    assert lateral == pytest.approx(0.0)
    assert tip == pytest.approx(0.0, abs=1e-12)
    assert abs(yaw) == pytest.approx(abs(mixer.eq9_couple(vehicle, f)))
    assert yaw == pytest.approx(-c * vehicle.geometry.arm)


@given(st.floats(0.0, 2047.0, **finite))
def test_dshot_inverse_on_monotonic_branch(u: float) -> None:
    cfg = DShot()
    u = max(48.0, min(u, dshot.u_peak(cfg)))
    w = dshot.speed_from_dshot(cfg, u)
    back = dshot.dshot_from_speed(cfg, w)
    assert abs(int(back.value) - u) <= 0.5 + 1e-6
    assert not bool(back.saturated)


def test_dshot_clamps_and_reports() -> None:
    cfg = DShot()
    hi = dshot.dshot_from_speed(cfg, 1e6)
    assert int(hi.value) <= dshot.DSHOT_MAX and bool(hi.saturated)
    lo = dshot.dshot_from_speed(cfg, 1.0)
    assert int(lo.value) == dshot.DSHOT_MIN and bool(lo.saturated)
    assert int(dshot.dshot_from_speed(cfg, 0.0).value) == 0
    assert float(dshot.speed_from_dshot(cfg, 20)) == 0.0  # commands are not throttle
    # the spec's estimate: w(2047) about 3450 rad/s
    assert float(dshot.speed_from_dshot(cfg, 2047)) == pytest.approx(3450, rel=0.02)


@given(st.integers(48, 2047), st.booleans(), st.sampled_from(["low", "high"]))
def test_3d_band_round_trip(u: int, rev: bool, band: str) -> None:
    cfg = DShot(forward_band=band)  # type: ignore[arg-type]
    v = int(dshot.to_3d(cfg, u, rev))
    assert 48 <= v <= 2047
    assert (v >= 1048) == ((band == "high") != rev)
    back, back_rev = dshot.from_3d(cfg, v)
    assert bool(back_rev) == rev
    assert abs(float(back) - u) <= 2.01  # a 3D band has half the resolution


def test_dshot_fit_recovers_coefficients() -> None:
    cfg = DShot(p1=-2.8e-4, p2=2.25, p3=15.0)
    rng = np.random.default_rng(7)
    u = rng.uniform(100, 2000, 500)
    w = dshot.speed_from_dshot(cfg, u) + rng.normal(0, 5.0, u.size)
    fit = dshot.fit_dshot(u, w)
    assert fit.samples == 500
    assert fit.p1 == pytest.approx(cfg.p1, rel=0.01)
    assert fit.p2 == pytest.approx(cfg.p2, rel=0.01)
    assert fit.r_squared > 0.999
    assert fit.residual_rms == pytest.approx(5.0, rel=0.15)


def test_dshot_fit_refuses_degenerate_input() -> None:
    with pytest.raises(ValueError, match="distinct"):
        dshot.fit_dshot([100, 100, 100, 10], [1, 2, 3, 4])
    with pytest.raises(ValueError, match="length"):
        dshot.fit_dshot([100, 200], [1.0])


@given(st.floats(-5, 5, **finite), st.floats(-50, 50, **finite))
def test_gear_power_conservation(vehicle: Vehicle, tau_s: float, w_s: float) -> None:
    wh = vehicle.wheel
    p_servo = tau_s * w_s
    p_wheel = wheel.wheel_torque(wh, tau_s) * wheel.wheel_speed(wh, w_s)
    assert p_wheel == pytest.approx(wh.gear_efficiency * p_servo, abs=1e-9)
    assert wheel.servo_torque(wh, wheel.wheel_torque(wh, tau_s)) == pytest.approx(tau_s)
    assert wheel.servo_speed(wh, wheel.wheel_speed(wh, w_s)) == pytest.approx(w_s)


def test_wheel_kinematics(vehicle: Vehicle) -> None:
    assert wheel.ground_speed(vehicle, 1.0) == pytest.approx(0.18)  # the energy run
    assert wheel.wheel_speed_for_ground(vehicle, 0.18) == pytest.approx(1.0)
    assert wheel.wheel_force(vehicle, wheel.torque_for_force(vehicle, 3.0)) == pytest.approx(3)
    m_eff = wheel.effective_mass(vehicle)
    assert m_eff == pytest.approx(1.5 + 0.0097 / 0.18**2)
    i = wheel.current_for_torque(vehicle.wheel, 0.25)
    assert wheel.torque_for_current(vehicle.wheel, i) == pytest.approx(0.25)
    assert wheel.servo_torque_limit(vehicle.wheel) == pytest.approx(0.8)


def test_pendulum_equilibria(vehicle: Vehicle) -> None:
    # upright needs no torque; flat needs m g l to hold
    assert pendulum.gravity_torque(vehicle, math.pi / 2) == pytest.approx(0.0, abs=1e-12)
    assert pendulum.gravity_torque(vehicle, 0.0) == pytest.approx(vehicle.weight * 0.18)
    tau = pendulum.gravity_torque(vehicle, 0.7)
    assert pendulum.angular_acceleration(vehicle, 0.7, tau) == pytest.approx(0.0)
    f14 = pendulum.thrust_for_torque(vehicle, tau)
    assert pendulum.lift_torque(vehicle, f14 / 2, f14 / 2) == pytest.approx(tau)
    assert pendulum.pivot_inertia(vehicle) == pytest.approx(
        vehicle.inertia.body_about_cg + 1.5 * 0.18**2)


@settings(max_examples=50)
@given(st.floats(0, math.pi / 2, **finite), st.floats(-5, 5, **finite))
def test_pendulum_inverse(vehicle: Vehicle, theta: float, acc: float) -> None:
    tau = pendulum.pivot_inertia(vehicle) * acc + pendulum.gravity_torque(vehicle, theta)
    assert pendulum.angular_acceleration(vehicle, theta, tau) == pytest.approx(acc, abs=1e-9)
