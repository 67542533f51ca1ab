"""The horn gimbals' upright support (controllers.pendulum.Support): its numbers, its rule, and
the plant and the transition controller that share it, closed loop on the full plant."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rqd.config import Config
from rqd.config.vehicle import Vehicle
from rqd.controllers import mixer, pendulum, rotor
from rqd.controllers.transition import TransitionController
from rqd.drivers.fake.plant import EventKind, Mode, Plant

UP = math.pi / 2


def test_support_numbers(vehicle: Vehicle) -> None:
    """1.5 kg, w = 0.12 m, CG 0.18 m up: m g w/2 = 0.883 N m, window atan(1/3) = 18.4 deg."""
    s = pendulum.Support.of(vehicle)
    assert s.limit == pytest.approx(1.5 * 9.80665 * 0.06)
    assert s.window == pytest.approx(math.atan(0.06 / 0.18))
    assert pendulum.support_limit(vehicle) == s.limit
    assert pendulum.support_window(vehicle) == s.window
    # linear inside the limit: 1 mrad below upright, still -> k_s * 1e-3 pushing up
    assert s.torque(UP - 1e-3, 0.0, True) == pytest.approx(vehicle.contact.support_stiffness
                                                           * 1e-3)
    assert s.torque(UP, -0.01, True) == pytest.approx(vehicle.contact.support_damping * 0.01)
    # clipped beyond it, and nothing when not engaged
    assert s.torque(UP - 0.2, 0.0, True) == pytest.approx(s.limit)
    assert s.torque(UP + 0.2, 0.0, True) == pytest.approx(-s.limit)
    assert pendulum.support_torque(vehicle, UP - 0.2, 0.0, False) == 0.0
    # the plant's own CG height moves the window
    assert pendulum.Support.of(vehicle, cg_height=0.06).window == pytest.approx(math.pi / 4)


@settings(max_examples=200, deadline=None)
@given(d=st.floats(-1.5, 1.5), rate=st.floats(-20, 20))
def test_support_is_bounded_and_restoring(vehicle: Vehicle, d: float, rate: float) -> None:
    s = pendulum.Support.of(vehicle)
    m = s.torque(UP + d, rate, True)
    assert abs(m) <= s.limit + 1e-12
    if rate == 0.0 and abs(d) > 1e-9:
        assert m * d < 0  # pushes back toward upright
    assert s.torque(UP + d, rate, False) == 0.0


def test_engagement_rule(vehicle: Vehicle) -> None:
    s = pendulum.Support.of(vehicle)
    w, e = s.window, s.engage
    # engaged: holds inside the window, lets go past it on either side
    assert s.engaged_after(True, UP, UP - 0.9 * w)
    assert not s.engaged_after(True, UP - 0.9 * w, UP - 1.1 * w)
    assert not s.engaged_after(True, UP, UP + 1.1 * w)
    # free: takes hold only near upright or when theta crosses it
    assert not s.engaged_after(False, UP - 0.5 * w, UP - 0.4 * w)
    assert s.engaged_after(False, UP - 2 * e, UP - 0.5 * e)
    assert s.engaged_after(False, UP - 0.1, UP + 0.1)
    assert s.engaged_after(False, UP + 0.1, UP - 0.1)


def _lever(v: Vehicle) -> float:
    """Plant lever of rotors 1 and 4 about the rim contact when upright: R_w + y_1."""
    return v.geometry.wheel_radius + float(mixer.rotor_positions(v)[0][1])


@pytest.mark.parametrize(("fraction", "holds"), [(0.9, True), (1.1, False)])
def test_plant_support_limit(vehicle: Vehicle, fraction: float, holds: bool) -> None:
    """Upright, a reversed-thrust tipping moment just under m g w/2 is carried; just over, the
    vehicle leaves the footprint and lies down on its face."""
    p = Plant(vehicle)
    p.place_upright()
    f = fraction * pendulum.support_limit(vehicle) / _lever(vehicle) / 2
    p.set_rotor_speeds(rotor.speed_for_thrust(vehicle.rotor, [-f, 0.0, 0.0, -f]).omega)
    p.step(1.5)
    if holds:
        assert p.mode is Mode.UPRIGHT and not p.events
        assert abs(p.theta() - UP) < 0.01
    else:
        kinds = [e.kind for e in p.events]
        assert kinds[0] is EventKind.TIP_OVER and "face" in p.events[0].detail
        assert kinds[-1] is EventKind.TOUCH_DOWN and p.mode is Mode.FLAT
        # falling from the window edge unbraked it lands hard, and the event says how hard
        assert p.events[-1].rate == p.touchdown_rate
        assert p.touchdown_rate is not None and p.touchdown_rate > 2.0


# -- closed loop: the transition controller on the full plant --------------------------------
@dataclass
class Loop:
    phase: str = ""
    reason: str = ""
    t: float = 0.0
    theta: list[float] = field(default_factory=list)
    events: list[EventKind] = field(default_factory=list)
    touchdown_rate: float | None = None
    max_error: float = 0.0


def close_loop(cfg: Config, target: str, upright: bool, seconds: float = 8.0,
               seed: int = 3) -> Loop:
    """200 Hz transition control on the plant (1 kHz), attitude sampled at 100 Hz with noise
    (as the flight controller's stream), rotor speeds through Eq. 1's inverse."""
    v = cfg.vehicle
    plant = Plant(v, rate=1000.0)
    if upright:
        plant.place_upright()
    ctl = TransitionController(cfg.controllers.transition, v)
    rng = np.random.default_rng(seed)
    out = Loop()
    meas = (plant.theta(), plant.theta_rate())
    ctl.start(target, meas[0], meas[1], 0.0)  # type: ignore[arg-type]
    for i in range(round(seconds / 0.005)):
        t = i * 0.005
        if i % 2 == 0:
            meas = (plant.theta() + rng.normal(0, 0.002), plant.theta_rate() + rng.normal(0, 0.005))
        cmd, stt = ctl.compute(meas, target, t)  # type: ignore[arg-type]
        plant.set_rotor_commands(rotor.speed_for_thrust(v.rotor, cmd.thrusts).omega)
        plant.run_steps(5)
        out.theta.append(plant.theta())
        if plant.mode is not Mode.FLAT and cmd.phase == "running":
            out.max_error = max(out.max_error, abs(plant.theta() - cmd.theta_ref))
        out.phase, out.reason, out.t = cmd.phase, stt.reason, t
        if cmd.phase in ("done", "aborted", "failed"):
            break
    out.events = [e.kind for e in plant.events]
    rates = [e.rate for e in plant.events if e.kind is EventKind.TOUCH_DOWN and e.rate is not None]
    out.touchdown_rate = max(rates) if rates else None
    return out


def test_full_plant_lies_down_from_the_gimbals(sim_config: Config) -> None:
    """Issue 8 (experiment 3): lying down completes, the pivot neither lifts nor slides, and
    it touches down under touchdown_rate_max."""
    tc = sim_config.controllers.transition
    run = close_loop(sim_config, "flat", upright=True)
    assert run.phase == "done", run.reason
    assert EventKind.SLIDE not in run.events and EventKind.LIFT_OFF not in run.events
    assert run.events[0] is EventKind.TIP_OVER and run.events[-1] is EventKind.TOUCH_DOWN
    assert run.touchdown_rate is not None and 0.0 < run.touchdown_rate <= tc.touchdown_rate_max
    assert run.max_error < tc.abort_error / 2


def test_full_plant_stands_up_onto_the_gimbals(sim_config: Config) -> None:
    """Issue 8 (experiment 2): standing up completes with overshoot <= 3 deg, no lift-off or
    slide, and ends held by the gimbals."""
    run = close_loop(sim_config, "upright", upright=False)
    assert run.phase == "done", run.reason
    assert not run.events
    assert math.degrees(max(run.theta) - UP) <= 3.0
    assert abs(run.theta[-1] - UP) < sim_config.controllers.transition.done_angle
