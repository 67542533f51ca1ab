"""The vehicle plant: flying, pivoting and rolling physics, contact events, power, determinism."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from rqd.bench.plant import CircleDriver, _roll, couple_speeds, hover_power
from rqd.config.vehicle import Vehicle
from rqd.controllers import pendulum, rotor, wheel
from rqd.controllers.mixer import rolling_wrench, rotor_positions
from rqd.drivers.fake.plant import EventKind, Mode, Plant


def tweak(v: Vehicle, **sections: dict[str, Any]) -> Vehicle:
    """A copy of ``v`` with fields of its sections replaced, validated again."""
    data = v.model_dump()
    for name, fields in sections.items():
        if isinstance(fields, dict):
            data[name].update(fields)
        else:
            data[name] = fields
    return Vehicle.model_validate(data)


def speeds(v: Vehicle, thrusts: list[float]) -> np.ndarray:
    return rotor.speed_for_thrust(v.rotor, thrusts).omega


def mode(p: Plant) -> Mode:
    return p.mode


def kinds(p: Plant) -> list[EventKind]:
    return [e.kind for e in p.events]


@pytest.fixture
def nodrag(vehicle: Vehicle) -> Vehicle:
    return tweak(vehicle, rotor={"drag_coefficient": 0.0})


# -- flying --------------------------------------------------------------------------------------
def test_free_fall_is_exact_and_lands_flat(nodrag: Vehicle) -> None:
    p = Plant(nodrag)
    p.place_airborne((1.0, 2.0, 50.0), velocity=(0.5, 0.0, 0.0))
    p.step(2.0)
    g = nodrag.gravity
    assert mode(p) is Mode.AIRBORNE
    np.testing.assert_allclose(p.position(), [2.0, 2.0, 50.0 - 0.5 * g * 4.0], atol=1e-9)
    np.testing.assert_allclose(p.velocity(), [0.5, 0.0, -2.0 * g], atol=1e-9)
    p.step(2.0)  # falls through z = 0 at t = 3.19 s: lands flat (inelastic)
    assert mode(p) is Mode.FLAT
    assert kinds(p) == [EventKind.TOUCH_DOWN]
    ev = p.events[0]
    assert ev.t == pytest.approx(math.sqrt(2 * 50.0 / g), abs=2e-3)
    assert p.position()[2] == 0.0 and p.velocity()[2] == 0.0


def test_hover_equilibrium_at_predicted_speed(vehicle: Vehicle) -> None:
    w_h = rotor.hover_speed(vehicle.rotor, vehicle.weight)
    p = Plant(vehicle)
    p.place_airborne((0.0, 0.0, 1.0), attitude=(math.cos(0.3), 0.0, 0.0, math.sin(0.3)))
    p.set_rotor_speeds([w_h] * 4)
    p.step(3.0)
    np.testing.assert_allclose(p.position(), [0.0, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(p.body_rates(), 0.0, atol=1e-12)
    np.testing.assert_allclose(p.rotor_speeds(), w_h)
    # 2 % more speed climbs at (1.02^2 - 1) g (drag aside)
    p2 = Plant(tweak(vehicle, rotor={"drag_coefficient": 0.0}))
    p2.place_airborne((0.0, 0.0, 1.0))
    p2.set_rotor_speeds([1.02 * w_h] * 4)
    p2.step(1.0)
    assert p2.position()[2] - 1.0 == pytest.approx(0.5 * (1.02**2 - 1) * vehicle.gravity,
                                                    rel=1e-6)


def test_rotor_lag_is_first_order(vehicle: Vehicle) -> None:
    p = Plant(vehicle)
    p.set_rotor_commands(np.array([1000.0, -500.0, 0.0, 200.0]))
    tau = vehicle.rotor.time_constant
    p.step(tau)
    np.testing.assert_allclose(p.rotor_speeds(), np.array([1000.0, -500.0, 0.0, 200.0])
                               * (1 - math.exp(-1.0)), rtol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-2000.0, 4000.0), min_size=4, max_size=4))
def test_thrust_is_eq1_both_directions(vehicle: Vehicle, w: list[float]) -> None:
    p = Plant(vehicle)
    p.set_rotor_speeds(w)
    ws = p.rotor_speeds()
    np.testing.assert_allclose(p.thrusts(), rotor.thrust(vehicle.rotor, ws), rtol=1e-12)


def test_x_frame_moments_and_yaw_sign(nodrag: Vehicle) -> None:
    """More thrust on the +y rotors (1, 4) rolls right-side up (+x); spin signs give yaw."""
    w_h = rotor.hover_speed(nodrag.rotor, nodrag.weight)
    p = Plant(nodrag)
    p.place_airborne((0.0, 0.0, 5.0))
    p.set_rotor_speeds([1.01 * w_h, w_h, w_h, 1.01 * w_h])
    p.step(0.1)
    assert p.body_rates()[0] > 0.01 and abs(p.body_rates()[1]) < 1e-9
    p = Plant(nodrag)
    p.place_airborne((0.0, 0.0, 5.0))
    p.set_rotor_speeds([w_h, 1.05 * w_h, w_h, 1.05 * w_h])  # 2 and 4 spin clockwise
    p.step(0.1)
    assert p.body_rates()[2] > 0.0  # their reaction torque turns the body counter-clockwise


def test_free_tumble_conserves_energy_and_momentum(vehicle: Vehicle) -> None:
    v = tweak(vehicle, rotor={"drag_coefficient": 0.0},
              inertia={**vehicle.inertia.model_dump(), "ixx": 0.010, "iyy": 0.014})
    inertia = np.array([0.010, 0.014, v.inertia.izz])
    p = Plant(v)
    p.place_airborne((0.0, 0.0, 1000.0), velocity=(1.0, -2.0, 3.0), body_rates=(3.0, -2.0, 5.0))

    def energies() -> tuple[float, float, np.ndarray]:
        w = p.body_rates()
        q = p.attitude()
        rot = _rotm(q)
        e_rot = 0.5 * float(w @ (inertia * w))
        e = 0.5 * v.mass * float(p.velocity() @ p.velocity()) + v.weight * p.position()[2] + e_rot
        return e, e_rot, rot @ (inertia * w)

    e0, r0, l0 = energies()
    p.step(10.0)
    e1, r1, l1 = energies()
    assert abs(e1 - e0) / e0 < 1e-3
    assert abs(r1 - r0) / r0 < 1e-3
    assert np.linalg.norm(l1 - l0) / np.linalg.norm(l0) < 1e-3


def _rotm(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# -- transition: the pendulum --------------------------------------------------------------------
def _eq6_vehicle(v: Vehicle) -> Vehicle:
    """The controllers' Eq. 6 with the plant's true levers and body inertia."""
    a = v.geometry.arm
    r = v.geometry.wheel_radius
    return tweak(v, geometry={**v.geometry.model_dump(), "pivot_to_cg": r,
                              "pivot_to_thrust": r + a},
                 inertia={**v.inertia.model_dump(), "body_about_cg": v.inertia.ixx})


def test_pendulum_matches_eq6(vehicle: Vehicle) -> None:
    ref = _eq6_vehicle(vehicle)

    def f14(t: float) -> float:
        return 5.6 + 0.6 * math.sin(2 * math.pi * t / 0.5)

    p = Plant(vehicle)
    thetas = []
    n = 450
    for k in range(n):
        f = f14(k * p.h)
        p.set_rotor_speeds(speeds(vehicle, [f, 0.0, 0.0, f]))
        p.run_steps(1)
        thetas.append(p.theta())
    assert mode(p) is Mode.PIVOT and not p.events

    def rhs(t: float, y: np.ndarray) -> list[float]:
        f = f14(math.floor(t / p.h + 1e-9) * p.h)
        tau = pendulum.lift_torque(ref, f, f)
        return [y[1], pendulum.angular_acceleration(ref, y[0], tau)]

    ts = np.arange(1, n + 1) * p.h
    sol = solve_ivp(rhs, (0.0, ts[-1]), [0.0, 0.0], t_eval=ts, rtol=1e-10, atol=1e-12,
                    max_step=p.h / 2)
    assert sol.y[0][-1] > 0.4  # it really swung up
    np.testing.assert_allclose(thetas, sol.y[0], atol=3e-3)
    # the contact held: normal force positive, friction inside the cone
    c = p.contact
    assert c.normal_force > 0 and c.friction_force < vehicle.contact.friction * c.normal_force


def test_pendulum_energy_conserved_without_resistances(vehicle: Vehicle) -> None:
    """Drag and resistances off; rotors 1, 4 make a moment that is a known function of theta,
    M = m g l cos(0.6) - K (theta - 0.6): the pendulum swings about 0.6 rad and its energy,
    kinetic + gravity + the moment's potential, drifts less than 0.1 % over 10 s."""
    v = tweak(vehicle, contact={"friction": 3.0},
              wheel={"rolling_resistance": 0.0, "gimbal_drag": 0.0,
                     "turning_resistance": 0.0, "turning_damping": 0.0},
              rotor={"drag_coefficient": 0.0})
    r, a = v.geometry.wheel_radius, v.geometry.arm
    th_eq, k_m = 0.6, 4.0  # at most 6.6 N a rotor: inside the 8.2 N the rotors can make
    m0 = v.weight * r * math.cos(th_eq)

    def moment(th: float) -> float:
        return m0 - k_m * (th - th_eq)

    def energy(th: float, thd: float) -> float:
        ip = v.inertia.ixx + v.mass * r * r
        pot_m = -(m0 * th - 0.5 * k_m * (th - th_eq) ** 2)
        return 0.5 * ip * thd**2 + v.weight * r * math.sin(th) + pot_m

    p = Plant(v)
    p.set_rotor_speeds(speeds(v, [6.0, 0.0, 0.0, 6.0]))
    while p.theta() < 0.3:
        p.run_steps(1)
    es, ths = [], []
    for _ in range(10000):
        f = moment(p.theta()) / (r + a) / 2.0
        p.set_rotor_speeds(speeds(v, [f, 0.0, 0.0, f]))
        p.run_steps(1)
        es.append(energy(p.theta(), p.theta_rate()))
        ths.append(p.theta())
    assert mode(p) is Mode.PIVOT and not p.events
    assert min(ths[-1000:]) < 0.45 and max(ths[-1000:]) > 0.75  # still swinging at 10 s
    # first-order symplectic: the energy oscillates (< 1 %) but does not drift
    e = np.array(es)
    assert np.ptp(e) < 0.01 * e[0]
    drift = e[-2000:].mean() - e[:2000].mean()
    assert abs(drift) < 1e-3 * e[:2000].mean()


def test_lift_off_from_flat_and_from_pivot(vehicle: Vehicle) -> None:
    w_h = rotor.hover_speed(vehicle.rotor, vehicle.weight)
    p = Plant(vehicle)
    p.set_rotor_speeds([1.1 * w_h] * 4)
    p.step(0.5)
    assert kinds(p) == [EventKind.LIFT_OFF] and "flat" in p.events[0].detail
    assert mode(p) is Mode.AIRBORNE and p.position()[2] > 0.1
    # pivot, then more vertical thrust on 1, 4 than the weight: the rim leaves the floor
    p = Plant(vehicle)
    p.set_rotor_speeds(speeds(vehicle, [6.0, 0.0, 0.0, 6.0]))
    p.step(0.1)
    assert mode(p) is Mode.PIVOT
    # all four rotors at 1.5 m g: the thrust acts near the CG, the pivot cannot hold it down
    p.set_rotor_speeds([1.5**0.5 * w_h] * 4)
    p.step(0.05)
    assert kinds(p) == [EventKind.LIFT_OFF] and "pivot" in p.events[0].detail
    assert mode(p) is Mode.AIRBORNE


def test_weak_thrust_stays_flat(vehicle: Vehicle) -> None:
    p = Plant(vehicle)
    p.set_rotor_speeds(speeds(vehicle, [5.0, 0.0, 0.0, 5.0]))  # (F1+F4) H < m g l
    p.step(0.5)
    assert mode(p) is Mode.FLAT and p.theta() == 0.0 and not p.events
    assert p.contact.normal_force == pytest.approx(vehicle.weight - 10.0)


def _swing_up(v: Vehicle, f: float, cut: float) -> Plant:
    """Lift with f [N] on rotors 1 and 4 until theta = cut [rad], then stop the rotors."""
    p = Plant(v)
    p.set_rotor_speeds(speeds(v, [f, 0.0, 0.0, f]))
    while p.theta() < cut:
        p.run_steps(1)
    p.set_rotor_speeds([0.0] * 4)
    p.step(2.0)
    return p


def test_overshooting_upright_tips_over_the_far_side(vehicle: Vehicle) -> None:
    p = _swing_up(vehicle, 6.5, 0.9)  # arrives at upright at about 3.5 rad/s
    ks = kinds(p)
    assert ks[0] is EventKind.TIP_OVER and "far side" in p.events[0].detail
    assert ks[-1] is EventKind.TOUCH_DOWN and mode(p) is Mode.FLAT
    assert p.theta() == pytest.approx(math.pi)  # upside down on the other face
    # a slower arrival (about 1 rad/s) is caught by the gimbals
    p = _swing_up(vehicle, 5.8, 0.9)
    assert mode(p) is Mode.UPRIGHT and not p.events
    assert p.theta() == pytest.approx(math.pi / 2, abs=1e-3)


def test_gentle_arrival_stays_upright(vehicle: Vehicle) -> None:
    """Eq. 6 computed torque brings it up slowly: the gimbals catch it."""
    ref = _eq6_vehicle(vehicle)
    p = Plant(vehicle)
    for _ in range(3000):
        th, thd = p.theta(), p.theta_rate()
        th_d = min(math.pi / 2, 0.05 + 0.8 * p.t)
        acc = 36.0 * (th_d - th) + 12.0 * (0.0 - thd)
        tau = pendulum.pivot_inertia(ref) * acc + pendulum.gravity_torque(ref, th)
        f = max(0.0, pendulum.thrust_for_torque(ref, tau) / 2.0)
        p.set_rotor_speeds(speeds(vehicle, [f, 0.0, 0.0, f]))
        p.step(0.001)
    assert mode(p) is Mode.UPRIGHT and not p.events
    assert p.theta() == pytest.approx(math.pi / 2, abs=0.01)


# -- upright: tip-over, slip, rolling ----------------------------------------------------------------
def test_tip_over_when_tipping_moment_wins(vehicle: Vehicle) -> None:
    # reversed rotors 1, 4: moment sum (R + y_i) F_i = 2 * 4.5 * 0.258 = 2.3 N m > m g w/2
    p = Plant(vehicle)
    p.place_upright()
    p.set_rotor_speeds(speeds(vehicle, [-4.5, 0.0, 0.0, -4.5]))
    p.step(1.5)
    ks = kinds(p)
    assert ks[0] is EventKind.TIP_OVER and "face" in p.events[0].detail
    assert ks[-1] is EventKind.TOUCH_DOWN and mode(p) is Mode.FLAT and p.theta() == 0.0
    # a moment the footprint carries (1 N x 0.258 m x 2 = 0.52 N m < 0.88 N m) does not tip it
    p = Plant(vehicle)
    p.place_upright()
    p.set_rotor_speeds(speeds(vehicle, [-1.0, 0.0, 0.0, -1.0]))
    p.step(1.0)
    assert mode(p) is Mode.UPRIGHT and not p.events
    assert abs(p.theta() - math.pi / 2) < 0.01


def test_sideways_slip_beyond_friction(vehicle: Vehicle) -> None:
    """A sideways push through the CG beyond mu N slides the vehicle; it sticks again."""
    mu = 0.25  # below w / (2 R_w): it slides before it tips
    v = tweak(vehicle, contact={"friction": mu})
    f = [1.5] * 4
    yaw, lateral, _ = rolling_wrench(v, f)
    assert abs(yaw) < 1e-9 and abs(lateral) > mu * v.weight
    p = Plant(v)
    p.place_upright()
    p.set_rotor_speeds(speeds(v, f))
    p.step(0.5)
    assert kinds(p) == [EventKind.SLIDE]
    assert p.contact.sliding and mode(p) is Mode.UPRIGHT
    assert p.contact.friction_force == pytest.approx(mu * p.contact.normal_force)
    # sliding to the right (thrust along body +z = world -y) under kinetic friction
    acc = (abs(lateral) - mu * v.weight) / v.mass
    assert p.position()[1] == pytest.approx(-0.5 * acc * 0.5**2, rel=0.03)
    p.set_rotor_speeds([0.0] * 4)
    p.step(0.5)
    assert kinds(p) == [EventKind.SLIDE, EventKind.STICK] and not p.contact.sliding
    assert mode(p) is Mode.UPRIGHT
    # the same push with good grip does not slide (and the gimbals carry the moment)
    p = Plant(tweak(v, contact={"friction": 0.8}))
    p.place_upright()
    p.set_rotor_speeds(speeds(v, [1.0] * 4))  # 4 N through the CG: 0.72 N m < m g w/2
    p.step(0.5)
    assert not p.events and abs(p.position()[1]) < 1e-3


def test_centripetal_slip_when_turning_too_fast(vehicle: Vehicle) -> None:
    v = tweak(vehicle, contact={"friction": 0.2})
    p = Plant(v)
    p.place_upright(wheel_rate=10.0, yaw_rate=0.5)  # m v r = 1.35 N < mu N = 2.9 N
    p.step(0.05)
    assert not p.events
    p.place_upright(wheel_rate=10.0, yaw_rate=2.0)  # m v r = 5.4 N > mu N
    p.step(0.05)
    assert EventKind.SLIDE in kinds(p)


def test_straight_rolling_follows_effective_mass(vehicle: Vehicle) -> None:
    p = Plant(vehicle)
    p.place_upright(heading=0.5)
    tau_s = 0.1
    p.set_servo_torque(tau_s)
    w = vehicle.wheel
    force = wheel.wheel_force(vehicle, wheel.wheel_torque(w, tau_s))
    m_eff = wheel.effective_mass(vehicle)
    drag = w.gimbal_drag + vehicle.rotor.drag_coefficient
    f0 = force - w.rolling_resistance * vehicle.weight
    x = vv = 0.0
    for _ in range(2000):  # the reference: the same ODE by exponential integration
        vv_new = f0 / drag + (vv - f0 / drag) * math.exp(-drag / m_eff * p.h)
        x += 0.5 * (vv + vv_new) * p.h
        vv = vv_new
    p.step(2.0)
    assert p.ground_speed() == pytest.approx(vv, rel=2e-3)
    assert p.wheel_rate() * vehicle.geometry.wheel_radius == pytest.approx(p.ground_speed())
    pos = p.position()
    np.testing.assert_allclose(pos, [x * math.cos(0.5), x * math.sin(0.5),
                                     vehicle.geometry.wheel_radius], rtol=3e-3, atol=1e-9)
    # no slip: distance = wheel angle x R
    assert p.wheel_angle() * vehicle.geometry.wheel_radius == pytest.approx(x, rel=3e-3)
    assert p.yaw() == pytest.approx(0.5) and mode(p) is Mode.UPRIGHT


def test_servo_current_limit(vehicle: Vehicle) -> None:
    p = Plant(vehicle)
    p.place_upright()
    p.set_servo_torque(50.0)
    p.step(0.01)
    assert p.servo_torque() == pytest.approx(wheel.servo_torque_limit(vehicle.wheel))
    assert p.servo_current() == pytest.approx(vehicle.wheel.current_limit)


def test_circle_matches_unicycle_kinematics(vehicle: Vehicle) -> None:
    drv = CircleDriver(vehicle, wheel_rate=1.0, radius=0.25, clockwise=True)
    p = Plant(vehicle)
    p.place_upright(x=1.0, y=-1.0, heading=0.3)
    r_w = vehicle.geometry.wheel_radius
    x, y, psi = 1.0, -1.0, 0.3
    pts = []
    for k in range(4000):
        if k % 20 == 0:
            drv.apply(p)
        p.run_steps(1)
        v, r = p.wheel_rate() * r_w, p.yaw_rate()  # the inputs of the unicycle
        psi += r * p.h
        x += v * math.cos(psi) * p.h
        y += v * math.sin(psi) * p.h
        pts.append(p.position()[:2])
    pos = p.position()
    assert abs(pos[0] - x) < 1e-3 and abs(pos[1] - y) < 1e-3
    assert p.yaw() == pytest.approx(psi, abs=1e-9)
    assert pos[2] == pytest.approx(r_w, abs=1e-4) and mode(p) is Mode.UPRIGHT
    # the path is the 0.25 m circle, clockwise
    late = np.array(pts[2000:])
    a_ = np.c_[2 * late, np.ones(len(late))]
    sol = np.linalg.lstsq(a_, (late**2).sum(axis=1), rcond=None)[0]
    radius = math.sqrt(sol[2] + sol[0] ** 2 + sol[1] ** 2)
    assert radius == pytest.approx(0.25, rel=0.02)
    assert p.yaw_rate() < 0 and not p.events


def test_rolling_power_calibration(vehicle: Vehicle) -> None:
    """Experiment 6: w_w = 1 rad/s on the 0.25 m circle draws the paper's 23.5 W (10 %)."""
    _, power, plant = _roll(vehicle, 6.0, 1000.0)
    assert power == pytest.approx(23.5, rel=0.10)
    assert power / vehicle.mass == pytest.approx(15.7, rel=0.10)
    assert plant.consumed_mah() > 0 and plant.battery_voltage() < 16.8
    # the rotors are doing the yaw couple, the servo the rolling
    assert np.all(np.abs(plant.rotor_speeds()) > 100.0)
    # flight costs an order of magnitude more
    assert hover_power(vehicle) > 10 * power


def test_couple_speeds_make_a_pure_couple(vehicle: Vehicle) -> None:
    w = couple_speeds(vehicle, 0.05)
    yaw, lateral, tip = rolling_wrench(vehicle, rotor.thrust(vehicle.rotor, w))
    assert yaw == pytest.approx(0.05) and abs(lateral) < 1e-9 and abs(tip) < 1e-9
    assert rotor_positions(vehicle).shape == (4, 2)


def test_same_seed_same_trajectory(vehicle: Vehicle) -> None:
    v = tweak(vehicle, contact={**vehicle.contact.model_dump(), "disturbance_force": 0.3})

    def run(seed: int) -> np.ndarray:
        p = Plant(v, seed=seed)
        p.place_upright()
        drv = CircleDriver(v)
        rows = []
        for _ in range(50):
            drv.apply(p)
            p.step(0.02)
            rows.append(p.state_vector())
        return np.array(rows)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_bad_input_is_refused(vehicle: Vehicle) -> None:
    p = Plant(vehicle)
    with pytest.raises(ValueError, match="4 speeds"):
        p.set_rotor_commands(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        p.set_rotor_commands(np.array([0.0, math.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        p.set_servo_torque(math.inf)
    with pytest.raises(ValueError, match="dt"):
        p.step(-1.0)
    with pytest.raises(ValueError, match="1000"):
        Plant(vehicle, rate=500.0)


@pytest.mark.parametrize("scenario", ["pivot", "upright-turning", "flat-sliding", "airborne"])
def test_reported_state_is_consistent(vehicle: Vehicle, scenario: str) -> None:
    """Velocity and body rates are the derivatives of position and attitude, in every mode."""
    p = Plant(vehicle)
    if scenario == "pivot":
        p.place_flat(yaw=0.7)
        p.set_servo_torque(0.05)
        p.set_rotor_speeds(speeds(vehicle, [6.0, 0.0, 0.0, 6.0]))
        p.step(0.2)
        assert mode(p) is Mode.PIVOT
    elif scenario == "upright-turning":
        p.place_upright(heading=-0.4, wheel_rate=2.0, yaw_rate=0.8)
        p.step(0.1)
        assert mode(p) is Mode.UPRIGHT
    elif scenario == "flat-sliding":
        p.place_airborne((0.0, 0.0, 0.01), velocity=(1.0, 0.5, -0.5),
                         attitude=(math.cos(0.5), 0.0, 0.0, math.sin(0.5)),
                         body_rates=(0.0, 0.0, 3.0))
        p.step(0.02)
        assert mode(p) is Mode.FLAT
    else:
        p.place_airborne((0.0, 0.0, 3.0), body_rates=(1.0, -2.0, 0.5))
        p.step(0.1)
    x0, q0, v0, w0 = p.position(), p.attitude(), p.velocity(), p.body_rates()
    p.run_steps(1)
    x1, q1 = p.position(), p.attitude()
    v1, w1 = p.velocity(), p.body_rates()
    np.testing.assert_allclose((x1 - x0) / p.h, 0.5 * (v0 + v1), atol=5e-3)
    # q' = 1/2 q (0, w)
    wm = 0.5 * (w0 + w1)
    qm = 0.5 * (q0 + q1)
    w_, x_, y_, z_ = qm
    qdot = 0.5 * np.array([-x_ * wm[0] - y_ * wm[1] - z_ * wm[2],
                           w_ * wm[0] + y_ * wm[2] - z_ * wm[1],
                           w_ * wm[1] - x_ * wm[2] + z_ * wm[0],
                           w_ * wm[2] + x_ * wm[1] - y_ * wm[0]])
    np.testing.assert_allclose((q1 - q0) / p.h, qdot, atol=2e-2)  # O(h) of the friction
    assert abs(np.linalg.norm(q1) - 1.0) < 1e-12


@pytest.mark.parametrize(("yaw_rate", "side"), [(2.5, "far side"), (-2.5, "back to the face")])
def test_turning_too_fast_tips_to_the_outside(vehicle: Vehicle, yaw_rate: float,
                                              side: str) -> None:
    """Centrifugal (m v r l = 1.2 N m) and wheel gyroscope beat the footprint (0.88 N m)."""
    p = Plant(vehicle)
    p.place_upright(wheel_rate=10.0, yaw_rate=yaw_rate)
    p.step(0.3)
    ks = kinds(p)
    assert ks[0] is EventKind.TIP_OVER and p.events[0].detail == side
    # a gentle turn is carried
    p = Plant(vehicle)
    p.place_upright(wheel_rate=10.0, yaw_rate=yaw_rate / 5)
    p.step(0.05)  # (the turning resistance stops the turn after about 0.25 s)
    assert not p.events and mode(p) is Mode.UPRIGHT and p.yaw_rate() * yaw_rate > 0
    # outward lean: turning left (ccw) leans right, i.e. theta > pi/2
    assert (p.theta() - math.pi / 2) * yaw_rate > 1e-4


@settings(max_examples=15, deadline=None)
@given(start=st.sampled_from(["flat", "upright", "air"]),
       cmds=st.lists(st.tuples(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4),
                               st.floats(-1.0, 1.0)), min_size=1, max_size=8))
def test_random_inputs_keep_the_state_physical(vehicle: Vehicle, start: str,
                                               cmds: list[tuple[list[float], float]]) -> None:
    """Whatever the inputs: finite state, unit quaternion, nothing below the floor, normal
    force >= 0 while touching, and events in time order."""
    p = Plant(vehicle)
    if start == "upright":
        p.place_upright(wheel_rate=2.0)
    elif start == "air":
        p.place_airborne((0.0, 0.0, 0.5))
    w_max = 3000.0
    r_w = vehicle.geometry.wheel_radius
    for rotor_cmd, servo in cmds:
        p.set_rotor_commands(np.array(rotor_cmd) * w_max)
        p.set_servo_torque(servo)
        for _ in range(10):
            p.step(0.01)
            s = p.state_vector()
            assert np.all(np.isfinite(s))
            assert abs(np.linalg.norm(p.attitude()) - 1.0) < 1e-9
            # the rim's lowest point stays on or above the floor
            rot = _rotm(p.attitude())
            low = p.position()[2] - r_w * math.hypot(rot[2, 0], rot[2, 1])
            assert low > -2e-3
            if p.on_ground():
                assert p.contact.normal_force >= 0.0
    ts = [e.t for e in p.events]
    assert ts == sorted(ts)


def test_skidding_touch_down_spins_the_wheel_up_and_sticks(vehicle: Vehicle) -> None:
    """Landing upright at 1 m/s on a still wheel skids; friction spins the wheel up until it
    rolls: angular momentum about the contact gives v = m v0 / (m + I_w / R^2)."""
    vehicle = tweak(vehicle, wheel={"rolling_resistance": 0.0, "gimbal_drag": 0.0},
                    rotor={"drag_coefficient": 0.0})
    p = Plant(vehicle)
    r_w = vehicle.geometry.wheel_radius
    p.place_airborne((0.0, 0.0, r_w + 1e-4), velocity=(1.0, 0.0, -0.05),
                     attitude=(math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0))
    p.step(0.3)
    assert kinds(p) == [EventKind.TOUCH_DOWN, EventKind.SLIDE, EventKind.STICK]
    assert mode(p) is Mode.UPRIGHT and not p.contact.sliding
    v_roll = vehicle.mass * 1.0 / wheel.effective_mass(vehicle)
    assert p.ground_speed() == pytest.approx(v_roll, rel=0.01)
    assert p.wheel_rate() * r_w == pytest.approx(p.ground_speed())
