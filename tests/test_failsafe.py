"""Every failsafe injected through the core: the action chosen, the event, the clear rule and
the documented way out; plus the framework (ordering, delays, escalation, clear rules)."""

from __future__ import annotations

import pytest
from test_core import CFG, UP, Drive, to_flying, to_landed, to_rolling

from rqd.core import failsafe as fs
from rqd.core.failsafe import SPECS, Action, Clear, Spec, Thresholds
from rqd.core.machine import (
    Core,
    FlightAction,
    FlightSetpoint,
    Link,
    RollStatus,
    RotorsStop,
    TransitionGoal,
    TransitionStatus,
    WheelStop,
)
from rqd.core.modes import Mode

TH = Thresholds.from_config(CFG)
COVERED = {"fc_link_lost", "servo_link_lost", "servo_fault", "pose_stale", "setpoint_stale", "battery_low",
           "battery_critical", "tip_over", "stall", "transition_timeout",
           "transition_overshoot", "transition_aborted", "collision", "controller_failure",
           "operator_lost"}


def fs_events(d: Drive, kind: str, what: str = "triggered") -> list[dict[str, object]]:
    return [e.to_json() for e in d.events("failsafe")
            if e.data.get("failsafe") == kind and e.data.get("what") == what]


def test_every_failsafe_is_covered_and_documented() -> None:
    assert {s.kind for s in SPECS} == COVERED
    for s in SPECS:
        assert len(s.way_out) > 20 and s.clear in Clear
        assert max(s.actions.values()) >= Action.WARN


def test_catalogue_lists_every_failsafe_for_people() -> None:
    cat = fs.catalogue()
    assert [c["kind"] for c in cat] == [s.kind for s in SPECS]
    servo = next(c for c in cat if c["kind"] == "servo_link_lost")
    assert servo["actions"] == {"disarmed": "warn", "landed": "warn",
                                "transitioning": "hold", "rolling": "hold"}
    crit = next(c for c in cat if c["kind"] == "battery_critical")
    assert crit["actions"]["flying"] == "land" and crit["actions"]["rolling"] == "disarm"


def test_actions_are_ordered() -> None:
    assert Action.WARN < Action.HOLD < Action.LIE_DOWN < Action.LAND < Action.DISARM


# --- links -----------------------------------------------------------------------------------

def test_fc_link_lost_while_flying_warns_and_stops_sending() -> None:
    d = to_flying(Drive())
    d.set(fc_ok=False, fc_age=1.6)
    out = d.step()
    assert out.mode == "flying"  # the flight controller's own failsafe handles it
    assert not [c for c in out.commands if isinstance(c, FlightSetpoint)]
    (ev,) = fs_events(d, "fc_link_lost")
    assert ev["level"] == "warning" and ev["action"] == "warn"
    assert "flight-controller link lost (age 1.6 s > 1.5 s)" in str(ev["message"])
    d.set(fc_ok=True, fc_age=0.01)
    out = d.step()
    assert fs_events(d, "fc_link_lost", "cleared") and not out.failsafes
    assert [c for c in out.commands if isinstance(c, FlightSetpoint)]


def test_fc_link_lost_while_rolling_holds_until_link_back_and_stop() -> None:
    d = to_rolling(Drive())
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.set(fc_ok=False, fc_age=1.6)
    out = d.step()
    assert (out.mode, out.substate) == ("failsafe", "hold")
    assert WheelStop() in out.commands and RotorsStop() in out.commands
    assert fs_events(d, "fc_link_lost")[0]["level"] == "error"
    r, _ = d.req("stop")
    assert not r.reply.ok  # the link is still down
    d.set(fc_ok=True, fc_age=0.01)
    d.step()
    assert fs_events(d, "fc_link_lost", "cleared")
    assert d.s.mode == "failsafe"  # cleared, but held until the user says so
    r, out = d.req("stop")
    assert r.reply.ok and (out.mode, out.substate) == ("rolling", "holding")


def test_servo_link_lost_while_rolling_stops_rotors_and_holds() -> None:
    d = to_rolling(Drive())
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.set(servo_ok=False, servo_age=0.3)
    out = d.step()
    assert out.mode == "failsafe" and RotorsStop() in out.commands
    assert out.failsafes == ("servo_link_lost",) and out.action is Action.HOLD
    r, _ = d.req("transition", {"to": "flying"})
    assert r.reply.error is not None and "servo_link_lost" in r.reply.error.message
    d.set(servo_ok=True, servo_age=0.01)
    d.step()
    r, out = d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    assert r.reply.ok and out.substate == "tracking"


def test_servo_fault_while_rolling_holds_and_clears_with_the_bits() -> None:
    d = to_rolling(Drive())
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.set(servo_faults=("over_temperature",))
    out = d.step()
    assert out.mode == "failsafe" and out.action is Action.HOLD
    assert WheelStop() in out.commands and RotorsStop() in out.commands
    ev = fs_events(d, "servo_fault")
    assert ev and "over_temperature" in str(ev[-1]["message"])
    r, _ = d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    assert r.reply.error is not None and "servo_fault" in r.reply.error.message
    d.set(servo_faults=())
    d.step()
    assert fs_events(d, "servo_fault", "cleared")
    r, out = d.req("stop")
    assert r.reply.ok


def test_servo_fault_on_the_ground_warns_only() -> None:
    d = to_landed(Drive())
    d.set(servo_faults=("stall",))
    out = d.step()
    assert out.mode == "landed" and out.action is Action.WARN


def test_servo_link_lost_during_transition_aborts() -> None:
    d = to_landed(Drive())
    d.req("transition", {"to": "rolling"})
    d.run(0.5)
    d.set(servo_ok=False, servo_age=0.3)
    out = d.step()
    assert out.substate == "to_fly.lower"
    goal = next(c for c in out.commands if isinstance(c, TransitionGoal))
    assert goal.to == "flying" and goal.abort
    d.until(lambda o: o.mode == "landed")


# --- pose and setpoints ----------------------------------------------------------------------

def test_pose_stale_while_flying_lands() -> None:
    d = to_flying(Drive())
    d.pose_t = d.t
    d.run(CFG.failsafe.pose_timeout - 0.05)
    assert d.s.mode == "flying"
    out = d.run(0.1)
    assert d.s.mode in ("landing", "landed")
    assert any(FlightAction("land") in o.commands for o in d.outs[-6:])
    (ev,) = fs_events(d, "pose_stale")
    assert ev["action"] == "land" and "pose stale" in str(ev["message"])
    d.pose_t = None
    out = d.step()
    assert "pose_stale" not in out.failsafes


def test_pose_stale_while_rolling_holds() -> None:
    d = to_rolling(Drive())
    d.set(pose=False)
    out = d.step()
    assert out.mode == "failsafe"
    assert "no pose received" in str(fs_events(d, "pose_stale")[0]["message"])
    d.set(pose=True)
    d.step()
    r, out = d.req("stop")
    assert r.reply.ok and out.mode == "rolling"


def test_setpoint_stream_stale_holds_then_lands() -> None:
    d = to_flying(Drive())
    d.set(x=0.4, y=0.1)
    d.req("velocity", {"vx": 0.5, "vy": 0.0})
    d.run(CFG.failsafe.setpoint_timeout - 0.1)
    assert d.s.mode == "flying"
    out = d.run(0.2)
    assert (out.mode, out.substate) == ("failsafe", "hold")
    assert FlightSetpoint("position", 0.4, 0.1, 1.0) in out.commands  # holds where it is
    d.run(CFG.failsafe.hold_then_land)
    assert d.s.mode in ("landing", "landed")
    assert fs_events(d, "setpoint_stale", "escalated")[0]["action"] == "land"


def test_setpoint_stale_way_out_is_a_new_setpoint() -> None:
    d = to_flying(Drive())
    d.req("velocity", {"vx": 0.5, "vy": 0.0})
    d.run(CFG.failsafe.setpoint_timeout + 0.1)
    assert d.s.mode == "failsafe"
    r, out = d.req("goto", {"x": 0.0, "y": 0.0})
    assert r.reply.ok and out.mode == "flying"
    d.step()
    assert fs_events(d, "setpoint_stale", "cleared")
    d.run(CFG.failsafe.hold_then_land + 1)
    assert d.s.mode == "flying"


# --- battery ---------------------------------------------------------------------------------

def test_battery_low_warns_after_its_delay_and_clears_only_on_disarm() -> None:
    d = to_landed(Drive())
    d.set(voltage=13.9)
    d.run(CFG.failsafe.battery_delay - 0.1)
    assert not fs_events(d, "battery_low")  # rides through sag
    d.run(0.2)
    (ev,) = fs_events(d, "battery_low")
    assert ev["level"] == "warning" and d.s.mode == "landed"
    r, _ = d.req("takeoff")
    assert r.reply.error is not None and "battery low (13.90 V < 14.00 V)" in \
        r.reply.error.message
    d.set(voltage=14.5)
    d.run(1.0)
    assert "battery_low" in d.outs[-1].failsafes  # ON_DISARM: still active
    d.ask("disarm")
    d.step()
    assert "battery_low" not in d.outs[-1].failsafes


def test_battery_low_by_remaining_charge() -> None:
    d = to_rolling(Drive())
    d.set(remaining=0.2)
    d.run(CFG.failsafe.battery_delay + 0.1)
    assert "battery low (20 % < 25 %)" in str(fs_events(d, "battery_low")[0]["message"])
    assert d.s.mode == "rolling"


def test_battery_critical_while_flying_lands_then_disarms() -> None:
    d = to_flying(Drive())
    d.set(voltage=13.0)
    d.run(CFG.failsafe.battery_delay + 0.1)
    assert any(FlightAction("land") in o.commands for o in d.outs)
    d.until(lambda o: o.mode == "disarmed", limit=3)
    levels = [e["level"] for e in fs_events(d, "battery_critical") +
              fs_events(d, "battery_critical", "escalated")]
    assert levels == ["error", "critical"]  # land, then disarm once landed
    r, _ = d.req("arm")
    assert r.reply.error is not None and "battery critical" in r.reply.error.message


def test_battery_critical_while_rolling_stops_and_disarms() -> None:
    d = to_rolling(Drive())
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.set(voltage=13.0)
    d.run(CFG.failsafe.battery_delay + 0.1)
    assert d.s.mode == "disarmed"
    outs = [o for o in d.outs if o.mode == "disarmed"]
    assert WheelStop() in outs[0].commands and RotorsStop() in outs[0].commands
    assert fs_events(d, "battery_critical")[0]["action"] == "disarm"


# --- physical --------------------------------------------------------------------------------

def test_tip_over_while_rolling_disarms_and_clears_on_disarm() -> None:
    d = to_rolling(Drive())
    d.set(theta=UP - CFG.failsafe.tip_over_angle - 0.05)
    out = d.step()
    assert out.mode == "disarmed"
    (ev,) = fs_events(d, "tip_over")
    assert ev["level"] == "critical" and "tipped over" in str(ev["message"])
    d.set(theta=0.0)  # set flat again
    d.step()
    assert fs_events(d, "tip_over", "cleared")
    assert d.ask("arm").reply.ok and d.s.mode == "landed"


def test_tip_over_past_upright_during_transition() -> None:
    d = to_landed(Drive(auto=False).set(armed=True))
    d.req("transition", {"to": "rolling"})
    d.set(theta=UP + CFG.failsafe.tip_over_angle + 0.05)
    assert d.step().mode == "disarmed"


def test_lowering_through_mid_angles_is_not_a_tip_over() -> None:
    d = to_rolling(Drive())
    d.req("transition", {"to": "flying"})
    d.until(lambda o: o.mode == "landed")
    assert not fs_events(d, "tip_over")


def test_stall_while_rolling_after_stall_time_like_rovers_crash_check() -> None:
    d = to_rolling(Drive())
    r, _ = d.req("roll", {"path": {"kind": "line", "from": [0, 0], "to": [2, 0], "speed": 0.2}})
    t0 = d.s.roll.started_at  # type: ignore[union-attr]
    d.auto = False  # the wheel is stuck against a wall
    d.set(omega=0.0, roll=RollStatus(started_at=t0, wheel_demand=0.95))
    d.run(CFG.failsafe.stall_time - 0.1)
    assert d.s.mode == "rolling"
    d.set(yaw_rate=0.5)  # turning in place counts as moving: the timer restarts
    d.step()
    d.set(yaw_rate=0.0)
    d.run(CFG.failsafe.stall_time - 0.1)
    assert d.s.mode == "rolling"
    d.run(0.2)
    assert d.s.mode == "failsafe"
    assert "stalled: wheel demand 95 %" in str(fs_events(d, "stall")[0]["message"])
    r, out = d.req("stop")
    assert r.reply.ok and out.mode == "rolling"
    d.step()
    assert fs_events(d, "stall", "cleared")


def test_collision_while_rolling_holds_and_clears_on_mode_change() -> None:
    d = to_rolling(Drive())
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.set(collision=True)
    assert d.step().mode == "failsafe"
    d.set(collision=False)
    d.run(0.5)
    assert "collision" in d.outs[-1].failsafes  # waits for the user
    r, out = d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    assert r.reply.ok and out.substate == "tracking"
    d.step()
    assert fs_events(d, "collision", "cleared")


def test_collision_while_flying_holds_position() -> None:
    d = to_flying(Drive())
    d.set(collision=True, x=0.2)
    out = d.step()
    assert out.mode == "failsafe" and FlightSetpoint("position", 0.2, 0.0, 1.0) in out.commands
    d.set(collision=False)
    r, out = d.req("land")
    assert r.reply.ok and out.mode == "landing"


def test_mpc_failures_stop_rolling() -> None:
    d = to_rolling(Drive())
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.set(roll=RollStatus(mpc_failures=CFG.failsafe.mpc_failures - 1))
    d.step()
    assert d.s.mode == "rolling"
    d.set(roll=RollStatus(mpc_failures=CFG.failsafe.mpc_failures))
    assert d.step().mode == "failsafe"
    d.set(roll=RollStatus())
    assert d.req("stop")[0].reply.ok


# --- transitions ------------------------------------------------------------------------------

def test_transition_timeout_aborts_to_flat_and_clears_there() -> None:
    d = to_landed(Drive(auto=False).set(armed=True))
    d.req("transition", {"to": "rolling"})
    d.set(theta=0.7)  # stuck half-way
    d.run(CFG.controllers.transition.timeout - 0.1)
    assert d.s.substate == "to_roll.lift"
    d.run(0.2)
    assert d.s.substate == "to_fly.lower" and d.s.transition.aborting  # type: ignore[union-attr]
    assert "timed out" in str(fs_events(d, "transition_timeout")[0]["message"])
    d.set(theta=0.0)
    d.run(CFG.controllers.transition.duration + 0.1)
    t0 = d.s.transition.started_at  # type: ignore[union-attr]
    d.set(transition=TransitionStatus(started_at=t0, done=True))
    d.run(CFG.controllers.transition.done_time + 0.1)
    assert d.s.mode == "landed"
    assert fs_events(d, "transition_timeout", "cleared")
    assert d.req("transition", {"to": "rolling"})[0].reply.ok  # retry allowed


def test_settle_timeout() -> None:
    d = to_landed(Drive(auto=False).set(armed=True))
    d.req("transition", {"to": "rolling"})
    d.set(theta=UP)
    d.run(CFG.controllers.transition.duration + 0.1)
    assert d.s.substate == "to_roll.settle"
    d.run(CFG.failsafe.settle_timeout + 0.1)  # the controller never says done
    assert d.s.substate == "to_fly.lower"


def test_transition_overshoot_aborts() -> None:
    d = to_landed(Drive(auto=False).set(armed=True))
    d.req("transition", {"to": "rolling"})
    d.set(theta=UP + CFG.controllers.transition.overshoot_limit + 0.01)
    out = d.step()
    assert out.substate == "to_fly.lower"
    assert "overshoot" in str(fs_events(d, "transition_overshoot")[0]["message"])


def test_transition_controller_abort_is_followed() -> None:
    d = to_rolling(Drive(auto=True))
    d.req("transition", {"to": "flying"})
    t0 = d.s.transition.started_at  # type: ignore[union-attr]
    d.auto = False
    d.set(transition=TransitionStatus(started_at=t0, aborted=True, reason="thrust capped"))
    out = d.step()
    assert out.substate == "to_roll.lift"  # to_fly aborts back to upright
    assert "thrust capped" in str(fs_events(d, "transition_aborted")[0]["message"])


# --- the framework ---------------------------------------------------------------------------

def test_two_failsafes_at_once_the_severer_wins() -> None:
    d = to_rolling(Drive())
    d.set(servo_ok=False, servo_age=0.5, theta=0.5)  # servo lost (hold) + tipped (disarm)
    out = d.step()
    assert out.mode == "disarmed"
    assert {"servo_link_lost", "tip_over"} <= set(out.failsafes)


def test_update_picks_the_most_severe_and_applies_once() -> None:
    st = fs.initial()
    inp = fs.Inputs(servo_ok=False, servo_age_s=0.5, theta=0.4, transitioning=False)
    dec = fs.update(1.0, inp, TH, st, Mode.ROLLING, Mode.ROLLING)
    assert dec.apply is Action.DISARM and dec.cause == "tip_over"
    dec2 = fs.update(1.02, inp, TH, fs.mark_applied(dec.state, Mode.DISARMED), Mode.DISARMED,
                     Mode.DISARMED)
    assert dec2.apply is Action.NONE


def test_never_clears() -> None:
    spec = Spec("latch", lambda i, th: "bad" if i.collision else None,
                {m: Action.HOLD for m in Mode}, Clear.NEVER, "restart rqd")
    st = fs.update(0.0, fs.Inputs(collision=True), TH, fs.initial((spec,)), Mode.ROLLING,
                   Mode.ROLLING, (spec,)).state
    for mode in (Mode.FAILSAFE, Mode.DISARMED):
        st = fs.update(1.0, fs.Inputs(), TH, st, mode, mode, (spec,)).state
    assert st.get("latch").active


@pytest.mark.parametrize("clear", list(Clear))
def test_clear_rules(clear: Clear) -> None:
    spec = Spec("x", lambda i, th: "bad" if i.collision else None,
                {m: Action.HOLD for m in Mode}, clear, "way out")
    specs = (spec,)
    dec = fs.update(0.0, fs.Inputs(collision=True), TH, fs.initial(specs), Mode.ROLLING,
                    Mode.ROLLING, specs)
    st = fs.mark_applied(dec.state, Mode.FAILSAFE)
    # condition gone, same mode
    st = fs.update(0.1, fs.Inputs(), TH, st, Mode.FAILSAFE, Mode.ROLLING, specs).state
    assert st.get("x").active is (clear is not Clear.WHEN_CLEARED)
    st = fs.update(0.2, fs.Inputs(), TH, st, Mode.ROLLING, Mode.ROLLING, specs).state
    assert st.get("x").active is (clear in (Clear.ON_DISARM, Clear.NEVER))
    st = fs.update(0.3, fs.Inputs(), TH, st, Mode.DISARMED, Mode.DISARMED, specs).state
    assert st.get("x").active is (clear is Clear.NEVER)


def test_blocking_lets_the_way_out_through() -> None:
    d = to_rolling(Drive())
    d.set(voltage=13.0)
    d.run(CFG.failsafe.battery_delay + 0.1)
    blk = fs.blocking(d.s.failsafe, {}, Mode.ROLLING, TH, d.t)
    assert [s.kind for s, _ in blk] == ["battery_critical"]  # latched until disarm
    assert not fs.blocking(d.s.failsafe, {}, Mode.DISARMED, TH, d.t)


def test_core_accepts_a_custom_spec_table() -> None:
    spec = Spec("custom", lambda i, th: "x" if i.collision else None, {Mode.LANDED: Action.WARN},
                Clear.WHEN_CLEARED, "clears by itself")
    d = to_landed(Drive(core=Core(CFG, specs=(spec,))))
    d.set(collision=True)
    out = d.step()
    assert out.failsafes == ("custom",) and out.mode == "landed"


# --- operator link ----------------------------------------------------------------------------

OP_UP, OP_GONE = Link(True, 0.0), Link(False, 0.0)


def test_operator_loss_while_rolling_stops_and_clears_when_one_returns() -> None:
    d = to_rolling(Drive().set(operator=OP_UP))
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.set(operator=OP_GONE)
    d.run(CFG.failsafe.operator_timeout - 0.1)
    assert d.s.mode == "rolling"  # within the grace
    out = d.run(0.2)
    assert out.mode == "failsafe" and out.action is Action.HOLD and WheelStop() in out.commands
    (ev,) = fs_events(d, "operator_lost")
    assert "operator link lost" in str(ev["message"]) and ev["level"] == "error"
    d.set(operator=OP_UP)
    d.step()
    assert fs_events(d, "operator_lost", "cleared")
    r, out = d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    assert r.reply.ok and out.substate == "tracking"


def test_operator_loss_while_flying_holds_then_lands() -> None:
    d = to_flying(Drive().set(operator=OP_UP))
    d.set(x=0.3, y=0.2, operator=OP_GONE)
    out = d.run(CFG.failsafe.operator_timeout + 0.1)
    assert (out.mode, out.substate) == ("failsafe", "hold")
    assert FlightSetpoint("position", 0.3, 0.2, 1.0) in out.commands
    d.run(CFG.failsafe.hold_then_land)
    assert d.s.mode in ("landing", "landed")
    assert fs_events(d, "operator_lost", "escalated")[0]["action"] == "land"


def test_operator_loss_in_a_transition_lets_it_finish_then_holds_upright() -> None:
    d = to_landed(Drive().set(operator=OP_UP))
    r, _ = d.req("transition", {"to": "rolling"})
    assert r.reply.ok
    d.set(operator=OP_GONE)
    d.run(CFG.failsafe.operator_timeout + 0.1)
    assert d.s.mode == "transitioning"  # warned, not aborted
    assert fs_events(d, "operator_lost")[0]["action"] == "warn"
    d.until(lambda o: o.mode in ("rolling", "failsafe"))
    out = d.run(0.1)
    assert out.mode == "failsafe" and WheelStop() in out.commands  # held upright
    assert abs(d.v["theta"] - UP) < 0.2


def test_operators_not_watched_never_fire() -> None:
    d = to_rolling(Drive())
    d.req("roll", {"path": {"kind": "circle", "radius": 0.25, "speed": 0.18}})
    d.run(CFG.failsafe.operator_timeout + 1.0)
    assert not fs_events(d, "operator_lost") and d.s.mode == "rolling"


def test_no_operator_ever_on_the_ground_warns_and_says_so() -> None:
    d = to_landed(Drive().set(operator=Link(False, float("inf"))))
    d.run(CFG.failsafe.operator_timeout + 0.1)
    (ev,) = fs_events(d, "operator_lost")
    assert ev["action"] == "warn" and "no operator connected" in str(ev["message"])
    assert d.s.mode == "landed"
