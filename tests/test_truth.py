"""The plant's own truth ([fakes.truth]), one truth for thrust, and the uncertainty profiles."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from rqd.config import Config, ConfigError, parse_config
from rqd.config.truth import Truth, true_vehicle
from rqd.config.vehicle import Vehicle
from rqd.controllers import rotor, wheel
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.mocap import MocapSensor
from rqd.drivers.fake.plant import Mode, Plant
from rqd.drivers.fake.profiles import PROFILES, sample, table, with_truth


def test_thrust_max_follows_from_top_speed(vehicle: Vehicle) -> None:
    top = vehicle.dshot.top_speed
    assert vehicle.rotor.thrust_max == pytest.approx(vehicle.rotor.k_f * top * top)
    assert vehicle.rotor.thrust_rev_max == pytest.approx(vehicle.rotor.k_f_rev * top * top)
    assert 8.0 < vehicle.rotor.thrust_max < 8.5   # not the 15 N the spec once guessed


def test_thrust_max_that_disagrees_is_refused(sim_config: Config) -> None:
    data = sim_config.model_dump(mode="json")
    data["vehicle"]["rotor"]["thrust_max"] = 15.0
    with pytest.raises(ConfigError) as e:
        parse_config(data)
    assert "rotor.thrust_max" in str(e.value) and "top speed" in str(e.value)
    data["vehicle"]["rotor"]["thrust_max"] = sim_config.vehicle.rotor.thrust_max * 1.01
    parse_config(data)  # within the agreement


def test_no_truth_is_the_nominal_vehicle(sim_config: Config) -> None:
    assert sim_config.fakes.truth.nominal
    v = sim_config.vehicle
    assert true_vehicle(v, Truth()) is v
    a, b = Plant(v), Plant(v, truth=Truth())
    for p in (a, b):
        p.place_upright(wheel_rate=1.0)
        p.set_servo_torque(0.05)
        p.set_rotor_speeds([300.0, 300.0, -300.0, -300.0])
        p.run_steps(2000)
    assert np.array_equal(a.state_vector(), b.state_vector())


def test_true_vehicle_scales_what_it_names(vehicle: Vehicle) -> None:
    t = Truth(mass_rel=0.1, ixx_rel=-0.2, k_f_rel=(0.1, 0.1, 0.1, 0.1),
              rolling_resistance_rel=0.5, torque_constant_rel=-0.1, servo_friction=0.01)
    tv = true_vehicle(vehicle, t)
    assert tv.mass == pytest.approx(1.1 * vehicle.mass)
    assert tv.inertia.ixx == pytest.approx(0.8 * vehicle.inertia.ixx)
    assert tv.rotor.k_f == pytest.approx(1.1 * vehicle.rotor.k_f)
    assert tv.rotor.thrust_max == pytest.approx(1.1 * vehicle.rotor.thrust_max)  # one truth
    assert tv.wheel.rolling_resistance == pytest.approx(1.5 * vehicle.wheel.rolling_resistance)
    assert tv.wheel.torque_constant == pytest.approx(0.9 * vehicle.wheel.torque_constant)
    assert tv.wheel.wheel_bearing_friction == pytest.approx(
        vehicle.wheel.wheel_bearing_friction + 0.01)
    assert t.deviations().keys() == {"mass_rel", "ixx_rel", "k_f_rel", "rolling_resistance_rel",
                                     "torque_constant_rel", "servo_friction"}


def test_each_rotor_its_own_thrust(vehicle: Vehicle) -> None:
    p = Plant(vehicle, truth=Truth(k_f_rel=(0.1, 0.0, -0.1, 0.0),
                                   k_f_rev_rel=(0.0, 0.2, 0.0, 0.0)))
    p.set_rotor_speeds([2000.0, -2000.0, 2000.0, 2000.0])
    f = p.thrusts()
    k = vehicle.rotor.k_f * 2000.0**2
    assert f == pytest.approx([1.1 * k, -1.2 * vehicle.rotor.k_f_rev * 2000.0**2, 0.9 * k, k])


def test_rotors_stop_at_dshot_top_speed(vehicle: Vehicle) -> None:
    p = Plant(vehicle)
    p.set_rotor_commands(np.array([1e5, -1e5, 0.0, 0.0]))
    p.run_steps(1000)
    top = vehicle.dshot.top_speed
    assert p.rotor_speeds()[:2] == pytest.approx([top, -top], rel=1e-3)
    assert p.thrusts()[0] == pytest.approx(vehicle.rotor.thrust_max, rel=2e-3)


def _reversal(vehicle: Vehicle, truth: Truth) -> tuple[float, float]:
    """(time the rotor sits at zero, time to reach -90 % of the reversed speed) [s]."""
    p = Plant(vehicle, truth=truth)
    p.set_rotor_speeds([1500.0, 0.0, 0.0, 0.0])
    p.set_rotor_commands(np.array([-1500.0, 0.0, 0.0, 0.0]))
    at_zero, t90 = 0, math.nan
    for n in range(1, 2000):
        p.run_steps(1)
        w = p.rotor_speeds()[0]
        at_zero += w == 0.0
        if w < -0.9 * 1500.0:
            t90 = n * p.h
            break
    return at_zero * p.h, t90


def test_esc_reversal_waits_at_zero(vehicle: Vehicle) -> None:
    z0, t0 = _reversal(vehicle, Truth())
    z1, t1 = _reversal(vehicle, Truth(esc_reversal_delay=0.025))
    assert z0 == 0.0                              # the nominal lag runs straight through zero
    assert z1 == pytest.approx(0.025, abs=0.0015)
    assert t1 - t0 > 0.02                          # the reversal arrives later


def test_esc_dead_band_stops_slow_commands(vehicle: Vehicle) -> None:
    p = Plant(vehicle, truth=Truth(esc_dead_band=150.0))
    p.set_rotor_commands(np.array([100.0, 200.0, -100.0, -200.0]))
    p.run_steps(300)
    w = p.rotor_speeds()
    assert w[0] == 0.0 and w[2] == 0.0
    assert w[1] == pytest.approx(200.0, rel=1e-3) and w[3] == pytest.approx(-200.0, rel=1e-3)


def _roll_speed(vehicle: Vehicle, truth: Truth, tau: float = 0.2, n: int = 500) -> Plant:
    p = Plant(vehicle, truth=truth)
    p.place_upright(wheel_rate=0.5)
    p.set_servo_torque(tau)
    p.run_steps(n)
    return p


def test_heavier_truth_accelerates_less(vehicle: Vehicle) -> None:
    a = _roll_speed(vehicle, Truth()).ground_speed()
    b = _roll_speed(vehicle, Truth(mass_rel=0.2)).ground_speed()
    c = _roll_speed(vehicle, Truth(torque_constant_rel=0.2)).ground_speed()
    assert b < a < c


def test_servo_applies_its_true_torque_constant(vehicle: Vehicle) -> None:
    p = _roll_speed(vehicle, Truth(torque_constant_rel=-0.1), tau=0.1, n=1)
    assert p.servo_torque() == pytest.approx(0.09)
    # the current that flows is what the servo's nominal k_t said it would be
    assert p.servo_current() == pytest.approx(0.1 / vehicle.wheel.torque_constant)


def test_wheel_slip_rolls_short(vehicle: Vehicle) -> None:
    p = Plant(vehicle, truth=Truth(wheel_slip=0.05))
    p.place_upright(wheel_rate=1.0)
    p.run_steps(10)
    assert p.ground_speed() == pytest.approx(0.95 * p.wheel_rate() * vehicle.geometry.wheel_radius,
                                             rel=1e-6)


def test_cg_along_axle_is_a_standing_tipping_moment(vehicle: Vehicle) -> None:
    """Upright with the CG 5 mm off the wheel plane (toward the face that is up lying flat)
    the gimbals carry m g e: theta settles past pi/2 by m g e / k_s."""
    e = 0.005
    p = Plant(vehicle, truth=Truth(cg_along_axis=e))
    p.place_upright()
    p.run_steps(3000)
    want = vehicle.weight * e / vehicle.contact.support_stiffness
    assert p.mode is Mode.UPRIGHT
    assert p.theta() - math.pi / 2 == pytest.approx(want, rel=0.05)


def test_cg_across_changes_the_lift_torque(vehicle: Vehicle) -> None:
    """Lying flat, rotors 1 and 4 tip the vehicle up about the far rim once their moment beats
    the weight's: a CG moved 1 cm toward the lifting rotors (body +y), away from the pivot,
    needs more thrust (H_g = R_w + 1 cm)."""
    def lifts(cgy: float, f: float) -> bool:
        p = Plant(vehicle, truth=Truth(cg_across_axis=(0.0, cgy)))
        p.set_rotor_speeds(rotor.speed_for_thrust(vehicle.rotor, [f, 0.0, 0.0, f]).omega)
        p.run_steps(50)
        return p.theta() > 1e-4
    r, a = vehicle.geometry.wheel_radius, vehicle.geometry.arm
    f_nom = vehicle.weight * r / (2 * r + 2 * a)  # F1 + F4 = W R / (R + a), each half
    assert lifts(0.0, 1.02 * f_nom) and not lifts(0.0, 0.98 * f_nom)
    f_cg = vehicle.weight * (r + 0.01) / (2 * r + 2 * a)
    assert lifts(0.01, 1.02 * f_cg) and not lifts(0.01, 0.98 * f_cg)


def test_floor_torque_is_seeded(vehicle: Vehicle) -> None:
    def run(seed: int) -> np.ndarray:
        p = Plant(vehicle, seed=seed, truth=Truth(floor_torque=0.02))
        p.place_upright(wheel_rate=1.0)
        p.run_steps(3000)
        return p.state_vector()
    assert np.array_equal(run(4), run(4))
    assert not np.array_equal(run(4), run(5))
    assert not np.array_equal(run(4), _roll_speed(vehicle, Truth(), 0.0, 3000).state_vector())


def test_floor_compliance_damps_a_pivot(vehicle: Vehicle) -> None:
    """Lifted to 0.8 rad by rotors 1 and 4 and dropped: the foam's damping over the contact
    patch slows the fall back onto the face."""
    def swing(truth: Truth) -> float:
        p = Plant(vehicle, truth=truth)
        p.set_rotor_speeds(rotor.speed_for_thrust(vehicle.rotor, [6.0, 0.0, 0.0, 6.0]).omega)
        while p.theta() < 0.8:
            p.run_steps(1)
        p.set_rotor_speeds([0.0, 0.0, 0.0, 0.0])
        while p.mode is Mode.PIVOT:
            p.run_steps(1)
        return float(p.touchdown_rate or 0.0)
    assert swing(Truth(floor_compliance=True)) < swing(Truth())


def test_mocap_latency_and_jitter(sim_config: Config) -> None:
    p = Plant(sim_config.vehicle)
    s = sim_config.fakes.sensors
    m = MocapSensor(s, seed=2, truth=Truth(mocap_latency_offset=0.005, mocap_jitter=0.004))
    arrivals = []
    for _ in range(2000):
        arrivals += m.poll(p)
        p.run_steps(1)
    lat = np.array([a - smp.t for a, smp in arrivals])
    assert lat.min() >= s.mocap_latency + 0.005 - 1e-9
    assert lat.max() <= s.mocap_latency + 0.009 + p.h
    assert lat.std() > 5e-4
    assert all(b[0] >= a[0] for a, b in itertools.pairwise(arrivals))


def test_fake_fc_gyro_reads_the_bias(sim_config: Config) -> None:
    bias = (0.004, -0.003, 0.002)
    p = Plant(sim_config.vehicle, truth=Truth(gyro_bias=bias))
    fc = FakeFC(sim_config, p, now=0.0)
    r = fc.sense().rates  # FRD
    assert r == pytest.approx((bias[0], -bias[1], -bias[2]))


def test_profiles_are_reproducible_and_documented() -> None:
    assert sample("none", 5).nominal
    for name in ("default", "harsh"):
        a, b = sample(name, 7), sample(name, 7)
        assert a == b and a.profile == name and a.seed == 7
        assert a != sample(name, 8)
        assert all(r.reason for r in PROFILES[name].values())
        assert table(name).count("\n") == len(PROFILES[name]) + 1
    with pytest.raises(ValueError, match="no uncertainty profile"):
        sample("gentle", 1)


def test_default_is_at_least_as_wide_as_the_issue_measured() -> None:
    """Issue 19 measured the stack against mass +-8 %, inertias +-20 %, k_f +-10 %, k_m and
    k_f,rev +-15 %, motor lag +-50 %, resistances +-50 %, k_t +-10 %, H_g +-5 %, 0.3 N."""
    d = PROFILES["default"]
    wide = {"mass_rel": 0.08, "ixx_rel": 0.2, "iyy_rel": 0.2, "izz_rel": 0.2,
            "yaw_rolling_rel": 0.2, "k_f_rel": 0.1, "k_m_rel": 0.15, "k_f_rev_rel": 0.15,
            "time_constant_rel": 0.5, "rolling_resistance_rel": 0.5,
            "turning_resistance_rel": 0.5, "turning_damping_rel": 0.5, "gimbal_drag_rel": 0.5,
            "torque_constant_rel": 0.1, "cg_across_axis": 0.05 * 0.18}
    for k, w in wide.items():
        assert d[k].lo <= -w + 1e-12 and d[k].hi >= w - 1e-12, k
    assert d["floor_force"].lo <= 0.3 <= d["floor_force"].hi


def test_harsh_is_wider_than_default() -> None:
    for k, r in PROFILES["default"].items():
        h = PROFILES["harsh"][k]
        assert h.lo <= r.lo and h.hi >= r.hi, k


def test_with_truth_leaves_the_controllers_view(sim_config: Config) -> None:
    t = sample("default", 3)
    cfg = with_truth(sim_config, t)
    assert cfg.vehicle == sim_config.vehicle and cfg.fakes.truth == t
    plant = Plant.from_config(cfg)
    assert plant.nominal == sim_config.vehicle
    assert plant.vehicle.mass != sim_config.vehicle.mass
    assert wheel.effective_mass(plant.vehicle) != wheel.effective_mass(cfg.vehicle)


def _stand_up(sim_config: Config, truth: Truth, ki: float) -> tuple[str, Plant]:
    """The transition controller (nominal model, integral gain ki) standing a true plant up."""
    from rqd.controllers.transition import TransitionController

    v = sim_config.vehicle
    tc = sim_config.controllers.transition.model_copy(update={"ki": ki})
    ctl = TransitionController(tc, v)
    p = Plant(v, truth=truth)
    phase = "idle"
    for i in range(int(8.0 * 200)):
        cmd, _ = ctl.compute((p.theta(), p.theta_rate()), "upright", i / 200)
        phase = cmd.phase
        if phase in ("done", "aborted", "failed"):
            break
        p.set_rotor_commands(rotor.speed_for_thrust(v.rotor, cmd.thrusts).omega)
        p.run_steps(5)
    p.set_rotor_commands(np.zeros(4))
    p.run_steps(1000)
    return phase, p


def test_stand_up_tolerates_a_cg_off_the_wheel_plane(sim_config: Config) -> None:
    """A CG 4 mm off the wheel plane moves the balance point 1.3 deg past upright: without
    integral action the controller settled short of the gimbals and the vehicle fell back
    once the rotors let go (a campaign found it); with it, it stands on the gimbals."""
    t = Truth(cg_along_axis=-0.004, k_f_rel=(-0.08, 0.0, 0.0, -0.08))
    phase, p = _stand_up(sim_config, t, 40.0)
    assert phase == "done" and p.mode is Mode.UPRIGHT
    phase0, p0 = _stand_up(sim_config, t, 0.0)
    assert p0.mode is not Mode.UPRIGHT or phase0 != "done"
