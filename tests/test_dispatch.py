"""The dispatcher on its own: the core's commands in, controller outputs and an actuation out,
and the statuses it feeds back to the core (``TransitionStatus``, ``RollStatus``)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from rqd.config import bundled_config_dir, load_config
from rqd.controllers.paths import parse_path
from rqd.core.machine import (
    Disarm,
    FlightAction,
    FlightSetpoint,
    RollReference,
    RollStatus,
    RotorsStop,
    TransitionGoal,
    TransitionStatus,
    WheelStop,
)
from rqd.pipeline.derived import Estimate
from rqd.pipeline.dispatch import ZERO4, Dispatcher
from rqd.pipeline.ports import Actuation

CFG = load_config(bundled_config_dir() / "sim.toml")
UP = math.pi / 2
LINE = parse_path({"kind": "line", "from": [0, 0], "to": [2, 0], "speed": 0.2})


def est(t: float, x: float = 0.0, theta: float = UP, speed: float = 0.0) -> Estimate:
    """Upright (or at ``theta`` [rad]) at (x, 0), heading east, at ``t`` [s]."""
    return Estimate(t=t, x=x, y=0.0, z=0.18, heading=0.0, yaw_rate=0.0, theta=theta,
                    theta_rate=0.0, speed=speed, roll=theta, pitch=0.0, yaw=0.0)


def test_flight_commands_pass_through_to_the_flight_controller() -> None:
    d = Dispatcher(CFG)
    sp = FlightSetpoint("position", 1.0, 2.0, 1.5)
    res = d.step(0.0, est(0.0, theta=0.0), (FlightAction("takeoff", 1.5), sp))
    assert res.actuation == Actuation(wheel="off", rotors=None,
                                      flight_actions=(FlightAction("takeoff", 1.5),),
                                      setpoint=sp)
    assert res.reference == {"kind": "position", "target": [1.0, 2.0, 1.5]}
    assert (res.transition, res.roll) == (TransitionStatus(), RollStatus())
    assert res.controller == {}


def test_no_commands_nothing_driven() -> None:
    res = Dispatcher(CFG).step(0.0, None, ())
    assert res.actuation == Actuation()


def test_stops_and_disarm() -> None:
    res = Dispatcher(CFG).step(0.0, None, (WheelStop(), RotorsStop(), Disarm("tip_over")))
    act = res.actuation
    assert (act.wheel, act.wheel_torque, act.rotors, act.disarm) == ("hold", 0.0, ZERO4,
                                                                     "tip_over")


def test_rolling_pushes_the_wheel_and_feeds_back_its_status() -> None:
    d = Dispatcher(CFG)
    ref = RollReference(LINE, started_at=1.0)
    res = d.step(1.0, est(1.0), (ref,))
    act = res.actuation
    assert act.wheel == "torque" and act.wheel_torque > 0  # at rest on a line ahead: go
    assert act.rotors is not None and all(math.isfinite(f) for f in act.rotors)
    assert res.roll.started_at == 1.0 and res.roll.mpc_failures == 0
    assert not res.roll.path_done
    assert 0.0 < res.roll.wheel_demand <= 1.0 + 1e-9
    assert res.reference["kind"] == "path"
    assert res.reference["position"] == pytest.approx([0.0, 0.0], abs=0.05)
    assert set(res.controller) == {"mpc", "yaw"} and res.controller["mpc"]["ok"]
    assert res.transition == TransitionStatus()  # no transition under way


def test_rolling_without_a_pose_holds_and_counts_failures() -> None:
    d = Dispatcher(CFG)
    ref = RollReference(LINE, started_at=1.0)
    for k in (1, 2, 3):
        res = d.step(1.0 + 0.02 * k, None, (ref,))
        assert res.roll == RollStatus(started_at=1.0, mpc_failures=k)
        assert (res.actuation.wheel, res.actuation.rotors) == ("hold", ZERO4)
        assert res.controller == {"mpc": {"ok": False, "reason": "no pose"}}
    # a step without a roll reference ends the leg: the count starts again
    d.step(1.1, None, (WheelStop(),))
    assert d.step(1.12, None, (ref,)).roll.mpc_failures == 1


def test_a_corridor_too_narrow_fails_the_path_every_tick() -> None:
    narrow = parse_path({"kind": "line", "from": [0, 0], "to": [2, 0], "speed": 0.2,
                         "corridor": {"start": [0.7, 0], "end": [1.2, 0], "width": 0.1}})
    d = Dispatcher(CFG)
    ref = RollReference(narrow, started_at=2.0)
    for k in (1, 2):
        res = d.step(2.0 + 0.02 * k, est(2.0 + 0.02 * k), (ref,))
        assert res.roll.mpc_failures == k
        assert res.actuation.wheel == "hold"
        assert res.controller["mpc"]["reason"].startswith("path: corridor 0.1 m wide is too "
                                                          "narrow")
    # a new reference (a new started_at) builds its path afresh
    ok = d.step(2.1, est(2.1), (RollReference(LINE, started_at=2.1),))
    assert ok.roll.mpc_failures == 0 and ok.actuation.wheel == "torque"


def test_a_transition_drives_the_rotors_and_holds_the_wheel() -> None:
    d = Dispatcher(CFG)
    goal = TransitionGoal("rolling", started_at=3.0)
    res = d.step(3.0, est(3.0, theta=0.0), (goal,))
    act = res.actuation
    assert act.wheel == "hold"  # the pivot: the wheel must not roll away
    assert act.rotors is not None and all(math.isfinite(f) for f in act.rotors)
    assert max(abs(f) for f in act.rotors) > 0
    assert res.transition.started_at == 3.0
    assert not res.transition.done and not res.transition.aborted
    assert res.reference["kind"] == "transition" and res.reference["theta"] == pytest.approx(
        0.0, abs=0.05)
    assert set(res.controller) == {"transition"}
    assert res.roll == RollStatus()


def test_a_transition_without_attitude_commands_no_thrust() -> None:
    res = Dispatcher(CFG).step(3.0, None, (TransitionGoal("flying", 3.0), WheelStop()))
    assert res.actuation.rotors == ZERO4 and res.actuation.wheel == "hold"
    assert res.transition == TransitionStatus(started_at=3.0)
    assert res.controller == {"transition": {"ok": False, "reason": "no attitude"}}


def test_a_transition_followed_perfectly_is_done_at_its_target() -> None:
    d = Dispatcher(CFG)
    goal = TransitionGoal("rolling", started_at=0.0)
    dt = 1.0 / CFG.loop.transition_rate
    tc = CFG.controllers.transition
    res = d.step(0.0, est(0.0, theta=0.0), (goal,))
    # a vehicle that follows the reference exactly: the reference gets upright over the
    # leg's duration, and the completion predicate holds once theta has been within
    # done_angle of upright for done_time
    for k in range(1, math.ceil((tc.duration + tc.done_time + 1.0) / dt)):
        t = k * dt
        e = replace(est(t, theta=res.reference["theta"]), theta_rate=res.reference["theta_rate"])
        res = d.step(t, e, (goal,))
        assert not res.transition.aborted, res.transition
        if res.transition.done:
            break
    assert res.transition.done and res.transition.started_at == 0.0
    assert tc.duration / 2 + tc.done_time < t <= tc.duration + tc.done_time + dt
    assert res.reference["theta"] == pytest.approx(UP, abs=tc.done_angle)


def test_a_transition_far_off_its_reference_aborts_and_says_why() -> None:
    d = Dispatcher(CFG)
    goal = TransitionGoal("rolling", started_at=0.0)
    d.step(0.0, est(0.0, theta=0.0), (goal,))
    res = d.step(0.005, est(0.005, theta=UP), (goal,))  # thrown upright at once
    for k in range(2, 40):
        if res.transition.aborted:
            break
        res = d.step(0.005 * k, est(0.005 * k, theta=UP), (goal,))
    assert res.transition.aborted and not res.transition.done
    assert res.transition.reason.startswith("aborted: tracking error 1.57 rad")
    assert res.reference["phase"] in ("aborting", "aborted", "failed")
