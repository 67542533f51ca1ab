"""The mode table as data: its shape, and every row stepped through the core."""

from __future__ import annotations

import math
from typing import Any

import pytest
from test_core import CFG, UP, Drive

from rqd.controllers.paths import CirclePath
from rqd.core import failsafe as fs
from rqd.core.failsafe import Action, Clear, Spec
from rqd.core.machine import (
    PHASES,
    Core,
    FlightAction,
    LandedState,
    RollReference,
    RollStatus,
    State,
    TransitionState,
    TransitionStatus,
)
from rqd.core.modes import (
    CHECKS,
    REQUESTS,
    REQUIREMENTS,
    SUBSTATES,
    TABLE,
    TO_FLY,
    TO_ROLL,
    Cond,
    Facts,
    LinkFact,
    Mode,
    Posture,
    Row,
    Substate,
    Trigger,
    check,
    choose,
    rows_for,
)


def facts(**kw: Any) -> Facts:
    base: dict[str, Any] = dict(fc=LinkFact(True, 0.01, 1.5), servo=LinkFact(True, 0.01, 0.1),
                                pose_age_s=0.01, pose_limit_s=0.3, theta=UP, flat_tolerance=0.15,
                                upright_tolerance=0.15, armed=True, airborne=False)
    base.update(kw)
    return Facts(**base)


# --- shape of the table -----------------------------------------------------------------------

def test_every_mode_declares_requirements_and_failsafe_needs_none() -> None:
    assert set(REQUIREMENTS) == set(Mode)
    assert REQUIREMENTS[Mode.FAILSAFE] == ()
    assert Cond.SERVO_LINK in REQUIREMENTS[Mode.ROLLING]
    assert Cond.UPRIGHT in REQUIREMENTS[Mode.ROLLING]


def test_rows_name_valid_modes_and_substates() -> None:
    for r in (r for r in TABLE if not r.noop):
        allowed = SUBSTATES.get(r.dst, frozenset({Substate.NONE}))
        assert r.dst_sub in allowed, r
        if r.src_subs is not None:
            assert r.src_subs <= SUBSTATES.get(r.src, frozenset({Substate.NONE})), r
        assert not (r.noop and r.deferred)


def test_every_mode_is_reachable_and_has_a_way_out() -> None:
    dsts = {r.dst for r in TABLE if not r.noop}
    assert dsts == set(Mode)
    for m in Mode:
        outs = [r for r in TABLE if r.src is m and r.dst is not m and r.trigger in REQUESTS]
        assert outs, f"no request leaves {m}"
    # the failsafe hold has a request-driven way out for every posture it may hold
    for cond in (Cond.HELD_AIRBORNE, Cond.HELD_UPRIGHT, Cond.HELD_FLAT):
        assert [r for r in TABLE if r.src is Mode.FAILSAFE and cond in r.guards
                and r.trigger is Trigger.STOP]


def test_every_verb_has_rows() -> None:
    assert {r.trigger for r in TABLE} >= REQUESTS


def _walk_to_rest(sub: Substate) -> Mode:
    """Follow PHASE_DONE rows from a transition substate to the mode it ends in."""
    for _ in range(5):
        (row,) = [r for r in rows_for(Mode.TRANSITIONING, sub, Trigger.PHASE_DONE)]
        if row.dst is not Mode.TRANSITIONING:
            return row.dst
        sub = row.dst_sub
    raise AssertionError("no end")


@pytest.mark.parametrize("phase", sorted(TO_ROLL | TO_FLY))
def test_abort_target_of_each_phase_matches_the_table(phase: Substate) -> None:
    (row,) = [r for r in rows_for(Mode.TRANSITIONING, phase, Trigger.FS_HOLD)
              if Cond.NOT_ABORTING in r.guards]
    assert _walk_to_rest(row.dst_sub) is PHASES[phase].abort_to
    assert PHASES[phase].abort_to is (Mode.LANDED if phase in TO_ROLL else Mode.ROLLING)


# --- reasons ---------------------------------------------------------------------------------

def test_reason_for_a_lost_link_names_age_and_limit() -> None:
    f = facts(servo=LinkFact(False, 1.2, 0.1))
    assert choose(Mode.FAILSAFE, Substate.HOLD, Trigger.ROLL,
                  facts(servo=LinkFact(False, 1.2, 0.1), held=Posture.UPRIGHT)) == \
        "cannot roll: servo link lost (age 1.2 s > 0.1 s)"
    assert check(Cond.SERVO_LINK, f) == "servo link lost (age 1.2 s > 0.1 s)"


@pytest.mark.parametrize(("cond", "kw", "needle"), [
    (Cond.FC_LINK, {"fc": LinkFact(False, 2.0, 1.5)}, "flight-controller link lost (age 2.0 s"),
    (Cond.POSE_FRESH, {"pose_age_s": 0.5}, "pose stale (age 0.5 s > 0.3 s)"),
    (Cond.POSE_FRESH, {"pose_age_s": None}, "no pose received yet"),
    (Cond.UPRIGHT, {"theta": 0.3}, "not upright (theta 0.30 rad"),
    (Cond.FLAT, {"theta": 1.0}, "not lying flat (theta 1.00 rad"),
    (Cond.BATTERY_OK, {"battery_problem": "battery low (13.9 V < 14.0 V)"}, "battery low"),
    (Cond.ARMED, {"armed": False}, "not armed"),
    (Cond.WHEEL_STOPPED, {"wheel_speed": 0.18}, "still rolling at 0.18 m/s"),
    (Cond.FORCED, {}, "force=true"),
])
def test_each_condition_explains_itself(cond: Cond, kw: dict[str, Any], needle: str) -> None:
    assert needle in (check(cond, facts(**kw)) or "")


def test_every_condition_has_a_check_that_holds_on_good_facts() -> None:
    assert set(CHECKS) == set(Cond)
    good = facts(wheel_speed=0.0, held=Posture.UPRIGHT, forced=True, aborting=False)
    holding = {c for c in Cond if check(c, good) is None}
    # facts cannot hold opposites at once: airborne/on_ground, flat/upright, aborting/not,
    # the held postures
    assert set(Cond) - holding == {Cond.AIRBORNE, Cond.FLAT, Cond.ABORTING,
                                   Cond.HELD_AIRBORNE, Cond.HELD_FLAT}


@pytest.mark.parametrize(("cond", "kw", "reason"), [
    (Cond.FLAT, {"theta": None, "airborne": True}, "in the air"),
    (Cond.UPRIGHT, {"theta": None},
     "not upright (theta unknown; upright is 1.57 ± 0.15 rad)"),
    (Cond.AIRBORNE, {}, "not in the air"),
    (Cond.ON_GROUND, {"airborne": True}, "in the air"),
    (Cond.ABORTING, {}, "not aborting"),
    (Cond.NOT_ABORTING, {"aborting": True}, "an abort is under way"),
    (Cond.NO_Z, {"has_z": True}, "z applies to flying only"),
    (Cond.WHEEL_STOPPED, {}, "wheel speed unknown"),
    (Cond.POSE_FRESH, {"pose_age_s": None, "pose_problem": "estimator diverged"},
     "estimator diverged"),
    (Cond.HELD_AIRBORNE, {"held": Posture.FLAT}, "held on the ground"),
    (Cond.HELD_UPRIGHT, {"held": Posture.FLAT}, "held flat, not upright"),
    (Cond.HELD_FLAT, {"held": Posture.TILTED}, "held tilted, not flat"),
])
def test_condition_reasons_word_for_word(cond: Cond, kw: dict[str, Any], reason: str) -> None:
    assert check(cond, facts(**kw)) == reason


def test_no_row_gives_a_hint() -> None:
    assert choose(Mode.LANDED, Substate.NONE, Trigger.ROLL, facts(theta=0.0)) == \
        "cannot roll while landed: stand up first with transition {to: rolling}"


# --- every row, stepped through the core ---------------------------------------------------

_FS_TRIGGERS = {Trigger.FS_HOLD: Action.HOLD, Trigger.FS_LIE_DOWN: Action.LIE_DOWN,
                Trigger.FS_LAND: Action.LAND, Trigger.FS_DISARM: Action.DISARM}


def _core_for(row: Row) -> Core:
    act = _FS_TRIGGERS.get(row.trigger)
    if act is None:
        return Core(CFG)
    spec = Spec("injected", lambda i, th: "injected" if i.collision else None,
                {m: act for m in Mode}, Clear.WHEN_CLEARED, "test")
    return Core(CFG, specs=(spec,))


def _situation(row: Row) -> tuple[Drive, Any]:
    d = Drive(core=_core_for(row), auto=False)
    d.t = 20.0
    now = d.t + 0.02
    g = set(row.guards)
    sub = sorted(row.src_subs)[0] if row.src_subs else {
        Mode.ROLLING: Substate.HOLDING, Mode.TRANSITIONING: Substate.TO_ROLL_LIFT,
        Mode.FAILSAFE: Substate.HOLD}.get(row.src, Substate.NONE)
    d.set(armed=row.src is not Mode.DISARMED)
    theta = {Mode.DISARMED: 0.0, Mode.LANDED: 0.0, Mode.ROLLING: UP, Mode.TRANSITIONING: 0.8,
             Mode.FAILSAFE: UP}.get(row.src, 0.0)
    landed = LandedState.IN_AIR if row.src in (Mode.TAKING_OFF, Mode.FLYING, Mode.LANDING) \
        else LandedState.ON_GROUND
    held = Posture.UNKNOWN
    if row.src is Mode.FAILSAFE:
        held = Posture.UPRIGHT
    if Cond.FLAT in g or Cond.HELD_FLAT in g:
        theta, held = 0.0, Posture.FLAT if row.src is Mode.FAILSAFE else held
    if Cond.UPRIGHT in g or Cond.HELD_UPRIGHT in g:
        theta = UP
    if Cond.HELD_AIRBORNE in g or Cond.AIRBORNE in g or Cond.FORCED in g:
        landed, held = LandedState.IN_AIR, Posture.AIRBORNE if row.src is Mode.FAILSAFE else held
        theta = 0.0
    z = 1.0 if landed is LandedState.IN_AIR else 0.0
    if row.src is Mode.TAKING_OFF:
        z = 0.3
    tr = roll = None
    if row.src is Mode.TRANSITIONING:
        to = "rolling" if sub in TO_ROLL else "flying"
        tr = TransitionState(to, sub, now, now, aborting=Cond.ABORTING in g)  # type: ignore[arg-type]
    if row.src is Mode.ROLLING and sub is Substate.TRACKING:
        roll = RollReference(CirclePath(kind="circle", radius=0.25, speed=0.1,
                                        center=(0.0, 0.25)), now)
    d.s = State(mode=row.src, substate=sub, since=d.t, transition=tr, roll=roll, held=held,
                altitude=1.0 if row.src is Mode.TAKING_OFF else None,
                failsafe=fs.initial(d.core.specs))
    d.set(theta=theta, landed=landed, z=z, omega=0.5 if sub is Substate.STOPPING else 0.0)
    env = None
    match row.trigger:
        case Trigger.FC_ARMED:
            d.set(armed=True)
        case Trigger.FC_DISARMED:
            d.set(armed=False)
        case Trigger.FC_LANDING:
            d.set(fc_mode="LAND")
        case Trigger.REACHED_ALTITUDE:
            d.set(z=1.0)
        case Trigger.TOUCHDOWN:
            d.set(landed=LandedState.ON_GROUND, z=0.0)
        case Trigger.PHASE_DONE:
            assert tr is not None
            spec = PHASES[sub]
            since = now - spec.min_time(CFG) - 0.01
            d.s = State(**{**d.s.__dict__, "transition": TransitionState(
                tr.to, sub, since, since)})
            d.set(theta=UP if tr.to == "rolling" else 0.0,
                  transition=TransitionStatus(started_at=since, done=True))
        case Trigger.ABORT_FAILED:
            assert tr is not None
            since = now - PHASES[sub].timeout(CFG) - 0.5
            d.s = State(**{**d.s.__dict__, "transition": TransitionState(
                tr.to, sub, since, since, aborting=True)})
        case Trigger.PATH_DONE:
            assert roll is not None
            d.set(roll=RollStatus(started_at=roll.started_at, path_done=True), omega=0.5)
        case Trigger.STOPPED:
            d.set(omega=0.0)
        case t if t in _FS_TRIGGERS:
            d.set(collision=True)
        case _:
            payloads: dict[Trigger, dict[str, Any]] = {
                Trigger.DISARM: {"force": True} if Cond.FORCED in g else {},
                Trigger.TAKEOFF: {}, Trigger.GOTO: {"x": 1.0, "y": 1.0},
                Trigger.VELOCITY: {"vx": 0.1, "vy": 0.0},
                Trigger.TO_ROLLING: {"to": "rolling"}, Trigger.TO_FLYING: {"to": "flying"},
                Trigger.ROLL: {"path": {"kind": "circle", "radius": 0.25, "speed": 0.1}},
            }
            payload = payloads.get(row.trigger, {})
            verb = {Trigger.TO_ROLLING: "transition", Trigger.TO_FLYING: "transition"}.get(
                row.trigger, row.trigger.value)
            env = d.envelope(verb, payload)
    return d, env


@pytest.mark.parametrize("row", TABLE, ids=lambda r: f"{r.src}.{r.trigger}->{r.dst}"
                         f"{'.' + r.dst_sub if r.dst_sub else ''}"
                         f"{'[' + ','.join(r.guards) + ']' if r.guards else ''}"
                         f"{'(' + ','.join(sorted(r.src_subs)) + ')' if r.src_subs else ''}")
def test_every_row_of_the_table(row: Row) -> None:
    d, env = _situation(row)
    before = d.s
    out = d.step(*(() if env is None else (env,)))
    if row.noop:
        assert (out.mode, out.substate) == (before.mode, before.substate)
        if env is not None:
            assert out.replies[0].reply.ok, out.replies[0].reply
        return
    if row.deferred:  # arm: commanded now, entered when the flight controller confirms
        assert FlightAction("arm") in out.commands and out.mode is Mode.DISARMED
        d.set(armed=True)
        out = d.step()
        assert out.replies and out.replies[0].reply.ok
    assert (out.mode, out.substate) == (row.dst, row.dst_sub), (out.events, out.replies)
    if env is not None and row.trigger is not Trigger.DISARM:
        assert out.replies and out.replies[0].reply.ok
    if row.dst is not row.src:
        assert any(e.kind == "mode" for e in out.events)
    assert math.isfinite(d.s.since)
