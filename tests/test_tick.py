"""``Tick.step`` on its own: a hand-made snapshot in, the actuation, replies and events out.

No plant and no drivers: each test builds the snapshots a vehicle would report (lying flat or
standing upright, links up, battery full) and steps the tick at chosen times, so every figure
is what the tick itself decided."""

from __future__ import annotations

import math
from typing import Any

import pytest

from rqd.config import Config, bundled_config_dir, load_config, parse_config
from rqd.core.machine import FlightAction, LandedState, RollReference
from rqd.core.modes import Mode, Substate
from rqd.core.requests import ErrorCode, parse_request
from rqd.pipeline.derived import estimate
from rqd.pipeline.ports import (
    AttitudeSample,
    BatterySample,
    LinkHealth,
    PoseSample,
    Snapshot,
    WheelSample,
)
from rqd.pipeline.tick import Energy, Tick, TickResult

UP = math.pi / 2
FLAT_Q = (1.0, 0.0, 0.0, 0.0)
UPRIGHT_Q = (math.cos(UP / 2), math.sin(UP / 2), 0.0, 0.0)  # body y up: theta = pi/2
OK = LinkHealth("ok", 0.01)


def fc_pose_config() -> Config:
    """The simulation's config with the flight controller's pose (no mocap to feed)."""
    raw = load_config(bundled_config_dir() / "sim.toml").model_dump(mode="json")
    raw["estimator"]["pose_source"] = "fc"
    return parse_config(raw)


CFG = fc_pose_config()


def snap(t: float, *, armed: bool = False, upright: bool = False, **kw: Any) -> Snapshot:
    """What the drivers would report at ``t`` [s]: every value measured at ``t``."""
    base: dict[str, Any] = dict(
        fc=OK, servo=OK, rotors=OK, armed=armed, fc_mode="GUIDED", landed="on_ground",
        pose=PoseSample(t, (0.0, 0.0, 0.18 if upright else 0.0), (0.0, 0.0, 0.0)),
        attitude=AttitudeSample(t, UPRIGHT_Q if upright else FLAT_Q, (0.0, 0.0, 0.0)),
        wheel=WheelSample(t, 0.0, 0.0), battery=BatterySample(t, 16.0, 2.0, 100.0, 0.9))
    base.update(kw)
    return Snapshot(t, **base)


def run(tick: Tick, t0: float, t1: float, dt: float = 0.02, **kw: Any) -> TickResult:
    """Step ``tick`` from ``t0`` to ``t1`` [s] with the same snapshot; the last result."""
    res = None
    for k in range(round((t1 - t0) / dt) + 1):
        t = round(t0 + k * dt, 9)
        res = tick.step(t, snap(t, **kw))
    assert res is not None
    return res


def test_an_arm_request_is_answered_when_the_fc_confirms() -> None:
    tick = Tick(CFG)
    run(tick, 0.0, 0.2)
    env = tick.envelope(parse_request("arm"))
    res = tick.step(0.22, snap(0.22), [env])
    assert env.id not in tick.replies(res)  # it waits for the flight controller
    assert res.actuation.flight_actions == (FlightAction("arm"),)
    assert res.output.mode is Mode.DISARMED
    res = tick.step(0.24, snap(0.24, armed=True))
    reply = tick.replies(res)[env.id]
    assert reply.ok and reply.data == {"mode": "landed", "substate": ""}
    assert res.output.mode is Mode.LANDED
    (ev,) = [e for e in res.output.events if e.kind == "mode"]
    assert ev.data == {"mode": "landed", "substate": "", "previous": "disarmed",
                       "trigger": "fc_armed"}
    # lying flat and armed: the wheel holds, the rotors get zero thrust, nothing for the FC
    assert res.actuation.wheel == "hold"
    assert res.actuation.rotors == (0.0, 0.0, 0.0, 0.0)
    assert res.actuation.flight_actions == ()


def test_a_refused_request_is_answered_at_once_and_changes_nothing() -> None:
    tick = Tick(CFG)
    before = run(tick, 0.0, 0.1)
    env = tick.envelope(parse_request("takeoff"))
    res = tick.step(0.12, snap(0.12), [env])
    reply = tick.replies(res)[env.id]
    assert not reply.ok and reply.error is not None
    assert reply.error.code == ErrorCode.REFUSED
    assert reply.error.message == "cannot take off while disarmed: arm first"
    (ev,) = res.output.events
    assert (ev.kind, ev.level, ev.data) == ("refused", "warning",
                                           {"verb": "takeoff", "request_id": env.id})
    assert res.actuation == before.actuation
    assert tick.state.mode is Mode.DISARMED


def test_each_request_gets_the_reply_with_its_own_id() -> None:
    tick = Tick(CFG)
    run(tick, 0.0, 0.1)
    envs = [tick.envelope(parse_request(v)) for v in ("status", "land", "status")]
    assert len({e.id for e in envs}) == 3
    res = tick.step(0.12, snap(0.12), envs)
    replies = tick.replies(res)
    assert set(replies) == {e.id for e in envs}
    assert replies[envs[0].id].ok and replies[envs[0].id].data["mode"] == "disarmed"
    assert not replies[envs[1].id].ok
    assert replies[envs[1].id].error.message == "cannot land while disarmed: not flying"


def test_without_a_pose_there_is_no_estimate_and_arming_is_refused() -> None:
    tick = Tick(CFG)
    run(tick, 0.0, 0.1, pose=None)
    env = tick.envelope(parse_request("arm"))
    res = tick.step(0.12, snap(0.12, pose=None), [env])
    assert res.estimate is None
    reply = tick.replies(res)[env.id]
    assert not reply.ok and reply.error is not None
    assert "not lying flat (theta unknown" in reply.error.message
    assert res.actuation.flight_actions == ()


def test_rolling_drives_the_wheel_and_turns_with_the_rotors() -> None:
    tick = Tick(CFG)
    res = run(tick, 0.0, 0.2, armed=True, upright=True)
    assert (res.output.mode, res.output.substate) == (Mode.ROLLING, Substate.HOLDING)
    assert res.actuation.wheel == "hold" and res.actuation.rotors == (0.0, 0.0, 0.0, 0.0)
    assert tick.period() == pytest.approx(1.0 / CFG.loop.rolling_rate)
    env = tick.envelope(parse_request("roll", {"path": {
        "kind": "line", "from": [0, 0], "to": [1, 0], "speed": 0.2}}))
    res = tick.step(0.22, snap(0.22, armed=True, upright=True), [env])
    assert tick.replies(res)[env.id].data == {"mode": "rolling", "substate": "tracking"}
    res = tick.step(0.24, snap(0.24, armed=True, upright=True))
    act = res.actuation
    assert act.wheel == "torque" and act.wheel_torque > 0  # at rest, pushed forward
    assert act.rotors is not None and len(act.rotors) == 4
    assert all(math.isfinite(f) for f in act.rotors)
    assert res.dispatch.reference["kind"] == "path"
    assert res.dispatch.controller["mpc"]["ok"]
    (ref,) = [c for c in res.output.commands if isinstance(c, RollReference)]
    assert ref.path.kind == "line" and ref.started_at == 0.22


def test_the_period_follows_the_mode() -> None:
    tick = Tick(CFG)
    assert tick.period() == pytest.approx(1.0 / max(CFG.loop.flight_rate, 20.0))
    run(tick, 0.0, 0.1, armed=True)
    env = tick.envelope(parse_request("transition", {"to": "rolling"}))
    res = tick.step(0.12, snap(0.12, armed=True), [env])
    assert tick.replies(res)[env.id].ok
    assert tick.state.mode is Mode.TRANSITIONING
    assert tick.period() == pytest.approx(1.0 / CFG.loop.transition_rate)
    # a transition drives rotors 1 and 4 and holds the wheel
    res = tick.step(0.125, snap(0.125, armed=True))
    assert res.actuation.wheel == "hold" and res.actuation.rotors is not None
    assert res.dispatch.reference["kind"] == "transition"


def test_inputs_carry_the_snapshot_to_the_core() -> None:
    tick = Tick(CFG)
    s = snap(1.0, armed=True, landed="in_air", fc_mode="LAND",
             wheel=WheelSample(1.0, 2.0, 0.1, faults=("over_temperature",)),
             battery=BatterySample(0.9, 15.2, remaining=math.nan))
    inp = tick.inputs(s, estimate(s, CFG.vehicle.geometry.wheel_radius), ())
    assert inp.landed is LandedState.IN_AIR and inp.armed and inp.fc_mode == "LAND"
    assert inp.battery is not None and inp.battery.remaining is None  # NaN: unknown
    assert (inp.battery.t, inp.battery.voltage) == (0.9, 15.2)
    assert inp.servo_faults == ("over_temperature",)
    assert inp.wheel is not None and inp.wheel.omega == 2.0
    assert inp.tilt is not None and inp.tilt.theta == pytest.approx(0.0)
    assert inp.pose is not None and (inp.pose.t, inp.pose.x, inp.pose.z) == (1.0, 0.0, 0.0)
    assert tick.inputs(snap(1.0, landed="bogus"), None, ()).landed is LandedState.UNKNOWN
    assert tick.inputs(snap(1.0), None, ()).pose is None  # no estimate, no core pose


def test_same_snapshots_same_decisions() -> None:
    a, b = Tick(CFG), Tick(CFG)
    for tick in (a, b):
        run(tick, 0.0, 0.2, armed=True, upright=True)
    ra = a.step(0.22, snap(0.22, armed=True, upright=True), [a.envelope(parse_request(
        "roll", {"path": {"kind": "circle", "radius": 0.25, "clockwise": False, "speed": 0.15}}))])
    rb = b.step(0.22, snap(0.22, armed=True, upright=True), [b.envelope(parse_request(
        "roll", {"path": {"kind": "circle", "radius": 0.25, "clockwise": False, "speed": 0.15}}))])
    assert ra.output == rb.output and a.state == b.state
    # all but the solvers' wall-clock solve times
    assert (ra.actuation, ra.dispatch.reference) == (rb.actuation, rb.dispatch.reference)
    assert (ra.dispatch.transition, ra.dispatch.roll) == (rb.dispatch.transition,
                                                          rb.dispatch.roll)


def test_energy_counts_power_and_travel_but_not_a_pose_jump() -> None:
    e = Energy()
    s0 = snap(0.0)
    est0 = estimate(s0, 0.18)
    e.update(0.0, s0, est0)
    assert (e.joules, e.metres, e.watts) == (0.0, 0.0, 32.0)  # 16 V x 2 A
    s1 = snap(0.5, pose=PoseSample(0.5, (0.3, 0.4, 0.0), (0.0, 0.0, 0.0)))
    e.update(0.5, s1, estimate(s1, 0.18))
    assert e.joules == pytest.approx(16.0) and e.metres == pytest.approx(0.5)
    s2 = snap(1.0, pose=PoseSample(1.0, (5.0, 0.4, 0.0), (0.0, 0.0, 0.0)))
    e.update(1.0, s2, estimate(s2, 0.18))
    assert e.metres == pytest.approx(0.5)  # a 4.7 m jump is a pose reset, not travel
    assert e.as_json() == {"joules": pytest.approx(32.0), "metres": pytest.approx(0.5),
                           "watts": 32.0, "j_per_m": pytest.approx(64.0)}
    e.update(1.5, snap(1.5, battery=BatterySample(1.5, 16.0)), None)  # current unknown
    assert e.joules == pytest.approx(32.0)
