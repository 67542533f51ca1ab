"""The pure core: a whole mission stepped through time, refusals, idempotence, transitions,
arm/disarm replies, determinism, and random request/input sequences (hypothesis).

``Drive`` (also used by test_modes.py and test_failsafe.py) steps the core with a crude vehicle
that obeys its commands."""

from __future__ import annotations

import math
from dataclasses import replace
from itertools import count
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rqd.config import bundled_config_dir, load_config
from rqd.controllers.paths import CirclePath
from rqd.core import failsafe as fs
from rqd.core.machine import (
    Attitude,
    Battery,
    Core,
    Disarm,
    Envelope,
    Flags,
    FlightAction,
    FlightSetpoint,
    Inputs,
    LandedState,
    Link,
    Output,
    Pose,
    ReplyTo,
    RollReference,
    RollStatus,
    RotorsStop,
    State,
    Tilt,
    TransitionGoal,
    TransitionStatus,
    WheelSpeed,
    WheelStop,
    _Step,
)
from rqd.core.modes import SUBSTATES, Mode, Substate
from rqd.core.requests import parse_request

CFG = load_config(bundled_config_dir() / "sim.toml")
UP = math.pi / 2


class Drive:
    """Holds the inputs a test sets, stamps measurements with the step time, and (with
    ``auto``) plays a crude vehicle: the flight controller arms, takes off and lands as told,
    the transition controller moves theta to its goal, the wheel follows the references."""

    def __init__(self, core: Core | None = None, auto: bool = True) -> None:
        self.core = core or Core(CFG)
        self.s: State = self.core.initial_state()
        self.t = 0.0
        self.auto = auto
        self.v: dict[str, Any] = dict(
            fc_ok=True, fc_age=0.01, servo_ok=True, servo_age=0.01, armed=False,
            landed=LandedState.ON_GROUND, x=0.0, y=0.0, z=0.0, yaw=0.0, theta=0.0,
            theta_rate=0.0, omega=0.0, voltage=16.0, remaining=0.9, yaw_rate=0.0,
            collision=False, transition=TransitionStatus(), roll=RollStatus(), pose=True,
            tilt=True, battery=True)
        self.pose_t: float | None = None
        """Freeze the pose stamp here (a stale pose)."""
        self.ids = count(1)
        self.outs: list[Output] = []
        self._at_target_since: float | None = None

    def set(self, **kw: Any) -> Drive:
        self.v.update(kw)
        return self

    def inputs(self, envs: tuple[Envelope, ...] = ()) -> Inputs:
        v, t = self.v, self.t
        pt = t if self.pose_t is None else self.pose_t
        return Inputs(
            fc=Link(v["fc_ok"], v["fc_age"]), servo=Link(v["servo_ok"], v["servo_age"]),
            armed=v["armed"], landed=v["landed"],
            pose=Pose(pt, v["x"], v["y"], v["z"], v["yaw"]) if v["pose"] else None,
            attitude=Attitude(t, 0.0, 0.0, v["yaw"], v["yaw_rate"]),
            tilt=Tilt(t, v["theta"], v["theta_rate"]) if v["tilt"] else None,
            wheel=WheelSpeed(t, v["omega"]),
            battery=Battery(t, v["voltage"], v["remaining"]) if v["battery"] else None,
            collision=v["collision"], servo_faults=v.get("servo_faults", ()),
            fc_mode=v.get("fc_mode", ""), requests=envs, operator=v.get("operator"),
            fc_refusal=v.get("fc_refusal", ""), fc_refused_at=v.get("fc_refused_at", -math.inf),
            transition=v["transition"], roll=v["roll"])

    def envelope(self, verb: str, payload: Any = None) -> Envelope:
        return Envelope(next(self.ids), parse_request(verb, payload))

    def step(self, *envs: Envelope, dt: float = 0.02) -> Output:
        self.t = round(self.t + dt, 9)
        self.s, out = self.core.step(self.t, self.inputs(tuple(envs)), self.s)
        self.outs.append(out)
        if self.auto:
            self._obey(out)
        return out

    def req(self, verb: str, payload: Any = None, dt: float = 0.02) -> tuple[ReplyTo, Output]:
        env = self.envelope(verb, payload)
        out = self.step(env, dt=dt)
        mine = [r for r in out.replies if r.request_id == env.id]
        assert mine, f"no immediate reply to {verb}"
        return mine[0], out

    def ask(self, verb: str, payload: Any = None, limit: float = 5.0) -> ReplyTo:
        """Send and step until the reply comes (arm, disarm reply later)."""
        env = self.envelope(verb, payload)
        out = self.step(env)
        end = self.t + limit
        while True:
            mine = [r for r in out.replies if r.request_id == env.id]
            if mine:
                return mine[0]
            assert self.t < end, f"no reply to {verb} within {limit} s"
            out = self.step()

    def run(self, seconds: float, dt: float = 0.02) -> Output:
        end = self.t + seconds
        out = self.step(dt=dt)
        while self.t < end - 1e-9:
            out = self.step(dt=dt)
        return out

    def until(self, pred: Any, limit: float = 20.0, dt: float = 0.02) -> Output:
        end = self.t + limit
        out = self.step(dt=dt)
        while not pred(out):
            assert self.t < end, f"condition not met within {limit} s: {out.mode} {out.substate}"
            out = self.step(dt=dt)
        return out

    def events(self, kind: str | None = None) -> list[Any]:
        return [e for o in self.outs for e in o.events if kind is None or e.kind == kind]

    # -- the crude vehicle --------------------------------------------------------------------
    def _obey(self, out: Output) -> None:
        v, cfg = self.v, self.core.cfg
        for c in out.commands:
            match c:
                case FlightAction(kind="arm") if v["fc_ok"]:
                    v["armed"] = True
                case FlightAction(kind="disarm") | Disarm() if v["fc_ok"]:
                    v["armed"] = False
                case FlightAction(kind="takeoff", altitude=alt) if v["fc_ok"]:
                    v["landed"], v["z"] = LandedState.IN_AIR, float(alt or 1.0)
                case FlightAction(kind="land") if v["fc_ok"]:
                    v["landed"], v["z"] = LandedState.ON_GROUND, 0.0
                case TransitionGoal(to=to, started_at=t0):
                    target = UP if to == "rolling" else 0.0
                    rate = UP / cfg.controllers.transition.duration
                    step = rate * 0.02
                    th = v["theta"]
                    v["theta"] = th + max(-step, min(step, target - th))
                    if abs(v["theta"] - target) < 1e-9:
                        if self._at_target_since is None:
                            self._at_target_since = self.t
                        done = self.t - self._at_target_since >= \
                            cfg.controllers.transition.done_time
                        if not v["transition"].aborted:
                            v["transition"] = TransitionStatus(started_at=t0, done=done)
                    else:
                        self._at_target_since = None
                        if not v["transition"].aborted:
                            v["transition"] = TransitionStatus(started_at=t0, done=False)
                case RollReference(path=p, started_at=t0):
                    v["omega"] = p.speed / cfg.vehicle.geometry.wheel_radius
                    if v["roll"].started_at != t0:
                        v["roll"] = replace(v["roll"], started_at=t0, path_done=False)
                case WheelStop():
                    v["omega"] = 0.0
                case _:
                    pass


def as_is(d: Drive) -> Drive:
    return d


def to_landed(d: Drive) -> Drive:
    r = d.ask("arm")
    assert r.reply.ok, r.reply
    assert d.s.mode == "landed"
    return d


def to_flying(d: Drive) -> Drive:
    to_landed(d)
    r, _ = d.req("takeoff", {"altitude": 1.0})
    assert r.reply.ok, r.reply
    d.until(lambda o: o.mode == "flying")
    return d


def to_rolling(d: Drive) -> Drive:
    to_landed(d)
    r, _ = d.req("transition", {"to": "rolling"})
    assert r.reply.ok, r.reply
    d.until(lambda o: o.mode == "rolling")
    return d


SETUPS = {"landed": to_landed, "rolling": to_rolling, "flying": to_flying, "disarmed": as_is}


# === tests ======================================================================================



def test_hybrid_mission_end_to_end() -> None:
    """Roll a circle, lie down, take off, fly, land, stand up, roll: every step accepted."""
    d = to_rolling(Drive())
    r, out = d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "clockwise": True,
                                     "speed": 0.18}})
    assert r.reply.ok and out.substate == "tracking"
    ref = [c for c in out.commands if isinstance(c, RollReference)]
    path = ref[0].path
    assert isinstance(path, CirclePath)
    assert path.center == pytest.approx((0.0, -0.25))  # clockwise: centre to the right
    d.run(2.0)
    assert d.s.mode == "rolling" and d.s.substate == "tracking"
    assert d.req("stop")[0].reply.ok
    d.until(lambda o: o.substate == "holding")
    assert d.req("transition", {"to": "flying"})[0].reply.ok
    d.until(lambda o: o.mode == "landed")
    assert d.req("takeoff", {"altitude": 1.2})[0].reply.ok
    assert FlightAction("takeoff", 1.2) in d.outs[-1].commands
    d.until(lambda o: o.mode == "flying")
    r, out = d.req("goto", {"x": 1.0, "y": 0.5})
    assert FlightSetpoint("position", 1.0, 0.5, 1.2) in out.commands  # z kept
    assert d.req("land")[0].reply.ok
    d.until(lambda o: o.mode == "landed")
    assert d.req("transition", {"to": "rolling"})[0].reply.ok
    d.until(lambda o: o.mode == "rolling")
    r, out = d.req("goto", {"x": 1.0, "y": 0.0, "speed": 0.2})
    assert r.reply.ok and out.substate == "tracking"
    path = next(c for c in out.commands if isinstance(c, RollReference)).path
    assert path.kind == "line" and path.to == (1.0, 0.0)
    assert not [e for e in d.events() if e.kind in ("failsafe", "refused")]


def test_status_reports_mode_and_failsafes() -> None:
    d = to_rolling(Drive())
    d.set(servo_ok=False, servo_age=1.2)
    d.step()
    r, _ = d.req("status")
    body = r.reply.to_json()
    assert body["ok"] and body["mode"] == "failsafe"
    assert [f["kind"] for f in body["failsafes"]] == ["servo_link_lost"]
    assert "stop or roll" in body["failsafes"][0]["way_out"]
    assert body["health"]["servo"] == {"ok": False, "age_s": 1.2}


@pytest.mark.parametrize(("setup", "verb", "payload", "needle"), [
    ("landed", "roll", {"path": {"kind": "circle", "radius": 0.3, "speed": 0.1}},
     "cannot roll while landed: stand up first"),
    ("rolling", "takeoff", {}, "cannot take off while rolling"),
    ("flying", "transition", {"to": "rolling"}, "land first"),
    ("flying", "disarm", {}, "force=true"),
    ("disarmed", "takeoff", {}, "arm first"),
    ("rolling", "goto", {"x": 1.0, "y": 1.0, "z": 1.0}, "z applies to flying only"),
    ("rolling", "roll", {"path": {"kind": "circle", "radius": 0.3, "speed": 5.0}},
     "above the rolling limit"),
])
def test_refusal_says_why_and_changes_nothing(setup: str, verb: str, payload: Any,
                                              needle: str) -> None:
    d = Drive()
    SETUPS[setup](d)
    d.step()
    before = d.s
    r, out = d.req(verb, payload)
    assert not r.reply.ok
    assert r.reply.error is not None and needle in r.reply.error.message
    assert d.s == before  # time passed, the state did not change
    assert [e for e in out.events if e.kind == "refused" and needle in e.message]


def test_refusal_names_the_missing_requirement_with_figures() -> None:
    d = to_rolling(Drive())
    d.set(servo_ok=False, servo_age=1.2)
    d.step()
    assert d.s.mode == "failsafe"
    r, _ = d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.1}})
    assert r.reply.error is not None
    assert r.reply.error.message == "cannot roll: servo link lost (age 1.2 s > 0.25 s)"


def test_arm_refused_when_neither_flat_nor_upright() -> None:
    d = Drive().set(theta=0.8)
    r, _ = d.req("arm")
    assert r.reply.error is not None
    msg = r.reply.error.message
    assert "not lying flat (theta 0.80 rad" in msg and "or not upright" in msg
    assert d.s.mode == "disarmed"


@pytest.mark.parametrize(("setup", "verb", "payload"), [
    ("landed", "arm", None), ("landed", "land", None), ("landed", "stop", None),
    ("landed", "transition", {"to": "flying"}), ("disarmed", "disarm", None),
    ("rolling", "transition", {"to": "rolling"}), ("rolling", "stop", None),
    ("rolling", "arm", None), ("flying", "takeoff", None), ("flying", "arm", None),
    ("flying", "transition", {"to": "flying"}),
])
def test_request_for_the_current_mode_succeeds(setup: str, verb: str, payload: Any) -> None:
    d = Drive()
    SETUPS[setup](d)
    d.step()
    before = d.s
    r, out = d.req(verb, payload)
    assert r.reply.ok and r.reply.data["note"]
    assert d.s == before
    assert not [e for e in out.events if e.kind == "mode"]


def test_arm_reply_waits_for_the_flight_controller_and_times_out() -> None:
    d = Drive(auto=False)
    env = d.envelope("arm")
    out = d.step(env)
    assert FlightAction("arm") in out.commands and not out.replies
    d.run(CFG.links.fc.command_timeout - 0.1)
    assert d.s.mode == "disarmed" and not [r for o in d.outs for r in o.replies]
    out = d.run(0.2)
    replies = [r for o in d.outs for r in o.replies]
    assert len(replies) == 1 and replies[0].reply.error is not None
    assert replies[0].reply.error.code == "timeout"
    assert "did not arm within 2.5 s" in replies[0].reply.error.message


def test_arm_refused_by_the_flight_controller_replies_at_once_with_its_reason() -> None:
    d = Drive(auto=False)
    d.set(fc_refusal="MAV_RESULT_FAILED: Arm: Leaning", fc_refused_at=-5.0)  # an older refusal
    env = d.envelope("arm")
    out = d.step(env)
    assert FlightAction("arm") in out.commands and not out.replies
    d.run(0.1)
    assert not [r for o in d.outs for r in o.replies]  # the old refusal is not this one
    d.set(fc_refusal="MAV_RESULT_FAILED: Arm: Leaning", fc_refused_at=d.t)
    d.step()
    replies = [r for o in d.outs for r in o.replies]
    assert len(replies) == 1 and replies[0].reply.error is not None
    assert replies[0].reply.error.code == "refused"
    assert replies[0].reply.error.message == (
        "the flight controller refused to arm: MAV_RESULT_FAILED: Arm: Leaning")
    assert d.t < CFG.links.fc.command_timeout  # not a timeout


def test_arm_upright_enters_rolling_holding() -> None:
    d = Drive().set(theta=UP)
    r = d.ask("arm")
    assert r.reply.ok and d.s.mode == "rolling" and d.s.substate == "holding"


def test_flight_controller_disarming_by_itself_is_followed() -> None:
    d = to_flying(Drive())
    d.set(armed=False, landed=LandedState.ON_GROUND, z=0.0)
    out = d.step()
    assert out.mode == "disarmed"
    assert "the flight controller reports disarmed" in out.events[0].message


def test_disarm_while_rolling_stops_wheel_and_replies_on_confirmation() -> None:
    d = to_rolling(Drive())
    env = d.envelope("disarm")
    out = d.step(env)
    assert out.mode == "disarmed" and FlightAction("disarm") in out.commands
    assert WheelStop() in out.commands and RotorsStop() in out.commands
    assert not out.replies  # the FC has not confirmed yet
    out = d.step()
    assert out.replies and out.replies[0].reply.ok


def test_forced_disarm_in_the_air() -> None:
    d = to_flying(Drive())
    r = d.ask("disarm", {"force": True})
    assert r.reply.ok and d.s.mode == "disarmed"
    assert any(isinstance(c, Disarm) for o in d.outs[-3:] for c in o.commands)


def test_transition_waits_for_min_time_and_controller_done() -> None:
    d = to_landed(Drive(auto=False).set(armed=True))
    d.req("transition", {"to": "rolling"})
    t0 = d.s.transition.started_at  # type: ignore[union-attr]
    d.set(theta=UP)  # at the target at once: still waits for the profile's duration
    d.run(CFG.controllers.transition.duration - 0.1)
    assert d.s.substate == "to_roll.lift"
    d.run(0.2)
    assert d.s.substate == "to_roll.settle"
    d.run(1.0)
    assert d.s.substate == "to_roll.settle"  # the controller has not said done
    d.set(transition=TransitionStatus(started_at=t0 - 1.0, done=True))  # a stale goal's status
    d.run(0.5)
    assert d.s.substate == "to_roll.settle"
    d.set(transition=TransitionStatus(started_at=t0, done=True))
    d.run(0.5)
    assert d.s.mode == "rolling"


def test_stop_during_transition_aborts_to_the_side_it_came_from() -> None:
    d = to_landed(Drive())
    d.req("transition", {"to": "rolling"})
    d.run(0.6)
    theta_mid = d.v["theta"]
    assert 0.1 < theta_mid < UP - 0.1
    r, out = d.req("stop")
    assert r.reply.ok and out.substate == "to_fly.lower"
    goal = next(c for c in out.commands if isinstance(c, TransitionGoal))
    assert goal.to == "flying" and goal.abort
    r, _ = d.req("transition", {"to": "rolling"})  # no reversing an abort
    assert r.reply.error is not None and "an abort is under way" in r.reply.error.message
    d.until(lambda o: o.mode == "landed")


def test_user_may_reverse_a_transition() -> None:
    d = to_rolling(Drive())
    d.req("transition", {"to": "flying"})
    d.run(0.5)
    r, out = d.req("transition", {"to": "rolling"})
    assert r.reply.ok and out.substate == "to_roll.lift"
    d.until(lambda o: o.mode == "rolling")


def test_abort_that_fails_holds_in_failsafe() -> None:
    d = to_landed(Drive(auto=False).set(armed=True))
    d.req("transition", {"to": "rolling"})
    d.run(0.5)
    d.req("stop")  # abort: lower back down, but theta never gets there
    d.run(CFG.controllers.transition.timeout + 0.2)
    assert d.s.mode == "failsafe" and d.s.substate == "hold"
    assert any("the abort timed out" in e.message for e in d.events("mode"))


def test_velocity_stream_and_setpoints_not_sent_without_fc_link() -> None:
    d = to_flying(Drive())
    _, out = d.req("velocity", {"vx": 0.5, "vy": 0.0})
    assert FlightSetpoint("velocity", 0.5, 0.0, 0.0) in out.commands
    d.set(fc_ok=False, fc_age=2.0)
    out = d.step()
    assert out.mode == "flying"
    assert not [c for c in out.commands if isinstance(c, FlightSetpoint)]


def test_rolling_path_done_stops_then_holds() -> None:
    d = to_rolling(Drive())
    d.req("roll", {"path": {"kind": "line", "from": [0, 0], "to": [1, 0], "speed": 0.2}})
    t0 = d.s.roll.started_at  # type: ignore[union-attr]
    d.run(0.5)
    d.set(roll=RollStatus(started_at=t0, path_done=True))
    out = d.step()
    assert out.substate == "stopping"
    d.until(lambda o: o.substate == "holding")


def test_restart_comes_up_disarmed() -> None:
    core = Core(CFG)
    s = core.initial_state(5.0)
    assert s.mode == "disarmed" and not s.failsafe.active()


def _script(d: Drive) -> list[Output]:
    to_rolling(d)
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.run(1.0)
    d.set(collision=True)
    d.step()
    d.set(collision=False)
    d.req("stop")
    d.run(0.5)
    return d.outs


def test_deterministic() -> None:
    assert _script(Drive()) == _script(Drive())


# --- hypothesis: random sequences never raise, stay in the table, respect requirements -------

_VERBS = st.sampled_from([
    ("arm", None), ("disarm", None), ("disarm", {"force": True}), ("takeoff", None),
    ("takeoff", {"altitude": 2.0}), ("land", None), ("goto", {"x": 1.0, "y": 2.0}),
    ("goto", {"x": 0.5, "y": 0.0, "z": 1.0}), ("velocity", {"vx": 0.3, "vy": 0.0}),
    ("transition", {"to": "rolling"}), ("transition", {"to": "flying"}),
    ("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}}),
    ("roll", {"path": {"kind": "line", "from": [0, 0], "to": [1, 0], "speed": 0.2}}),
    ("stop", None), ("status", None)])
_CHANGES = st.sampled_from([
    {"fc_ok": False, "fc_age": 2.0}, {"fc_ok": True, "fc_age": 0.01},
    {"servo_ok": False, "servo_age": 0.5}, {"servo_ok": True, "servo_age": 0.01},
    {"armed": True}, {"armed": False}, {"theta": 0.0}, {"theta": UP}, {"theta": 0.9},
    {"theta": UP + 0.1}, {"theta": 2.4}, {"landed": LandedState.IN_AIR},
    {"landed": LandedState.ON_GROUND}, {"landed": LandedState.UNKNOWN}, {"z": 1.0},
    {"z": 0.0}, {"voltage": 13.8}, {"voltage": 12.0}, {"voltage": 16.0}, {"collision": True},
    {"collision": False}, {"omega": 0.0}, {"omega": 1.0}, {"pose": False}, {"pose": True},
    {"tilt": False}, {"tilt": True}, {"battery": False}, {"battery": True},
    {"transition": TransitionStatus(aborted=True, reason="x")},
    {"roll": RollStatus(mpc_failures=50, wheel_demand=1.0)}, {"roll": RollStatus()}])
_ACTIONS = st.one_of(
    st.tuples(st.just("req"), _VERBS),
    st.tuples(st.just("req"), _VERBS),
    st.tuples(st.just("set"), _CHANGES),
    st.tuples(st.just("wait"), st.floats(0.001, 3.0)))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(SETUPS)), st.lists(_ACTIONS, min_size=1, max_size=40),
       st.booleans())
def test_random_sequences_keep_the_invariants(start: str, actions: list[Any],
                                              auto: bool) -> None:
    d = SETUPS[start](Drive())
    d.auto = auto
    for kind, arg in actions:
        before = d.s
        if kind == "req":
            env = d.envelope(*arg)
            inputs = d.inputs((env,))
            d.t += 0.02
        elif kind == "set":
            d.set(**arg)
            d.t += 0.02
            inputs = d.inputs()
        else:
            d.t += arg
            inputs = d.inputs()
        d.s, out = d.core.step(d.t, inputs, d.s)
        if d.auto:
            d._obey(out)
        assert out.mode in Mode and d.s.mode is out.mode
        assert out.substate in SUBSTATES.get(out.mode, frozenset({Substate.NONE}))
        if out.mode is not before.mode:
            unmet = d.core.requirements_unmet(out.mode, d.t, inputs, d.s)
            assert not unmet, (before.mode, out.mode, unmet)
        if kind == "req":
            mine = [r for r in out.replies if r.request_id == env.id]
            assert mine or d.s.pending
            if mine and not mine[0].reply.ok:  # a refusal changes nothing
                alone, _ = d.core.step(d.t, replace(inputs, requests=()), before)
                assert alone == d.s


def test_goto_from_an_out_of_range_pose_is_refused_not_raised() -> None:
    d = to_rolling(Drive())
    d.set(x=2.0e4)
    r, _ = d.req("goto", {"x": 0.0, "y": 0.0})
    assert r.reply.error is not None and r.reply.error.code == "invalid"
    assert d.s.mode == "rolling" and d.s.substate == "holding"


def test_a_failsafe_disarm_the_fc_undoes_is_applied_again() -> None:
    d = Drive(auto=False).set(armed=True, theta=UP)
    assert d.step().mode == "rolling"
    d.set(voltage=12.0)
    d.run(CFG.failsafe.battery_delay + 0.1)
    assert d.s.mode == "disarmed"  # the FC ignores the disarm and stays armed
    d.run(CFG.links.fc.command_timeout + 0.1)
    disarms = [c for o in d.outs for c in o.commands if isinstance(c, Disarm)]
    assert len(disarms) >= 2 and d.s.mode == "disarmed"


@pytest.mark.parametrize("setup", [
    {},
    {"fc_ok": False, "fc_age": 2.0, "servo_ok": False, "servo_age": 0.7},
    {"voltage": 13.2, "theta": 1.0, "omega": 3.0},
    {"remaining": 0.05, "pose": False, "tilt": False},
    {"battery": False, "operator": Link(False, math.inf)},
    {"operator": Link(False, 4.0)},
])
def test_one_flags_value_feeds_mode_checks_and_failsafes_alike(setup: dict[str, Any]) -> None:
    d = Drive(auto=False).set(**setup)
    d.t, d.pose_t = 2.0, 1.6
    core, inp = d.core, d.inputs()
    flags = Flags.of(core.cfg, core.th, d.t, inp)
    step = _Step(core, d.t, inp, d.s, flags)
    f, fi = step.facts(), step.fs_inputs()
    assert step.facts() is f  # built once per state value
    assert (f.fc, f.servo) == (flags.fc, flags.servo)
    assert (fi.fc_ok, fi.fc_age_s, fi.fc_limit_s) == (flags.fc.ok, flags.fc.age_s,
                                                      CFG.links.fc.timeout)
    assert (fi.servo_ok, fi.servo_age_s, fi.servo_limit_s) == (
        flags.servo.ok, flags.servo.age_s, CFG.links.servo.timeout)
    assert f.pose_age_s == fi.pose_age_s == flags.pose_age_s == (
        pytest.approx(0.4) if inp.pose is not None else None)
    assert f.theta == fi.theta == flags.theta
    assert f.wheel_speed == fi.wheel_speed == flags.wheel_speed == pytest.approx(
        d.v["omega"] * CFG.vehicle.geometry.wheel_radius)
    assert fi.operator_lost == flags.operator_lost
    crit, low = fs.battery_problems(fi, core.th)
    assert f.battery_problem == flags.battery_problem == (
        "battery state unknown" if inp.battery is None else crit or low)
    # a request's own facts are the step's with the request's bits
    assert step.facts(forced=True) == replace(f, forced=True)


def test_flags_say_why_no_operator_is_there() -> None:
    d = Drive(auto=False)
    inp = replace(d.inputs(), operator=Link(False, 4.0))
    assert Flags.of(CFG, d.core.th, 0.0, inp).operator_lost == \
        "operator link lost (the last operator left 4.0 s ago)"
    inp = replace(inp, operator=Link(False, math.inf))
    assert Flags.of(CFG, d.core.th, 0.0, inp).operator_lost == \
        "no operator connected (no liveliness token under rqd/op/*/alive)"
    assert Flags.of(CFG, d.core.th, 0.0, replace(inp, operator=None)).operator_lost is None


def test_the_per_mode_tables_name_real_modes_and_state_fields() -> None:
    from dataclasses import fields

    from rqd.core.machine import _KEEPS, _MEMORY, ON_ENTER, WATCH
    assert set(ON_ENTER) == set(Mode) - {Mode.LANDED}  # landing flat commands nothing new
    assert set(WATCH) == {Mode.TAKING_OFF, Mode.LANDING, Mode.TRANSITIONING, Mode.ROLLING}
    state_fields = {f.name for f in fields(State)}
    assert set(_MEMORY) <= state_fields
    assert all(keep <= set(_MEMORY) for keep in _KEEPS.values())
    assert State().held is _MEMORY["held"]
    assert all(getattr(State(), k) == v for k, v in _MEMORY.items())
