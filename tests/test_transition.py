"""The computed-torque transition against a pivoting pendulum written here: Eq. 6, 30 ms rotor
lag, sensor noise, the floor at theta = 0 and the horn gimbals' upright support (written out
here from the vehicle's description, independently of controllers.pendulum.Support)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from rqd.config import Config
from rqd.config.vehicle import Vehicle
from rqd.controllers import pendulum
from rqd.controllers.transition import (
    TransitionController,
    contact_force,
    contact_ok,
    min_jerk,
)

DT = 0.005  # 200 Hz, the daemon's transition rate


@dataclass
class Run:
    theta: list[float] = field(default_factory=list)
    phase: str = ""
    reason: str = ""
    t: float = 0.0
    contact_violations: int = 0
    touchdown_rate: float | None = None
    saturated: set[str] = field(default_factory=set)
    min_torque: float = 0.0
    min_thrust: float = 0.0
    released_at: float | None = None


def gimbals(vehicle: Vehicle, theta: float, rate: float, engaged: bool) -> tuple[float, bool]:
    """(support moment [N m], still engaged): standing on the footprint of width w the gimbals
    push back like a 300 N m/rad spring, at most m g w/2; past atan(w/2 / l) they let go."""
    half_w, l_ = vehicle.geometry.width_rolling / 2, vehicle.geometry.pivot_to_cg
    c = vehicle.contact
    d = theta - math.pi / 2
    if engaged and abs(d) > math.atan(half_w / l_):
        engaged = False
    if not engaged and abs(d) < c.support_engage_angle:
        engaged = True
    if not engaged:
        return 0.0, False
    cap = vehicle.mass * vehicle.gravity * half_w
    return float(np.clip(-c.support_stiffness * d - c.support_damping * rate, -cap, cap)), True


def simulate(vehicle: Vehicle, ctl: TransitionController, target: str, theta: float,
             rate: float = 0.0, seconds: float = 10.0, seed: int = 0,
             stall: tuple[float, float] | None = None, say_stale: bool = True) -> Run:
    """Eq. 6 pendulum on the rim with the upright support, floor at theta = 0, 30 ms rotor
    lag, sensor noise; a vehicle starting upright stands on its gimbals. During ``stall``
    (t0, t1) [s] the plant freezes (as the fakes' plant does when its process stalls) and the
    controller gets the last measurement again, marked stale if ``say_stale``."""
    rng = np.random.default_rng(seed)
    meas = (theta, rate)
    thrust = np.zeros(4)
    out = Run()
    ctl.start(target, theta, rate, 0.0)  # type: ignore[arg-type]
    mu = vehicle.contact.friction
    engaged = abs(theta - math.pi / 2) < 1e-9
    for i in range(round(seconds / DT)):
        t = i * DT
        stalled = stall is not None and stall[0] <= t < stall[1]
        if not stalled:
            meas = (theta + rng.normal(0, 0.002), rate + rng.normal(0, 0.005))
        cmd, st = ctl.compute(meas, target, t,  # type: ignore[arg-type]
                              fresh=not (stalled and say_stale))
        out.saturated |= set(st.saturated)
        if stalled:
            out.theta.append(theta)
            continue
        out.min_torque = min(out.min_torque, cmd.torque)
        for _ in range(5):
            h = DT / 5
            thrust += (cmd.thrusts - thrust) * h / vehicle.rotor.time_constant
            f = float(thrust[0] + thrust[3])
            out.min_thrust = min(out.min_thrust, f)
            was = engaged
            ms, engaged = gimbals(vehicle, theta, rate, engaged)
            if was and not engaged and out.released_at is None:
                out.released_at = t
            if theta > 1e-6 and not contact_ok(vehicle, theta, rate, f, mu, support=ms):
                out.contact_violations += 1
            rate += pendulum.angular_acceleration(vehicle, theta, f *
                                                  vehicle.geometry.pivot_to_thrust, ms) * h
            theta += rate * h
            if theta <= 0.0:
                if out.touchdown_rate is None and rate < 0:
                    out.touchdown_rate = -rate
                theta, rate = 0.0, max(rate, 0.0)
        out.theta.append(theta)
        out.phase, out.reason, out.t = cmd.phase, st.reason, t
        if cmd.phase in ("done", "aborted", "failed"):
            break
    return out


def test_min_jerk_profile() -> None:
    assert min_jerk(0.0, 1.0, 2.0, 0.0) == (0.0, 0.0, 0.0)
    assert min_jerk(0.0, 1.0, 2.0, 2.0) == (1.0, 0.0, 0.0)
    p, v, a = min_jerk(0.0, 1.0, 2.0, 1.0)
    assert p == pytest.approx(0.5) and v == pytest.approx(15 / 16) and a == pytest.approx(0.0)


def test_contact_force_at_rest_is_weight(vehicle: Vehicle) -> None:
    """Held still by exactly the gravity torque, the rim carries the rest of the weight."""
    theta = 0.7
    f = pendulum.gravity_torque(vehicle, theta) / vehicle.geometry.pivot_to_thrust
    rx, rz = contact_force(vehicle, theta, 0.0, f)
    # with theta'' = 0 the floor's force balances thrust and weight
    assert rz == pytest.approx(vehicle.weight - f * math.cos(theta))
    assert rx == pytest.approx(f * math.sin(theta))


def test_stands_up_without_overshoot_or_slip(sim_config: Config) -> None:
    v = sim_config.vehicle
    ctl = TransitionController(sim_config.controllers.transition, v)
    run = simulate(v, ctl, "upright", 0.0)
    assert run.phase == "done", run.reason
    assert math.degrees(max(run.theta) - math.pi / 2) <= 3.0
    assert run.theta[-1] == pytest.approx(math.pi / 2, abs=0.03)
    assert run.contact_violations == 0
    assert run.t < sim_config.controllers.transition.timeout


def test_lies_down_softly(sim_config: Config) -> None:
    """From upright on the gimbals: push past their m g w/2, follow the reference down, touch
    down slowly."""
    v = sim_config.vehicle
    tc = sim_config.controllers.transition
    ctl = TransitionController(tc, v)
    run = simulate(v, ctl, "flat", math.pi / 2, seconds=8.0)
    assert run.phase == "done", run.reason
    assert run.theta[-1] <= tc.done_angle
    assert run.contact_violations == 0
    assert min(run.theta) >= 0.0
    assert run.touchdown_rate is not None and run.touchdown_rate <= tc.touchdown_rate_max
    # it had to break out of the support: a tipping torque beyond the footprint's moment
    cap = v.mass * v.gravity * v.geometry.width_rolling / 2
    assert run.min_torque < -cap
    assert run.released_at is not None and run.released_at < tc.duration


def test_lie_down_with_support_unknown_to_the_plant_still_tracks(sim_config: Config) -> None:
    """Started from inside the window but off the gimbals (theta = 80 deg, nothing holds it),
    the controller does not count on a support and lies down all the same."""
    v = sim_config.vehicle
    tc = sim_config.controllers.transition
    ctl = TransitionController(tc, v)
    run = simulate(v, ctl, "flat", math.radians(80.0), seconds=8.0)
    assert run.phase == "done", run.reason
    assert run.contact_violations == 0
    assert run.touchdown_rate is not None and run.touchdown_rate <= tc.touchdown_rate_max


def test_overshoot_is_braked(sim_config: Config) -> None:
    """Near upright and rising so fast that, unpowered, it would pass upright with energy to
    spare: the brake reverses rotors 1 and 4 at once and the gimbals catch it."""
    v = sim_config.vehicle
    theta0, rate0 = 1.25, 4.5
    kinetic = 0.5 * pendulum.pivot_inertia(v) * rate0**2
    climb = v.weight * v.geometry.pivot_to_cg * (1.0 - math.sin(theta0))
    assert kinetic > 3.0 * climb  # coasting, it would tip over the far side
    ctl = TransitionController(sim_config.controllers.transition, v)
    run = simulate(v, ctl, "upright", theta0, rate=rate0)
    assert "brake" in run.saturated
    assert run.min_thrust < 0.0  # reversed spin
    assert math.degrees(max(run.theta) - math.pi / 2) <= 3.0
    assert run.phase == "done", run.reason


def test_capped_thrust_aborts_back_to_flat(sim_config: Config) -> None:
    """Rotors too weak to lift (3.8 N each, 10.2 N needed by the pair): abort, lie back."""
    base = sim_config.vehicle
    weak = base.model_copy(update={"rotor": base.rotor.model_copy(update={"thrust_max": 3.8})})
    ctl = TransitionController(sim_config.controllers.transition, weak)
    run = simulate(weak, ctl, "upright", 0.0)
    assert run.phase == "aborted"
    assert "aborted" in run.reason and "returning flat" in run.reason
    assert "thrust" in run.reason
    assert run.theta[-1] <= sim_config.controllers.transition.done_angle
    assert run.contact_violations == 0
    # asking again for the same target does not retry by itself
    cmd, st = ctl.compute((0.0, 0.0), "upright", 20.0)
    assert cmd.phase == "aborted" and not st.ok


def test_abort_from_upright_heads_back_upright(sim_config: Config) -> None:
    """A timeout while lying down goes back to upright, the side it came from."""
    v = sim_config.vehicle
    tc = sim_config.controllers.transition.model_copy(update={"timeout": 0.5})
    ctl = TransitionController(tc, v)
    run = simulate(v, ctl, "flat", math.pi / 2, seconds=6.0)
    assert run.phase == "aborted", run.reason
    assert "returning upright" in run.reason
    assert run.theta[-1] == pytest.approx(math.pi / 2, abs=0.05)


def test_bad_input_is_safe(sim_config: Config) -> None:
    ctl = TransitionController(sim_config.controllers.transition, sim_config.vehicle)
    cmd, st = ctl.compute((float("nan"), 0.0), "upright", 0.0)
    assert not st.ok and "not finite" in st.reason
    assert np.all(cmd.thrusts == 0.0)
    cmd, st = ctl.compute((0.0,), "upright", 0.0)  # type: ignore[arg-type]
    assert not st.ok and "measurement" in st.reason
    cmd, st = ctl.compute((0.0, 0.0), None, 0.0)
    assert st.ok and cmd.phase == "idle"


def test_on_the_floor_the_rotors_hand_over_the_weight(sim_config: Config) -> None:
    """Lying down and already on the floor while the reference is still above it: the lift
    never exceeds the gravity hold (it would pivot the vehicle back up) and reaches zero
    within done_time."""
    v = sim_config.vehicle
    tc = sim_config.controllers.transition
    ctl = TransitionController(tc, v)
    ctl.start("flat", 0.3, -0.5, 0.0)
    hold = pendulum.gravity_torque(v, 0.0)
    torques = []
    for i in range(200):
        t = 1.6 + i * DT  # reference still about 0.05 rad up, vehicle on the floor
        cmd, st = ctl.compute((0.0, 0.0), "flat", t)
        torques.append(cmd.torque)
        assert st.ok, st.reason
    assert max(torques) <= hold + 1e-9
    n_ramp = round(tc.done_time / DT) + 1
    assert all(tq == pytest.approx(0.0, abs=1e-9) for tq in torques[n_ramp:])
    assert ctl.phase == "done" and ctl.touchdown_rate == 0.0


def test_a_stalled_attitude_holds_the_reference_instead_of_aborting(sim_config: Config) -> None:
    """0.3 s without attitude in the middle of standing up (a stalled process: the fakes'
    plant freezes with it): the reference waits and the last command repeats, so the stand-up
    finishes as if nothing happened. Judged on the stale value instead, the reference runs
    away from it and the tracking error aborts (what a loaded CI host showed)."""
    v = sim_config.vehicle
    tc = sim_config.controllers.transition
    stall = (0.8, 1.1)  # mid-lift, near the reference's top speed
    held = simulate(v, TransitionController(tc, v), "upright", 0.0, stall=stall)
    assert held.phase == "done", held.reason
    assert math.degrees(max(held.theta) - math.pi / 2) <= 3.0
    assert held.contact_violations == 0
    blind = simulate(v, TransitionController(tc, v), "upright", 0.0, stall=stall,
                     say_stale=False)
    assert blind.phase == "aborted" and "tracking error" in blind.reason


def test_stale_theta_repeats_the_last_command_and_times_out(sim_config: Config) -> None:
    v = sim_config.vehicle
    tc = sim_config.controllers.transition
    ctl = TransitionController(tc, v)
    ctl.start("upright", 0.0, 0.0, 0.0)
    first, _ = ctl.compute((0.0, 0.0), "upright", 0.0)
    cmd, st = ctl.compute((0.0, 0.0), "upright", 0.5, fresh=False)
    assert np.array_equal(cmd.thrusts, first.thrusts) and cmd.theta_ref == first.theta_ref
    assert st.ok and "theta stale" in st.reason and ctl.held == pytest.approx(0.5)
    # fresh again: the reference resumes where it waited (0.5 s of 0.6 s ran on fresh time)
    _, _ = ctl.compute((0.0, 0.0), "upright", 0.6)
    assert ctl.last_cmd is not None
    assert ctl.last_cmd.theta_ref == pytest.approx(min_jerk(0.0, math.pi / 2, tc.duration,
                                                            0.1)[0])
    # stale for ever: the leg's timeout still runs (wall time) and heads back flat
    cmd, st = ctl.compute((0.0, 0.0), "upright", tc.timeout + 0.1, fresh=False)
    assert cmd.phase == "aborting" and "timeout" in st.reason and not st.ok


def test_a_transition_that_starts_stale_commands_nothing(sim_config: Config) -> None:
    ctl = TransitionController(sim_config.controllers.transition, sim_config.vehicle)
    cmd, st = ctl.compute((0.0, 0.0), "upright", 0.0, fresh=False)
    assert np.all(cmd.thrusts == 0.0) and "theta stale" in st.reason
